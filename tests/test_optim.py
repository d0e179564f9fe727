"""The optimiser settings every learner shares: foreach Adam and gradient clipping give
the per-tensor loop's numbers, so choosing the faster implementation changes no run."""

from __future__ import annotations

import torch
from kix_registry.nets import KixCNNPolicy

from kix_cli.knowledge.metapolicy import MetaPolicy, MetaPolicyConfig
from kix_cli.learning.ppo import adam, use_foreach


def _networks() -> list[torch.nn.Module]:
    torch.manual_seed(0)
    meta = MetaPolicy(
        MetaPolicyConfig(
            interactions=list("abcdefg"), relation_features=True, history_features=True
        )
    )
    return [meta, KixCNNPolicy()]


def _train(module: torch.nn.Module, foreach: bool) -> list[torch.Tensor]:
    params = [p.detach().clone().requires_grad_(True) for p in module.parameters()]
    if foreach:
        optimizer = adam(params, lr=1e-3)
    else:
        optimizer = torch.optim.Adam(params, lr=1e-3, eps=1e-5, foreach=False)
    generator = torch.Generator().manual_seed(1)
    for step in range(30):
        for p in params:
            p.grad = torch.randn(p.shape, generator=generator) * (0.2 + step % 5)
        torch.nn.utils.clip_grad_norm_(params, 0.5, foreach=foreach)
        optimizer.step()
    return params


def test_foreach_adam_and_clipping_match_the_per_tensor_loop() -> None:
    for module in _networks():
        loop, fused = _train(module, False), _train(module, True)
        assert all(torch.equal(a, b) for a, b in zip(loop, fused))
        assert not all(torch.equal(a, b) for a, b in zip(loop, module.parameters()))


def test_a_restored_optimiser_is_switched_to_foreach() -> None:
    params = [torch.nn.Parameter(torch.zeros(3))]
    old = torch.optim.Adam(params, lr=1e-3)  # what older checkpoints saved: foreach None
    restored = adam(params, lr=1e-3)
    restored.load_state_dict(old.state_dict())
    assert restored.param_groups[0]["foreach"] is None
    use_foreach(restored)
    assert restored.param_groups[0]["foreach"] is True
    # a meta-policy optimiser saved while it was fused: torch refuses fused beside foreach
    fused = torch.optim.Adam(params, lr=1e-3, fused=True)
    restored = adam(params, lr=1e-3)
    restored.load_state_dict(fused.state_dict())
    use_foreach(restored)
    assert restored.param_groups[0]["foreach"] is True
    assert not restored.param_groups[0]["fused"]
    for p in params:
        p.grad = torch.ones(3)
    restored.step()


def test_an_optimiser_step_bumps_every_parameters_version() -> None:
    """The recommender's score cache is emptied when a parameter's version counter
    moves (``Recommender._cached_scores``), so the step must bump it. torch's fused
    Adam does not, and with it acting used scores from before the update."""
    for module in _networks():
        params = list(module.parameters())
        optimizer = adam(params, lr=1e-3)
        for p in params:
            p.grad = torch.ones_like(p)
        before = [p._version for p in params]
        optimizer.step()
        assert all(p._version > v for p, v in zip(params, before))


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
