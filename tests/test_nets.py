"""The interaction policy network's channels-last max-pool: the same values, indices
and gradients as ``nn.MaxPool2d(2)``, bit for bit."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from kix_registry.nets import KixCNNPolicy, _MaxPool2x2, conv_features
from torch import nn


def _tied(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    """Small integers, so most windows hold their maximum more than once."""
    generator = torch.Generator().manual_seed(seed)
    return torch.randint(-2, 3, shape, generator=generator).float()


@pytest.mark.parametrize("shape", [(1, 1, 2, 2), (5, 16, 6, 6), (3, 7, 7, 7), (256, 16, 6, 6)])
def test_pool_keeps_nn_max_pools_values_and_gradients(shape: tuple[int, ...]) -> None:
    x = _tied(shape, seed=sum(shape)).requires_grad_()
    reference = x.detach().clone().requires_grad_()
    ours = _MaxPool2x2.apply(x)
    theirs = F.max_pool2d(reference, 2)
    assert ours.is_contiguous() and torch.equal(ours, theirs)
    upstream = torch.randn(theirs.shape, generator=torch.Generator().manual_seed(1))
    ours.backward(upstream)
    theirs.backward(upstream)
    # With ties, a different pick of the maximum would send the gradient elsewhere.
    assert torch.equal(x.grad, reference.grad)


def _loss(net: KixCNNPolicy, obs: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    logits, values = net.actor(features), net.critic(features).squeeze(-1)
    return torch.log_softmax(logits, -1)[:, 0].mean() + values.pow(2).mean()


@pytest.mark.parametrize("batch", [1, 64, 255])
def test_policy_gradients_equal_the_plain_sequentials(batch: int) -> None:
    torch.manual_seed(batch)
    net = KixCNNPolicy()
    generator = torch.Generator().manual_seed(batch)
    obs = torch.randint(0, 6, (batch, 4, 7, 7), generator=generator).float()
    obs[:, :, :3] = 0  # empty cells: identical windows, tied maxima
    grads = []
    for features in (lambda: net.conv(obs), lambda: conv_features(net.conv, obs)):
        net.zero_grad()
        _loss(net, obs, features()).backward()
        grads.append([p.grad.clone() for p in net.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(*grads))
    logits, values = net(obs)
    with torch.no_grad():
        plain = net.conv(obs)
    assert torch.equal(logits, net.actor(plain)) and torch.equal(values, net.critic(plain)[:, 0])


def test_other_pools_and_hooks_take_the_modules_own_path() -> None:
    calls: list[str] = []
    pool = nn.MaxPool2d(2)
    pool.register_forward_hook(lambda *_: calls.append("pool"))
    conv = nn.Sequential(nn.Conv2d(2, 3, 2), pool, nn.MaxPool2d(3))
    x = _tied((2, 2, 9, 9), seed=3)
    assert torch.equal(conv_features(conv, x), conv(x))
    assert calls == ["pool", "pool"]  # the hooked pool ran as itself, both times
    hooked = nn.Sequential(nn.MaxPool2d(2))
    hooked.register_forward_hook(lambda *_: calls.append("sequential"))
    conv_features(hooked, x)
    assert calls[-1] == "sequential"
