"""Rollout processes: a forked share collects what the same share would in-process, and
overlapped rollouts lag the weights by exactly one update."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
import torch

from kix_cli.checkpoint import load_checkpoint
from kix_cli.learning.workers import CollectorError, CollectorProcess, split_evenly


def _flat_envs(count: int) -> list:
    from kix_cli.envs.catalog import make_env
    from kix_cli.envs.fast_view import FastObservationWrapper
    from kix_cli.learning.flat import ImageObservation

    return [ImageObservation(FastObservationWrapper(make_env("1dlhb"))) for _ in range(count)]


def _policy() -> torch.nn.Module:
    from kix_registry.policy import PolicySpec

    torch.manual_seed(0)
    return PolicySpec(config={"in_channels": 3}).build()


def test_split_evenly_keeps_order_and_balances() -> None:
    assert split_evenly(list(range(5)), 2) == [[0, 1, 2], [3, 4]]
    assert split_evenly(list(range(4)), 3) == [[0, 1], [2], [3]]
    with pytest.raises(ValueError):
        split_evenly([1], 0)


def test_a_rollout_process_collects_what_its_share_would_in_process() -> None:
    from kix_cli.learning.config import make_config
    from kix_cli.learning.flat import FlatPPO

    config = make_config().skill_ppo
    policy = _policy()
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    forked = FlatPPO(_flat_envs(4), policy, config, 16, seed=5, workers=2)
    try:
        batch = forked.collect()
    finally:
        forked.close()
    assert batch["obs"].shape[0] == 16 * 4 and forked.frames == 64

    parts = []
    for first, stream in ((0, 0), (2, 1)):
        alone = _policy()
        alone.load_state_dict(state)
        share = FlatPPO(_flat_envs(2), alone, config, 16, 5, first_env=first, stream=stream)
        parts.append(share.collect())
    for key in batch:
        assert torch.equal(batch[key], torch.cat([p[key] for p in parts])), key


def test_rollout_processes_act_with_the_current_weights() -> None:
    from kix_cli.learning.config import make_config
    from kix_cli.learning.flat import FlatPPO

    policy = _policy()
    trainer = FlatPPO(_flat_envs(4), policy, make_config().skill_ppo, 8, seed=0, workers=2)
    try:
        trainer.collect()
        _force_forward(policy)
        batch = trainer.collect()
    finally:
        trainer.close()
    assert batch["actions"].eq(2).all(), batch["actions"].unique()


def _force_forward(policy: torch.nn.Module) -> None:
    with torch.no_grad():  # in place, as an optimiser step writes: always "forward"
        last = policy.actor[-1]
        last.weight.zero_()
        last.bias.fill_(-1e4)
        last.bias[2] = 1e4


def test_overlapped_rollouts_lag_one_update_behind() -> None:
    from kix_cli.learning.config import make_config
    from kix_cli.learning.flat import FlatPPO

    config = make_config().skill_ppo
    policy = _policy()
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    overlapped = FlatPPO(_flat_envs(3), policy, config, 8, seed=4, overlap=True)
    try:
        first = overlapped.collect()  # collected with the initial weights
        _force_forward(policy)  # "the update", while the next batch is collected
        second = overlapped.collect()  # started before the update: initial weights
        third = overlapped.collect()  # started after it
    finally:
        overlapped.close()
    alone = _policy()
    alone.load_state_dict(state)
    serial = FlatPPO(_flat_envs(3), alone, config, 8, seed=4)
    for got, expected in ((first, serial.collect()), (second, serial.collect())):
        for key in got:
            assert torch.equal(got[key], expected[key]), key
    assert third["actions"].eq(2).all() and not second["actions"].eq(2).all()
    assert overlapped.frames == 3 * 24


def test_a_failing_or_dying_rollout_process_is_one_clear_error() -> None:
    def fail() -> None:
        raise ValueError("broken environment")

    collector = CollectorProcess(fail)
    collector.start()
    with pytest.raises(CollectorError, match="ValueError: broken environment"):
        collector.result()
    collector.close()

    collector = CollectorProcess(lambda: os._exit(3))
    collector.start()
    with pytest.raises(CollectorError, match="died \\(exit code 3\\)"):
        collector.result()
    collector.close()


def kix(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "kix_cli", *args], capture_output=True, text=True, timeout=600
    )


TINY = ["--envs", "4", "--skill-eval-episodes", "4", "--save-every", "600", "--json"]


@pytest.mark.parametrize(
    "agent, mode",
    [
        ("kix-r", ["--rollout-workers", "2"]),
        ("base", ["--rollout-workers", "2"]),
        ("kix-r", ["--overlap-rollouts"]),
        ("base", ["--overlap-rollouts"]),
    ],
)
def test_rollout_processes_train_reproducibly(agent: str, mode: list[str], tmp_path) -> None:
    skills = ["--skills-from", "bundled"] if agent != "base" else []
    runs = []
    for name in ("a", "b"):
        out = tmp_path / f"{name}.ckpt"
        result = kix(
            "train", "--agent", agent, "--env", "1dlhb", "--frames", "1200", "--seed", "2",
            "--out", str(out), *mode, *skills, *TINY,
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        runs.append((load_checkpoint(out), json.loads(result.stdout.splitlines()[-1])))
    (a, summary), (b, _) = runs
    overlap = mode == ["--overlap-rollouts"]
    assert a.config["rollout_workers"] == (1 if overlap else 2)
    assert a.config["overlap_rollouts"] is overlap
    assert summary["frames"] >= 1200 and a.counters["updates"] >= 2
    module = "base" if agent == "base" else "meta"
    for key, tensor in a.modules[module].items():
        assert torch.equal(tensor, b.modules[module][key]), key

    other = ["--no-overlap-rollouts"] if overlap else ["--rollout-workers", "1"]
    resumed = kix("train", "--resume", str(tmp_path / "a.ckpt"), *other)
    assert resumed.returncode == 2
    assert "keeps it" in resumed.stderr.strip().splitlines()[-1]


def test_old_checkpoints_ran_with_one_rollout_worker() -> None:
    from kix_cli.learning.config import TrainConfig, make_config

    stored = make_config().to_dict()
    del stored["rollout_workers"], stored["overlap_rollouts"]
    old = TrainConfig.from_dict(stored)
    assert old.rollout_workers == 1 and old.overlap_rollouts is False


@pytest.mark.parametrize("batch", [1, 5, 64])
def test_numpy_acting_matches_the_torch_network(batch: int) -> None:
    import numpy as np
    from kix_registry.nets import KixCNNPolicy

    from kix_cli.execution.inference import _NumpyKixCNN, log_softmax, policy_forward

    torch.manual_seed(batch)
    for channels, view in ((4, 7), (3, 9)):  # 9: a 2x2 map before the flatten
        module = KixCNNPolicy(in_channels=channels, view_size=view)
        forward = policy_forward(module)
        assert isinstance(forward, _NumpyKixCNN)
        shape = (batch, channels, view, view)
        obs = np.random.default_rng(batch).integers(0, 11, shape).astype(np.float32)
        logits, values = forward(obs)
        with torch.no_grad():
            expected_logits, expected_values = module(torch.from_numpy(obs))
        np.testing.assert_allclose(logits, expected_logits.numpy(), rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(values, expected_values.numpy(), rtol=1e-5, atol=1e-5)
        expected = torch.log_softmax(expected_logits, -1).numpy()
        np.testing.assert_allclose(log_softmax(logits), expected, rtol=1e-5, atol=1e-5)
        with torch.no_grad():  # weights are read in place: an update is seen at once
            module.actor[-1].bias.add_(1.0)
        np.testing.assert_allclose(forward(obs)[0], logits + 1.0, rtol=1e-5, atol=1e-5)


def test_other_networks_act_in_torch() -> None:
    from kix_registry.nets import KixCNNPolicy

    from kix_cli.execution.inference import _NumpyKixCNN, policy_forward

    relu = KixCNNPolicy(in_channels=4)
    relu.conv[1] = torch.nn.ReLU()
    assert not isinstance(policy_forward(relu), _NumpyKixCNN)
    assert not isinstance(policy_forward(KixCNNPolicy(), use_numpy=False), _NumpyKixCNN)
