"""BASE's and skill pretraining's collection on the compiled engine against
minigrid's own steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kix_registry.manager import discover
from kix_registry.nets import KixCNNPolicy
from kix_registry.skill import Skill
from safetensors.torch import load_file

from kix_cli.envs.catalog import make_task_envs
from kix_cli.envs.compiled_flat import SceneGrids, scene_engine_applies
from kix_cli.envs.scenes import SkillSceneEnv
from kix_cli.learning.config import TrainConfig
from kix_cli.learning.flat import FlatCollector, ImageObservation, stream_generator
from kix_cli.learning.ppo import PPOConfig
from kix_cli.training.stages import base_engine, scene_engine


def _collector(env: str, compiled: bool, count: int) -> FlatCollector:
    torch.manual_seed(0)
    policy = KixCNNPolicy(in_channels=3)
    envs = [ImageObservation(e) for e in make_task_envs(env, count)]
    engine = base_engine(TrainConfig()) if compiled else None
    assert not compiled or engine is not None
    return FlatCollector(
        envs, policy, PPOConfig(), 96, seed=11, generator=stream_generator(11, 0), engine=engine
    )


@pytest.mark.parametrize(("env", "rollouts"), [("1dlhb", 4), ("full", 2)])
def test_compiled_flat_collection_is_minigrids_bit_for_bit(env: str, rollouts: int) -> None:
    """The same observations, actions, log-probabilities, advantages and returns, and
    the same finished episodes, rollout after rollout (on 1Dlhb every environment
    reaches its 288-step limit and resets on the way)."""
    plain, compiled = _collector(env, False, 6), _collector(env, True, 6)
    assert compiled._engine is not None and plain._engine is None
    ended = 0
    for _ in range(rollouts):
        (expected, expected_events, frames), (got, got_events, got_frames) = (
            plain.collect_share(),
            compiled.collect_share(),
        )
        assert got_frames == frames
        assert expected.keys() == got.keys()
        for key in expected:
            assert np.array_equal(got[key], expected[key]), key
        assert got_events == expected_events
        ended += len(expected_events)
    if env == "1dlhb":
        assert ended >= 6


def _scene_collector(skill: Skill, variant: str, shaped: bool, compiled: bool) -> FlatCollector:
    torch.manual_seed(0)
    policy = KixCNNPolicy(in_channels=4)
    envs = [SkillSceneEnv(skill, variant, shaped=shaped) for _ in range(5)]
    engine = scene_engine(envs) if compiled else None
    assert not compiled or engine is not None
    return FlatCollector(
        envs, policy, PPOConfig(), 40, seed=5, generator=stream_generator(5, 0), engine=engine
    )


def _built_in(name: str) -> Skill:
    return discover().get(name).skill


@pytest.mark.parametrize(
    ("name", "variant", "shaped"),
    [
        ("reach", "kix-r", False),
        ("open", "kix-r", True),
        ("open-with-key", "kix-r", False),
        ("reveal", "kix-r", False),
        ("pickup", "kix-a", False),
        ("drop", "kix-a", True),
    ],
)
def test_compiled_scene_collection_is_minigrids_bit_for_bit(
    name: str, variant: str, shaped: bool
) -> None:
    """A skill's pretraining rollouts on the compiled scenes: the same 4-channel
    observations, actions, log-probabilities, advantages and returns, and the same
    finished attempts (successes, failures, budgets run out), as on minigrid."""
    skill = _built_in(name)
    plain = _scene_collector(skill, variant, shaped, False)
    compiled = _scene_collector(skill, variant, shaped, True)
    assert isinstance(compiled._engine, SceneGrids) and plain._engine is None
    events = []
    for _ in range(3):
        (expected, expected_events, frames), (got, got_events, got_frames) = (
            plain.collect_share(),
            compiled.collect_share(),
        )
        assert got_frames == frames
        for key in expected:
            assert np.array_equal(got[key], expected[key]), key
        assert got_events == expected_events
        events += expected_events
    assert len(events) >= 5  # attempts ended and scenes were reloaded on the way


def test_scene_engine_leaves_plugin_skills_on_minigrid() -> None:
    """A skill without a compiled test (here a subclass overriding ``succeeded``) has
    no scene engine; SceneGrids refuses it with a clear error."""
    reach = _built_in("reach")

    class Stricter(type(reach)):  # type: ignore[misc]
        def succeeded(self, before, after, target):  # type: ignore[no-untyped-def]
            return False

    envs = [SkillSceneEnv(Stricter(), "kix-r") for _ in range(2)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    assert not scene_engine_applies(envs) and scene_engine(envs) is None
    with pytest.raises(ValueError, match="built-in skill"):
        SceneGrids(envs)
    mixed = [SkillSceneEnv(reach, "kix-r"), SkillSceneEnv(reach, "kix-r", shaped=True)]
    assert not scene_engine_applies(mixed)


def test_pretraining_gives_the_same_run_on_either_engine(tmp_path, monkeypatch) -> None:
    """``kix train --stage skills``: every tensor, optimiser state, counter and metric
    the same with the scenes on the compiled engine as on minigrid, and the engine
    built once per skill on the compiled run only."""
    from tests.conftest import train_on_each_engine
    from tests.test_update_threads import _metadata, _metric_rows

    args = ["train", "--agent", "kix-a", "--env", "1dlhb", "--stage", "skills"]
    args += ["--skill", "pickup", "--pretrain-frames", "1536", "--envs", "4", "--seed", "2"]
    args += ["--skill-eval-episodes", "4"]
    runs, builds = train_on_each_engine(tmp_path, monkeypatch, args, SceneGrids)
    assert builds == [[4], [4]]  # the compiled run's scenes only
    compiled, reference = (load_file(str(run)) for run in runs)
    assert compiled.keys() == reference.keys()
    assert any(key.startswith("optim/skill:pickup") for key in compiled)
    for key in compiled:
        assert torch.equal(compiled[key], reference[key]), key
    assert _metadata(runs[0]) == _metadata(runs[1])
    assert _metric_rows(runs[0]) == _metric_rows(runs[1])
