"""Acting with a skill's CNN: the forward pass in numpy for the small batches of a rollout.

Collection calls an interaction policy once per tick on a handful of observations (the
environments running that skill). At that size torch's per-operator overhead is most
of the cost: on this project's 2-core machine :class:`KixCNNPolicy`'s forward takes
328 µs for 16 observations in torch and 128 µs in numpy, and 271 µs against 82 µs
for 4 (``benchmarks/acting.py``). :func:`policy_forward` runs the paper's network in
numpy straight from the module's parameters (read in place, so an optimiser step or
shared weights are seen at once) and any other network in torch. Training's PPO
update, where batches are large, stays in torch. The two paths agree to float32
rounding (a test checks).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from kix_registry.nets import KixCNNPolicy
from torch import nn

from kix_cli.knowledge.numeric import elu

Forward = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
Logits = Callable[[np.ndarray], np.ndarray]

_HEADS = {nn.Tanh: np.tanh, nn.ReLU: lambda x: np.maximum(x, 0.0)}


def _conv2x2(x: np.ndarray, weight: np.ndarray, bias: np.ndarray) -> np.ndarray:
    """A 2x2 valid convolution of NHWC ``x`` with a torch (out, in, 2, 2) weight."""
    side = x.shape[1] - 1
    cols = np.concatenate(
        [x[:, i : i + side, j : j + side, :] for i in (0, 1) for j in (0, 1)], axis=-1
    )
    return cols @ weight.transpose(2, 3, 1, 0).reshape(-1, weight.shape[0]) + bias


def _pool2x2(x: np.ndarray) -> np.ndarray:
    """MaxPool2d(2) of NHWC ``x`` (floor mode: a trailing odd row or column is dropped)."""
    h, w = (x.shape[1] // 2) * 2, (x.shape[2] // 2) * 2
    return np.maximum(
        np.maximum(x[:, 0:h:2, 0:w:2], x[:, 0:h:2, 1:w:2]),
        np.maximum(x[:, 1:h:2, 0:w:2], x[:, 1:h:2, 1:w:2]),
    )


class _NumpyKixCNN:
    def __init__(self, module: KixCNNPolicy) -> None:
        self.module = module
        self.actor_act = _HEADS[type(module.actor[1])]
        self.critic_act = _HEADS[type(module.critic[1])]
        self._ptrs: tuple[int, ...] = ()
        self._arrays: list[np.ndarray] = []
        # The Parameter objects stay the same for the module's life (optimiser steps and
        # load_state_dict change their data, not them), and walking
        # module.parameters() on every call cost a tenth of a rollout tick.
        self._params = list(module.parameters())

    def _weights(self) -> list[np.ndarray]:
        params = self._params
        ptrs = tuple(p.data_ptr() for p in params)
        if ptrs != self._ptrs:  # storage replaced (param.data = ...): new views
            self._arrays = [p.detach().numpy() for p in params]
            self._ptrs = ptrs
        return self._arrays

    @staticmethod
    def _features(obs: np.ndarray, w: list[np.ndarray]) -> np.ndarray:
        c1, b1, c2, b2, c3, b3 = w[:6]
        x = np.ascontiguousarray(obs, dtype=np.float32).transpose(0, 2, 3, 1)
        y = _pool2x2(elu(_conv2x2(x, c1, b1)))
        y = elu(_conv2x2(elu(_conv2x2(y, c2, b2)), c3, b3))
        return y.transpose(0, 3, 1, 2).reshape(y.shape[0], -1)  # torch's flatten order

    def _logits(self, features: np.ndarray, w: list[np.ndarray]) -> np.ndarray:
        a1, ab1, a2, ab2 = w[6:10]
        return self.actor_act(features @ a1.T + ab1) @ a2.T + ab2

    def __call__(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = self._weights()
        features = self._features(obs, w)
        v1, vb1, v2, vb2 = w[10:]
        values = (self.critic_act(features @ v1.T + vb1) @ v2.T + vb2)[:, 0]
        return self._logits(features, w), values

    def logits(self, obs: np.ndarray) -> np.ndarray:
        """The logits of ``__call__`` alone, without the critic (acting, not learning)."""
        w = self._weights()
        return self._logits(self._features(obs, w), w)


def _numpy_compatible(module: nn.Module) -> bool:
    if type(module) is not KixCNNPolicy:
        return False
    layers = [type(layer) for layer in module.conv]
    expected = [nn.Conv2d, nn.ELU, nn.MaxPool2d, nn.Conv2d, nn.ELU, nn.Conv2d, nn.ELU, nn.Flatten]
    if layers != expected or type(module.actor[1]) not in _HEADS:
        return False
    pool = module.conv[2]
    convs = [module.conv[i] for i in (0, 3, 5)]
    return (
        pool.kernel_size == 2
        and pool.stride == 2
        and pool.padding == 0
        and not pool.ceil_mode
        and all(c.kernel_size == (2, 2) and c.stride == (1, 1) for c in convs)
        and all(c.padding == (0, 0) and c.dilation == (1, 1) and c.groups == 1 for c in convs)
        and all(module.conv[i].alpha == 1.0 for i in (1, 4, 6))
    )


def _torch_forward(module: nn.Module) -> Forward:
    def forward(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            logits, values = module(torch.from_numpy(np.ascontiguousarray(obs, np.float32)))
        return logits.numpy(), values.numpy()

    return forward


def acting_logits(forward: Forward) -> Logits:
    """``obs -> logits`` of ``forward``, without its critic where it can skip it."""
    logits = getattr(forward, "logits", None)
    return logits if logits is not None else lambda obs: forward(obs)[0]


def policy_forward(module: nn.Module, use_numpy: bool = True) -> Forward:
    """``obs (B, C, H, W) float32 -> (logits (B, A), values (B,))`` for acting."""
    if use_numpy and _numpy_compatible(module):
        return _NumpyKixCNN(module)  # type: ignore[arg-type]
    return _torch_forward(module)


def log_softmax(logits: np.ndarray) -> np.ndarray:
    shifted = logits - logits.max(axis=-1, keepdims=True)
    return shifted - np.log(np.exp(shifted).sum(axis=-1, keepdims=True))


__all__ = ["Forward", "Logits", "acting_logits", "log_softmax", "policy_forward"]
