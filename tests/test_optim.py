"""The optimiser settings every learner shares: foreach Adam and gradient clipping give
the per-tensor loop's numbers, and the packed step gives foreach's, so choosing the
faster implementation changes no run."""

from __future__ import annotations

import torch
from kix_registry.nets import KixCNNPolicy

from kix_cli.knowledge.metapolicy import MetaPolicy, MetaPolicyConfig
from kix_cli.learning.packed_adam import PackedAdam, clip_and_step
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


def _torch_and_packed(
    module: torch.nn.Module, steps: int, left_out: int = 0
) -> tuple[list[torch.Tensor], list[torch.Tensor], torch.optim.Adam, PackedAdam]:
    """The same gradients through torch's foreach clipping and Adam and through
    ``clip_and_step`` on a PackedAdam; from step 5, every 7th step leaves the first
    ``left_out`` tensors without a gradient (their counters fall behind). Halfway, the
    packed optimiser is saved and restored into a new one."""
    reference = [p.detach().clone().requires_grad_(True) for p in module.parameters()]
    packed = [p.detach().clone().requires_grad_(True) for p in module.parameters()]
    torch_adam = torch.optim.Adam(reference, lr=1e-3, eps=1e-5, foreach=True)
    packed_adam = PackedAdam(packed, lr=1e-3)
    generator = torch.Generator().manual_seed(2)
    for step in range(steps):
        skip = left_out if step >= 5 and step % 7 == 5 else 0
        for index, (p, q) in enumerate(zip(reference, packed)):
            grad = torch.randn(p.shape, generator=generator) * (0.05 + step % 4)
            p.grad = None if index < skip else grad.clone()
            q.grad = None if index < skip else grad.clone()
        torch.nn.utils.clip_grad_norm_(reference, 0.5, foreach=True)
        torch_adam.step()
        clip_and_step(packed_adam, packed, 0.5)
        if step == steps // 2:
            saved = packed_adam.state_dict()
            packed_adam = PackedAdam(packed, lr=1e-3)
            packed_adam.load_state_dict(saved)
    return reference, packed, torch_adam, packed_adam


def _same_state(a: torch.optim.Adam, b: torch.optim.Adam) -> bool:
    return all(
        torch.equal(a.state[p][key], b.state[q][key])
        for p, q in zip(a.param_groups[0]["params"], b.param_groups[0]["params"])
        for key in ("step", "exp_avg", "exp_avg_sq")
    )


def test_the_packed_step_is_torchs_foreach_clipping_and_adam_bit_for_bit() -> None:
    for module in _networks():
        reference, packed, torch_adam, packed_adam = _torch_and_packed(module, 60)
        assert all(torch.equal(a, b) for a, b in zip(reference, packed))
        assert _same_state(torch_adam, packed_adam)
        # It ran packed: the state is views of one buffer per moment.
        packing = packed_adam.packing()
        assert packing is not None
        first = packed_adam.state[packed[0]]["exp_avg"]
        assert first.untyped_storage().data_ptr() == packing.exp_avg.untyped_storage().data_ptr()


def test_steps_that_leave_parameters_out_keep_torchs_numbers() -> None:
    """A parameter without a gradient takes torch's step (its counter stays), and the
    packed steps after it apply each tensor's own bias corrections."""
    for module in _networks():
        reference, packed, torch_adam, packed_adam = _torch_and_packed(module, 40, left_out=3)
        counts = {float(packed_adam.state[p]["step"]) for p in packed}
        assert len(counts) == 2  # the counters did part
        assert all(torch.equal(a, b) for a, b in zip(reference, packed))
        assert _same_state(torch_adam, packed_adam)


def test_a_packed_optimiser_loads_torchs_state_and_torch_loads_its() -> None:
    module = KixCNNPolicy()
    reference, packed, torch_adam, packed_adam = _torch_and_packed(module, 12)
    into_packed = PackedAdam(reference, lr=1e-3)
    into_packed.load_state_dict(torch_adam.state_dict())
    into_torch = torch.optim.Adam(packed, lr=1e-3, eps=1e-5, foreach=True)
    into_torch.load_state_dict(packed_adam.state_dict())
    generator = torch.Generator().manual_seed(5)
    for _ in range(5):
        for p, q in zip(reference, packed):
            p.grad = torch.randn(p.shape, generator=generator)
            q.grad = p.grad.clone()
        clip_and_step(into_packed, reference, 0.5)
        torch.nn.utils.clip_grad_norm_(packed, 0.5, foreach=True)
        into_torch.step()
    assert all(torch.equal(a, b) for a, b in zip(reference, packed))


def test_the_packed_step_falls_back_to_torchs_where_it_cannot_pack() -> None:
    params = [torch.nn.Parameter(torch.randn(4, 3)), torch.nn.Parameter(torch.randn(5))]
    optimizer = PackedAdam(params, lr=1e-3)
    optimizer.add_param_group({"params": [torch.nn.Parameter(torch.randn(2))]})
    for group in optimizer.param_groups:
        for p in group["params"]:
            p.grad = torch.ones_like(p)
    assert optimizer.packing() is None  # two groups
    optimizer.step()
    assert all(float(optimizer.state[p]["step"]) == 1.0 for p in params)
    # A step hook is honoured: clip_and_step goes through torch's step.
    single = [torch.nn.Parameter(torch.randn(3))]
    hooked = PackedAdam(single, lr=1e-3)
    calls = []
    hooked.register_step_post_hook(lambda *_: calls.append(1))
    single[0].grad = torch.ones(3)
    clip_and_step(hooked, single, 0.5)
    assert calls == [1]
