"""BASE's collection on the compiled engine against minigrid's own steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kix_registry.nets import KixCNNPolicy

from kix_cli.envs.catalog import make_task_envs
from kix_cli.learning.config import TrainConfig
from kix_cli.learning.flat import FlatCollector, ImageObservation, stream_generator
from kix_cli.learning.ppo import PPOConfig
from kix_cli.training.stages import base_engine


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
    assert compiled._grids is not None and plain._grids is None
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
