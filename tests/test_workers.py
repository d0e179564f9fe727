"""Collectors beyond this process, on a real local Ray instance (``ray.init(num_cpus=2)``):
an actor's share is what the same share collected here would be, overlapped actors lag
the weights by exactly one update, a failing, dying or silent actor is one clear error
(or is replaced), and ``--rollout-workers``/``--overlap-rollouts`` train and resume
through the command line."""

from __future__ import annotations

import copy
import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest
import torch

from kix_cli.learning.rollouts import ray_collectors, split_evenly
from tests.conftest import invoke_kix


def test_split_evenly_keeps_order_and_balances() -> None:
    assert split_evenly(list(range(5)), 2) == [[0, 1, 2], [3, 4]]
    assert split_evenly(list(range(4)), 3) == [[0, 1], [2], [3]]
    with pytest.raises(ValueError):
        split_evenly([1], 0)


def test_only_workers_or_overlap_ask_for_ray_actors() -> None:
    from kix_cli.learning.config import make_config

    assert ray_collectors(make_config()) is None
    assert ray_collectors(make_config(rollout_workers=3)) == "--rollout-workers 3"
    # One environment is one collector, however many are asked for.
    assert ray_collectors(make_config(rollout_workers=3, envs=1)) is None
    assert ray_collectors(make_config(overlap_rollouts=True)) == "--overlap-rollouts"


# --- the same shares, wherever they are collected -------------------------------------


class _InProcess:
    """What :class:`RayRollouts` asks its actors for, built and collected in this
    process (the weights loaded as an actor loads them): the reference a Ray run must
    equal, bit for bit."""

    def __init__(self, learner, builder, shares, reseed=None, address=None, local=None, **_):
        from kix_cli.learning.ray_rollouts import load_weights_blob, weights_blob

        self._load, self._blob = load_weights_blob, weights_blob
        self.learner, self.local = learner, local
        self.built = [builder(**kwargs) for kwargs in shares]

    def _shares(self) -> list[Any]:
        blob = self._blob(self.learner)
        shares = []
        for collect, modules in self.built:
            self._load(modules, blob)
            shares.append(collect())
        return shares

    def collect(self) -> list[Any]:
        own = [self.local()] if self.local is not None else []
        return [*own, *self._shares()]

    def close(self) -> None:
        pass


class _InProcessOverlapped(_InProcess):
    """Overlap in this process: the next batch is collected at once with the weights as
    they are, which is what an actor started at that moment acts with."""

    pending: list[Any] | None = None

    def collect(self) -> list[Any]:
        batch = self.pending if self.pending is not None else self._shares()
        self.pending = self._shares()
        return batch


SLOW = pytest.mark.slow
TINY = {"env": "KIX/ObstructedMaze-1Dlhb-v0", "envs": 4, "exp_size": 64, "seed": 2}
KIX_R = {"agent": "kix-r", "frames": 900, "pretrain_frames": 0, "pretrain_eval_episodes": 0}


def _train(config: Any, out: Path) -> tuple[dict[str, torch.Tensor], list[tuple]]:
    """A run's weights and its metric rows (without the clock's)."""
    from kix_cli.training import TrainingRun

    torch.set_num_threads(1)  # initialisation depends on the thread count
    run = TrainingRun(config, out, save_every_s=float("inf"))
    run.run()
    weights = {
        f"{name}.{key}": tensor.clone()
        for name, module in run.modules.items()
        for key, tensor in module.state_dict().items()
    }
    lines = out.with_suffix(".csv").read_text().splitlines()[1:]
    rows = [tuple(line.split(",")[1:]) for line in lines if ",charts/SPS," not in line]
    return weights, rows


@pytest.mark.parametrize(
    "settings",
    [
        # ~7 s, and ~30-40 s each of the others on two cores:
        pytest.param({**KIX_R, "rollout_workers": 2}, id="meta-workers-2", marks=SLOW),
        pytest.param({**KIX_R, "overlap_rollouts": True}, id="meta-overlap", marks=SLOW),
        pytest.param(
            {**KIX_R, "overlap_rollouts": True, "rollout_workers": 2, "finetune_skills": True},
            id="meta-overlap-2-finetune",
            marks=SLOW,
        ),
        pytest.param(
            {"agent": "base", "frames": 1200, "overlap_rollouts": True},
            id="base-overlap",
            marks=SLOW,
        ),
    ],
)
def test_ray_collectors_equal_the_same_shares_collected_here(
    local_ray, settings: dict, tmp_path: Path, monkeypatch
) -> None:
    """Same seeds per share, weights sent exactly, the lag where overlap puts it: the
    same run, bit for bit, metrics included. (Measured before the forked workers were
    retired: these runs also equalled theirs.)"""
    from kix_cli.learning import ray_rollouts
    from kix_cli.learning.config import make_config

    config = make_config(**TINY, **settings)
    on_ray = _train(config, tmp_path / "ray.ckpt")
    monkeypatch.setattr(ray_rollouts, "RayRollouts", _InProcess)
    monkeypatch.setattr(ray_rollouts, "OverlappedRayRollouts", _InProcessOverlapped)
    here = _train(config, tmp_path / "here.ckpt")
    (weights, rows), (expected, expected_rows) = on_ray, here
    assert rows == expected_rows and len(rows) > 10
    assert weights.keys() == expected.keys()
    assert all(torch.equal(weights[key], expected[key]) for key in weights)


# --- weights and lag --------------------------------------------------------------------


def _base_run(tmp_path: Path, **settings: Any) -> Any:
    from kix_cli.learning.config import make_config
    from kix_cli.training import TrainingRun

    torch.set_num_threads(1)
    config = make_config(agent="base", **{**TINY, "exp_size": 8, **settings})
    return TrainingRun(config, tmp_path / "b.ckpt")


def _share_here(run: Any, stream: int, seed: int, state: dict) -> Any:
    """Share ``stream`` of a BASE run collected in this process, with weights ``state``."""
    from kix_cli.envs.catalog import make_task_envs
    from kix_cli.learning.flat import FlatPPO, ImageObservation

    config = run.config
    parts = split_evenly(list(range(config.envs)), config.rollout_workers)
    policy = copy.deepcopy(run.modules["base"])
    policy.load_state_dict(state)
    envs = [ImageObservation(e) for e in make_task_envs(config.env, len(parts[stream]))]
    return FlatPPO(
        envs, policy, config.skill_ppo, config.exp_size, seed, first_env=parts[stream][0],
        stream=stream,
    )  # fmt: skip


def _force_forward(policy: torch.nn.Module) -> None:
    with torch.no_grad():  # in place, as an optimiser step writes: always "forward"
        last = policy.actor[-1]
        last.weight.zero_()
        last.bias.fill_(-1e4)
        last.bias[2] = 1e4


def _trainer(run: Any, seed: int) -> Any:
    from kix_cli.envs.catalog import make_task_envs
    from kix_cli.learning.flat import FlatPPO, ImageObservation
    from kix_cli.training.stages import _own_envs, _ray_flat_rollouts

    config = run.config
    envs = [ImageObservation(e) for e in make_task_envs(config.env, _own_envs(config))]
    collectors = _ray_flat_rollouts(run, "base", seed)
    policy = run.modules["base"]
    return FlatPPO(envs, policy, config.skill_ppo, config.exp_size, seed, **collectors)


@pytest.mark.slow  # ~30 s on two cores; meta-workers-2 above sends weights each update too
def test_actors_act_with_the_current_weights(local_ray, tmp_path: Path) -> None:
    run = _base_run(tmp_path, rollout_workers=2)
    state = {k: v.clone() for k, v in run.modules["base"].state_dict().items()}
    trainer = _trainer(run, seed=5)
    try:
        batch = trainer.collect()
        _force_forward(run.modules["base"])  # only the changed weights are sent: these
        forced = trainer.collect()
    finally:
        trainer.close()
    expected = [_share_here(run, stream, 5, state).collect() for stream in (0, 1)]
    for key in batch:
        assert torch.equal(batch[key], torch.cat([part[key] for part in expected])), key
    assert forced["actions"].eq(2).all(), forced["actions"].unique()


@SLOW  # ~6 s (1 worker: ~30 s); Ray's default-suite test is the command line's below
@pytest.mark.parametrize("workers", [1, 2])
def test_overlapped_actors_lag_one_update_behind(local_ray, tmp_path: Path, workers: int) -> None:
    run = _base_run(tmp_path, envs=3, overlap_rollouts=True, rollout_workers=workers)
    state = {k: v.clone() for k, v in run.modules["base"].state_dict().items()}
    trainer = _trainer(run, seed=4)
    assert trainer.collector is None  # every environment is an actor's: none collected here
    try:
        first = trainer.collect()  # collected with the initial weights
        _force_forward(run.modules["base"])  # "the update", while the next is collected
        second = trainer.collect()  # started before the update: initial weights
        third = trainer.collect()  # started after it
    finally:
        trainer.close()
    shares = [_share_here(run, stream, 4, state) for stream in range(workers)]
    for got in (first, second):
        parts = [share.collect() for share in shares]
        for key in got:
            assert torch.equal(got[key], torch.cat([part[key] for part in parts])), key
    assert third["actions"].eq(2).all() and not second["actions"].eq(2).all()
    assert trainer.frames == 3 * 3 * 8


# --- failures -------------------------------------------------------------------------


@SLOW  # ~13 s: four actors start
def test_a_failing_dying_or_silent_actor_is_one_clear_error(local_ray, monkeypatch) -> None:
    from kix_cli.learning import ray_rollouts
    from kix_cli.learning.rollouts import CollectorError

    # Builders defined here travel by value (Ray pickles them whole).
    def failing() -> Any:
        def collect() -> None:
            raise ValueError("broken environment")

        return collect, {}

    def dying() -> Any:
        return (lambda: os._exit(3)), {}

    def silent() -> Any:
        return (lambda: time.sleep(600)), {}

    cases = [
        (failing, 60.0, 1, "a Ray rollout actor failed: ValueError: broken environment"),
        (dying, 60.0, 1, "Ray rollout actors died 2 times"),  # one replacement, then stop
        (silent, 2.0, 0, "Ray rollout actors died 1 time "),  # a timeout counts as a death
    ]
    for builder, timeout_s, restarts, message in cases:
        monkeypatch.setattr(ray_rollouts, "MAX_RESTARTS", restarts)
        rollouts = ray_rollouts.RayRollouts({}, builder, [{}], timeout_s=timeout_s)
        started = time.monotonic()
        try:
            with pytest.raises(CollectorError, match=message) as raised:
                rollouts.collect()
        finally:
            rollouts.close()
        assert "\n" not in str(raised.value)
        assert time.monotonic() - started < 60  # never hangs


@SLOW  # ~7 s
def test_a_killed_overlapped_actor_is_replaced(local_ray) -> None:
    from kix_cli.learning.ray_rollouts import OverlappedRayRollouts

    def counting() -> Any:
        calls = [0]

        def collect() -> tuple[int, int]:
            calls[0] += 1
            return os.getpid(), calls[0]

        return collect, {}

    rollouts = OverlappedRayRollouts({}, counting, [{}], timeout_s=60)
    try:
        ((pid, first),) = rollouts.collect()
        assert first == 1  # and the second batch is under way
        os.kill(pid, signal.SIGKILL)
        # Whether it died during the second batch or before the third, a new actor
        # collects from then on.
        later = [rollouts.collect()[0] for _ in range(2)]
        assert rollouts.restarts == 1 and later[-1][0] != pid
    finally:
        rollouts.close()


# --- the command line -------------------------------------------------------------------


def test_rollout_workers_train_and_resume_through_the_command_line(local_ray, tmp_path) -> None:
    """--rollout-workers 2 on the default backend collects in a Ray actor; the
    checkpoint keeps it, and resuming continues on Ray."""
    from kix_cli.checkpoint import load_checkpoint

    out = tmp_path / "w.ckpt"
    tiny = ["--envs", "4", "--save-every", "600", "--json"]
    first = invoke_kix(
        "train", "--agent", "base", "--env", "1dlhb", "--frames", "600", "--seed", "2",
        "--rollout-workers", "2", "--out", str(out), *tiny,
    )  # fmt: skip
    assert first.exit_code == 0, first.output
    ckpt = load_checkpoint(out)
    assert ckpt.config["rollout_workers"] == 2 and ckpt.config["overlap_rollouts"] is False
    resumed = invoke_kix("train", "--resume", str(out), "--frames", "1200", "--json")
    assert resumed.exit_code == 0, resumed.output
    assert json.loads(resumed.stdout)["frames"] >= 1200
    refused = invoke_kix("train", "--resume", str(out), "--rollout-workers", "1")
    assert "--rollout-workers 1 (checkpoint: 2)" in str(refused.exception)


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

    from kix_cli.execution.inference import (
        _NumpyKixCNN,
        acting_logits,
        log_softmax,
        policy_forward,
    )

    torch.manual_seed(batch)
    for channels, view in ((4, 7), (3, 9)):  # 9: a 2x2 map before the flatten
        module = KixCNNPolicy(in_channels=channels, view_size=view)
        forward = policy_forward(module)
        assert isinstance(forward, _NumpyKixCNN)
        shape = (batch, channels, view, view)
        obs = np.random.default_rng(batch).integers(0, 11, shape).astype(np.float32)
        logits, values = forward(obs)
        # acting without the critic: the same logits, bit for bit
        np.testing.assert_array_equal(acting_logits(forward)(obs), logits)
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
    import numpy as np
    from kix_registry.nets import KixCNNPolicy

    from kix_cli.execution.inference import _NumpyKixCNN, acting_logits, policy_forward

    relu = KixCNNPolicy(in_channels=4)
    relu.conv[1] = torch.nn.ReLU()
    forward = policy_forward(relu)
    assert not isinstance(forward, _NumpyKixCNN)
    assert not isinstance(policy_forward(KixCNNPolicy(), use_numpy=False), _NumpyKixCNN)
    obs = np.random.default_rng(0).integers(0, 11, (3, 4, 7, 7)).astype(np.float32)
    np.testing.assert_array_equal(acting_logits(forward)(obs), forward(obs)[0])
