"""The paper's interaction policy network (imports torch; keep it out of listings).

Modelled on torch-ac / rl-starter-files' ``ACModel``: three 2x2 convolutions with 16,
32 and 64 channels, max-pooling after the first, ELU activations; a 7x7 input becomes
a 64-feature embedding that feeds separate actor and critic heads with one hidden
layer each. Orthogonal initialisation as in CleanRL (gain sqrt(2) for hidden layers,
0.01 for the policy logits, 1 for the value).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import nn

_ACTIVATIONS = {"tanh": nn.Tanh, "elu": nn.ELU, "relu": nn.ReLU}


def _orthogonal(layer: nn.Module, gain: float) -> nn.Module:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class KixCNNPolicy(nn.Module):
    """Actor-critic on a (B, C, 7, 7) observation; ``forward`` returns (logits, value)."""

    def __init__(
        self,
        in_channels: int = 4,
        view_size: int = 7,
        channels: list[int] | tuple[int, int, int] = (16, 32, 64),
        hidden: int = 64,
        n_actions: int = 7,
        head_activation: str = "tanh",
    ) -> None:
        super().__init__()
        if len(channels) != 3:
            raise ValueError(f"channels must list three conv widths, got {list(channels)}")
        if head_activation not in _ACTIVATIONS:
            raise ValueError(f"head_activation must be one of {sorted(_ACTIVATIONS)}")
        side = (view_size - 1) // 2 - 2  # 2x2 conv, 2x2 pool, 2x2 conv, 2x2 conv
        if side < 1:
            raise ValueError(f"view_size {view_size} is too small for three 2x2 convolutions")
        c1, c2, c3 = (int(c) for c in channels)
        gain = math.sqrt(2)
        self.conv = nn.Sequential(
            _orthogonal(nn.Conv2d(in_channels, c1, 2), gain),
            nn.ELU(),
            nn.MaxPool2d(2),
            _orthogonal(nn.Conv2d(c1, c2, 2), gain),
            nn.ELU(),
            _orthogonal(nn.Conv2d(c2, c3, 2), gain),
            nn.ELU(),
            nn.Flatten(),
        )
        self.embedding_size = side * side * c3
        act = _ACTIVATIONS[head_activation]
        self.actor = nn.Sequential(
            _orthogonal(nn.Linear(self.embedding_size, hidden), gain),
            act(),
            _orthogonal(nn.Linear(hidden, n_actions), 0.01),
        )
        self.critic = nn.Sequential(
            _orthogonal(nn.Linear(self.embedding_size, hidden), gain),
            act(),
            _orthogonal(nn.Linear(hidden, 1), 1.0),
        )

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features = conv_features(self.conv, obs)
        return self.actor(features), self.critic(features).squeeze(-1)


class _MaxPool2x2(torch.autograd.Function):
    """``nn.MaxPool2d(2)`` of an NCHW CPU tensor, pooled in channels-last layout.

    torch's CPU kernel for NCHW walks one plane's windows at a time: 0.75 ms for the
    (256, 16, 6, 6) activations of a PPO minibatch, against 0.18 ms for its
    channels-last kernel, which runs along the channels. Both keep the first maximum
    of each window, so the values and the indices are the same; the backward is the
    NCHW one, given those indices, so the gradients are the same bit for bit
    (``tests/test_nets.py``).
    """

    @staticmethod
    def forward(ctx: Any, x: torch.Tensor) -> torch.Tensor:
        values, indices = torch.ops.aten.max_pool2d_with_indices(
            x.contiguous(memory_format=torch.channels_last), [2, 2], [2, 2]
        )
        indices = indices.contiguous()
        ctx.save_for_backward(x, indices)
        return values.contiguous()

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> torch.Tensor:
        x, indices = ctx.saved_tensors
        return torch.ops.aten.max_pool2d_with_indices_backward(
            grad.contiguous(), x, [2, 2], [2, 2], [0, 0], [1, 1], False, indices
        )


def _pools_2x2(layer: nn.Module) -> bool:
    """Whether ``layer`` is exactly ``nn.MaxPool2d(2)`` (and nothing hooks it)."""
    return (
        type(layer) is nn.MaxPool2d
        and layer.kernel_size in (2, (2, 2))
        and layer.stride in (2, (2, 2))
        and layer.padding in (0, (0, 0))
        and layer.dilation in (1, (1, 1))
        and not layer.ceil_mode
        and not layer.return_indices
        and not layer._forward_hooks
        and not layer._forward_pre_hooks
    )


def conv_features(conv: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """``conv(x)``, with each ``nn.MaxPool2d(2)`` of a 4-D CPU tensor pooled by
    :class:`_MaxPool2x2` (the same values and gradients, four times faster)."""
    if conv._forward_hooks or conv._forward_pre_hooks:
        return conv(x)
    for layer in conv:
        if x.dim() == 4 and x.device.type == "cpu" and _pools_2x2(layer):
            x = _MaxPool2x2.apply(x)
        else:
            x = layer(x)
    return x
