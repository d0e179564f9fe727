"""The compiled engine for PPO on plain observations: BASE's task steps, and skill
pretraining's scenes.

:class:`~kix_cli.learning.flat.FlatCollector` steps its environments through an
engine when the stage hands it one (``engine(envs)``, after the first resets): one
compiled call a tick instead of one minigrid step per environment. An engine has
two methods: ``step(actions)`` gives every environment's step as one
:class:`FlatSteps` of arrays, and ``reset(i)`` environment ``i``'s next episode.
minigrid stays the reference: it still resets every environment, which is then
loaded into the compiled grids, and ``tests/test_compiled_flat.py`` holds each
engine's rollouts to minigrid's own, bit for bit.

* :class:`ImageGrids`: BASE on a task, ``ImageObservation``'s (3, 7, 7) images.
* :class:`SceneGrids`: a built-in skill's pretraining scenes
  (:class:`~kix_cli.envs.scenes.SkillSceneEnv`): the 4-channel observation, and the
  skill's success and failure judged on the compiled snapshot rows
  (:mod:`~kix_cli.envs.compiled_judge`). A skill without a compiled test (a
  plugin, or a subclass of a built-in one) has no engine: its scenes step on
  minigrid, as before (:func:`scene_engine_applies`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from kix_registry.policy import encode_observation, encode_observations

from kix_cli.envs.compiled_judge import PYTHON
from kix_cli.envs.compiled_obs import SNAPSHOT_FIELDS
from kix_cli.envs.compiled_step import CompiledGrids
from kix_cli.envs.scenes import SkillSceneEnv


class FlatSteps(NamedTuple):
    """One step of every environment, what an engine's ``step`` returns."""

    obs: np.ndarray  # (N, C, 7, 7) float32
    reward: np.ndarray  # (N,) float64
    terminated: np.ndarray  # (N,) bool
    truncated: np.ndarray  # (N,) bool
    success: np.ndarray  # (N,) bool: the episodes that ended in success


_CELL = [SNAPSHOT_FIELDS.index("cell_x"), SNAPSHOT_FIELDS.index("cell_y")]


class ImageGrids:
    """BASE's engine: task environments under ``ImageObservation``, their steps in
    one compiled call, each observation the (3, 7, 7) float32 image."""

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        self.envs = list(envs)
        self.grids = CompiledGrids(self.envs, observe_every_state=False)

    def step(self, actions: np.ndarray) -> FlatSteps:
        stepped = self.grids.step(actions)
        images = np.ascontiguousarray(self.grids.images().transpose(0, 3, 1, 2), np.float32)
        # MiniGrid rewards only reaching the goal
        success = stepped.terminated & (stepped.reward > 0)
        return FlatSteps(images, stepped.reward, stepped.terminated, stepped.truncated, success)

    def reset(self, i: int) -> tuple[Any, dict[str, Any]]:
        """Environment ``i``'s next episode on minigrid, reloaded into the grids, after
        giving minigrid's generator the draws the compiled steps made."""
        env = self.envs[i]
        state = self.grids.rng_state(i)
        if state is not None:  # Task 3's move of the goal draws from it
            env.unwrapped.np_random.bit_generator.state = state
        reset = env.reset()
        self.grids.load(i, env)
        return reset


def scene_engine_applies(envs: Sequence[gym.Env]) -> bool:
    """Can :class:`SceneGrids` step ``envs``: scenes of one skill, variant and reward,
    the skill one of the built-in ones with its own compiled test?"""
    if not envs or not all(type(env) is SkillSceneEnv for env in envs):
        return False
    first = envs[0]
    same = all(
        env.skill is first.skill and env.variant == first.variant and env.shaped == first.shaped
        for env in envs
    )
    return same and CompiledGrids.judge_kind(first.skill) != PYTHON


class SceneGrids:
    """Skill pretraining's engine: :class:`SkillSceneEnv` scenes of one built-in skill.

    A step is the grids' step, every observation and every (scene, target) snapshot
    in one compiled call each, and the skill's test on the snapshot rows: what
    ``SkillSceneEnv.step`` computes from minigrid, its ``InteractionState`` objects and
    the skill's ``succeeded`` and ``failed``, for every scene at once.
    """

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        if not scene_engine_applies(envs):
            raise ValueError(
                "SceneGrids steps scenes of one built-in skill (one variant, one reward); "
                "step others on minigrid"
            )
        self.envs: list[SkillSceneEnv] = list(envs)  # type: ignore[arg-type]
        first = self.envs[0]
        self.kind = CompiledGrids.judge_kind(first.skill)
        self.budget = first.budget
        count = len(self.envs)
        # The grids step each scene's FastObservationWrapper state: the identities it
        # gave in the reset's view go on from there.
        self.grids = CompiledGrids([env.wrapper for env in self.envs], observe_every_state=False)
        self.targets = np.zeros(count, dtype=np.int32)  # each attempt's target id
        self.before = np.zeros((count, len(SNAPSHOT_FIELDS)), dtype=np.int64)
        self.steps = np.zeros(count, dtype=np.int64)
        for i in range(count):
            self._start(i)

    def _start(self, i: int) -> None:
        """Attempt ``i`` begins (its scene just loaded): its target's id, and the
        snapshot at reset that ``SkillSceneEnv`` keeps as ``before``."""
        target = self.envs[i].target
        ids = [k for k, obj in enumerate(self.grids.objects(i)) if obj is target]
        if not ids:
            raise ValueError(f"scene {i}'s target is not among its loaded objects")
        self.targets[i] = ids[0]
        self.before[i] = self.grids.snapshots([i], [ids[0]])[0]
        self.steps[i] = 0

    def step(self, actions: np.ndarray) -> FlatSteps:
        grids = self.grids
        stepped = grids.step(actions)
        image, _, object_ids, _, _ = grids.observations()
        count = len(self.envs)
        every = np.arange(count)
        # the target's identity in each scene, 0 while it has not been seen
        obs = encode_observations(
            image, object_ids, np.maximum(grids.ident[every, self.targets], 0)
        )
        # SkillSceneEnv's after: from_env(previous=before), the reset's cell kept
        after = grids.snapshots(every, self.targets, self.before[:, _CELL])
        succeeded, gone = grids.judge(np.full(count, self.kind), self.before, after)
        self.steps += 1
        # SkillSceneEnv.step's rules: success ends it with the reward; else the skill's
        # failure (Skill.failed: the target gone, or the budget spent) ends it,
        # terminated if the target is gone; minigrid's own limit truncates.
        failed = ~succeeded & (gone | (self.steps >= self.budget))
        terminated = succeeded | (failed & gone)
        truncated = (failed & ~gone) | (stepped.truncated & ~terminated)
        reward = np.zeros(count, dtype=np.float64)
        for i in np.flatnonzero(succeeded).tolist():
            reward[i] = self.envs[i].success_reward(int(self.steps[i]))
        return FlatSteps(obs, reward, terminated, truncated, reward > 0.0)

    def reset(self, i: int) -> tuple[Any, dict[str, Any]]:
        """Scene ``i``'s next attempt: generated by minigrid, then loaded and observed
        here (the identities numbered afresh, as the scene's wrapper numbers them)."""
        env = self.envs[i]
        env.reset_unobserved()
        grids = self.grids
        grids.load(i, env.scene)
        self._start(i)
        obs = grids.observation_dicts_of([i])[0]
        target = grids.identity(i, int(self.targets[i]))
        return encode_observation(obs["image"], obs["object_ids"], target), {}


__all__ = ["FlatSteps", "ImageGrids", "SceneGrids", "scene_engine_applies"]
