"""The optimiser settings the learners share: foreach Adam and gradient clipping give
the per-tensor loop's numbers, so choosing the faster implementation changes no run;
the meta-policy's fused Adam agrees with them to float32 rounding."""

from __future__ import annotations

import torch
from kix_registry.nets import KixCNNPolicy

from kix_cli.knowledge.metapolicy import MetaPolicy, MetaPolicyConfig
from kix_cli.learning.ppo import adam, use_implementation


def _networks() -> list[torch.nn.Module]:
    torch.manual_seed(0)
    meta = MetaPolicy(
        MetaPolicyConfig(
            interactions=list("abcdefg"), relation_features=True, history_features=True
        )
    )
    return [meta, KixCNNPolicy()]


def _train(module: torch.nn.Module, implementation: str) -> list[torch.Tensor]:
    """30 clipped steps of random gradients with the per-tensor ``loop``, ``foreach``
    or ``fused`` Adam (the clipping per tensor only with the loop)."""
    params = [p.detach().clone().requires_grad_(True) for p in module.parameters()]
    if implementation == "loop":
        optimizer = torch.optim.Adam(params, lr=1e-3, eps=1e-5, foreach=False)
    else:
        optimizer = adam(params, lr=1e-3, fused=implementation == "fused")
        assert optimizer.param_groups[0][implementation] is True
    generator = torch.Generator().manual_seed(1)
    for step in range(30):
        for p in params:
            p.grad = torch.randn(p.shape, generator=generator) * (0.2 + step % 5)
        torch.nn.utils.clip_grad_norm_(params, 0.5, foreach=implementation != "loop")
        optimizer.step()
    return params


def test_foreach_adam_and_clipping_match_the_per_tensor_loop() -> None:
    for module in _networks():
        loop, foreach = _train(module, "loop"), _train(module, "foreach")
        assert all(torch.equal(a, b) for a, b in zip(loop, foreach))
        assert not all(torch.equal(a, b) for a, b in zip(loop, module.parameters()))


def test_a_restored_optimiser_is_switched_to_its_implementation() -> None:
    params = [torch.nn.Parameter(torch.zeros(3))]
    old = torch.optim.Adam(params, lr=1e-3)  # what older checkpoints saved: no choice
    for fused in (False, True):
        restored = adam(params, lr=1e-3, fused=fused)
        restored.load_state_dict(old.state_dict())
        assert restored.param_groups[0]["foreach"] is None
        assert not restored.param_groups[0]["fused"]
        use_implementation(restored, fused=fused)
        assert restored.param_groups[0]["foreach"] is (None if fused else True)
        assert restored.param_groups[0]["fused"] is (True if fused else None)
        for p in params:
            p.grad = torch.ones(3)
        restored.step()  # torch refuses foreach and fused together


def test_fused_adam_agrees_with_foreach_to_float32_rounding() -> None:
    """The meta-policy's fused Adam takes the foreach one's steps, but for the last
    bits: 30 steps of clipped random gradients stay within a few ulps."""
    meta = _networks()[0]
    foreach, fused = _train(meta, "foreach"), _train(meta, "fused")
    with torch.no_grad():
        moved = [float((a - b).abs().max()) for a, b in zip(foreach, meta.parameters())]
    assert min(moved) > 1e-3  # the steps moved every tensor
    for a, b in zip(foreach, fused):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)


def test_categorical_logprob_entropy_is_torchs_distribution_bit_for_bit() -> None:
    from kix_cli.learning.ppo import categorical_logprob_entropy

    generator = torch.Generator().manual_seed(3)
    raw = torch.randn(257, 7, generator=generator) * 4
    raw[0, 2] = -1e9  # an action the policy all but rules out
    actions = torch.randint(0, 7, (257,), generator=generator)
    mine, reference = raw.clone().requires_grad_(True), raw.clone().requires_grad_(True)
    logprobs, entropy = categorical_logprob_entropy(mine, actions)
    dist = torch.distributions.Categorical(logits=reference)
    expected_logprobs, expected_entropy = dist.log_prob(actions), dist.entropy()
    assert torch.equal(logprobs, expected_logprobs) and torch.equal(entropy, expected_entropy)
    (logprobs * 0.3 + entropy).sum().backward()
    (expected_logprobs * 0.3 + expected_entropy).sum().backward()
    assert torch.equal(mine.grad, reference.grad)
