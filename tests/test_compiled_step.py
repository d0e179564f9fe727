"""The compiled grid step is minigrid's step, bit for bit.

One batch holds every environment of the catalogue twice: one copy plays random
actions biased toward forward, pickup and toggle, the other follows the privileged
planner with some random actions mixed in (so doors get unlocked, keys carried,
balls moved and episodes won, which random play alone almost never does). minigrid
steps its environments with the same actions; after every step the compiled state
(every cell's encoding, every box's contents, the agent's pose, what it carries, the
step count, Task 3's move and its generator), reward, terminated, truncated, the
objects' identities and the observation image must be minigrid's. Episodes that end
are reset by minigrid and loaded again. The test also asserts that each kind of event
happened, so a quiet run cannot pass for a checked one.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from minigrid.core.constants import OBJECT_TO_IDX
from minigrid.core.world_object import Box

from kix_cli.envs.catalog import make_env
from kix_cli.envs.compiled_step import CompiledGrids, grid_state
from kix_cli.envs.planner import PrivilegedPlanner
from tests.compiled_play import Play, assert_seen, catalogue, long_play

_DOOR, _BOX = OBJECT_TO_IDX["door"], OBJECT_TO_IDX["box"]
_PICKUP, _DROP, _TOGGLE = 3, 4, 5


def _assert_same(compiled: CompiledGrids, n: int, env: gym.Env, where: str) -> None:
    """Compiled environment ``n`` against minigrid's ``env``: state and identities."""
    expected, got = grid_state(env), compiled.state(n)
    assert set(got) == set(expected)
    for key, value in expected.items():
        assert np.array_equal(np.asarray(got[key]), np.asarray(value)), f"{key} {where}"
    base = env.unwrapped
    objects, ids = compiled.objects(n), compiled.ids(n)
    contains = compiled.contains[n]
    cells = base.grid.grid
    width = base.grid.width
    for index, cell in enumerate(cells):
        number = int(ids[index % width, index // width])
        assert objects[number] is cell, f"object at {index % width, index // width} {where}"
        if isinstance(cell, Box):
            assert objects[int(contains[number])] is cell.contains, f"box contents {where}"
    held = int(compiled.carrying[n])
    assert objects[held] is base.carrying, f"carried object {where}"
    if compiled.rng_state(n) is not None:
        assert compiled.rng_state(n) == base.np_random.bit_generator.state, f"generator {where}"


def _events(before: dict[str, Any], after: dict[str, Any], action: int) -> list[str]:
    """What minigrid's step did, from its states before and after."""
    x, y, d = (int(v) for v in before["agent"])
    fx, fy = x + (1, 0, -1, 0)[d], y + (0, 1, 0, -1)[d]
    front, now = before["grid"][fx, fy], after["grid"][fx, fy]
    found = []
    if action == _TOGGLE and front[0] == _DOOR and now[2] == 0 and front[2] != 0:
        found.append("door unlocked" if front[2] == 2 else "door opened")
    if action == _TOGGLE and front[0] == _DOOR and now[2] == 1 and front[2] == 0:
        found.append("door closed")
    if action == _TOGGLE and front[0] == _BOX and now[0] != _BOX:
        found.append("box revealed" if now[0] != OBJECT_TO_IDX["empty"] else "box emptied")
    if action == _PICKUP and not before["carrying"].any() and after["carrying"].any():
        found.append("picked up")
    if action == _DROP and before["carrying"].any() and not after["carrying"].any():
        found.append("dropped")
    return found


def _play(ticks: int, seed: int) -> Counter[str]:
    """The batch's comparison over ``ticks`` steps; returns the events it saw."""
    names = catalogue()
    envs = [make_env(name) for name in names]
    play = Play(envs, seed)
    images = [play.reset(n)["image"] for n in range(len(envs))]
    compiled = CompiledGrids(envs)
    assert np.array_equal(compiled.images(), np.stack(images))
    rng = np.random.default_rng(seed)
    seen: Counter[str] = Counter()
    for tick in range(ticks):
        actions = play.actions(rng)
        before = [grid_state(env) for env in envs]
        result = compiled.step(actions)
        assert result.reward.dtype == np.float64
        images = compiled.images()
        for n, env in enumerate(envs):
            where = f"{names[n]} env {n} tick {tick}"
            obs, reward, terminated, truncated, info = env.step(int(actions[n]))
            assert result.reward[n] == reward, f"reward {where}"
            assert result.terminated[n] == terminated, f"terminated {where}"
            assert result.truncated[n] == truncated, f"truncated {where}"
            assert result.goal_moved[n] == info.get("goal_moved", False), f"move {where}"
            _assert_same(compiled, n, env, where)
            assert np.array_equal(images[n], obs["image"]), f"image {where}"
            seen.update(_events(before[n], grid_state(env), int(actions[n])))
            obs = play.end(n, reward, terminated, truncated, result.goal_moved[n], seen)
            if obs is not None:
                compiled.load(n, env)
                _assert_same(compiled, n, env, f"{where} after reset")
                assert np.array_equal(compiled.images()[n], obs["image"]), f"reset {where}"
    return seen


_EVENTS = (
    "door opened",
    "door closed",
    "door unlocked",
    "box revealed",
    "picked up",
    "dropped",
    "success",
    "truncated",
    "goal moved",
)


def test_compiled_step_is_minigrids() -> None:
    assert_seen(_play(320, seed=0), _EVENTS)  # 3,200 steps


@pytest.mark.slow
def test_compiled_step_is_minigrids_long() -> None:
    assert_seen(long_play(_play), _EVENTS)


@pytest.mark.parametrize(
    "env_id", ["MiniGrid-Empty-5x5-v0", "MiniGrid-LavaGapS5-v0", "MiniGrid-DoorKey-5x5-v0"]
)
def test_goal_and_lava(env_id: str) -> None:
    """minigrid's own goal and lava rules (the ObstructedMaze tasks have neither)."""
    envs = [gym.make(env_id) for _ in range(4)]
    for i, env in enumerate(envs):
        env.reset(seed=i)
    compiled = CompiledGrids(envs)
    rng = np.random.default_rng(0)
    ends: Counter[str] = Counter()
    episode = len(envs)
    for tick in range(600):
        actions = rng.choice(7, size=len(envs), p=[0.15, 0.15, 0.5, 0.06, 0.04, 0.08, 0.02])
        result = compiled.step(actions)
        images = compiled.images()
        for n, env in enumerate(envs):
            obs, reward, terminated, truncated, _ = env.step(int(actions[n]))
            where = f"{env_id} env {n} tick {tick}"
            assert result.reward[n] == reward, where
            assert result.terminated[n] == terminated, where
            assert result.truncated[n] == truncated, where
            _assert_same(compiled, n, env, where)
            assert np.array_equal(images[n], obs["image"]), where
            if terminated or truncated:
                ends["goal" if reward > 0 else "lava" if terminated else "truncated"] += 1
                env.reset(seed=episode)
                episode += 1
                compiled.load(n, env)
    expected = "lava" if "Lava" in env_id else "goal"
    assert ends[expected] > 0, dict(ends)


def test_refusals() -> None:
    """What the kernel would not reproduce is refused when loading, in one line."""
    corridor = gym.make("MiniGrid-KeyCorridorS3R1-v0")
    corridor.reset(seed=0)
    with pytest.raises(ValueError, match="own step rules"):
        CompiledGrids([corridor])
    rewarded = gym.wrappers.TransformReward(make_env("1dlhb"), lambda r: 2 * r)
    rewarded.reset(seed=0)
    with pytest.raises(ValueError, match="rewards or actions"):
        CompiledGrids([rewarded])
    env = make_env("1dlhb")
    env.reset(seed=0)
    compiled = CompiledGrids([env])
    with pytest.raises(ValueError, match="unknown action"):
        compiled.step([7])
    with pytest.raises(ValueError, match="expected 1 actions"):
        compiled.step([0, 1])
    assert int(compiled.step_count[0]) == 0  # refused before anything moved


def test_reload_grows_the_batch() -> None:
    """A bigger grid loaded into a batch sized for smaller ones keeps the others."""
    small = [make_env("1dlhb") for _ in range(2)]
    for i, env in enumerate(small):
        env.reset(seed=i)
    compiled = CompiledGrids(small)
    compiled.step([2, 5])
    for env, action in zip(small, (2, 5)):
        env.step(action)
    big = make_env("full")
    big.reset(seed=3)
    compiled.load(1, big)
    _assert_same(compiled, 0, small[0], "kept")
    _assert_same(compiled, 1, big, "loaded")
    for action in (0, 2, 5, 3):
        compiled.step([action, action])
        small[0].step(action)
        big.step(action)
        _assert_same(compiled, 0, small[0], "kept, stepped")
        _assert_same(compiled, 1, big, "loaded, stepped")


def test_stepping_on_after_the_end() -> None:
    """Without a reset, minigrid keeps stepping: holding the goal wins again on every
    pickup (ObstructedMazeEnv checks what is carried), on no other action, and
    truncation keeps being reported."""
    envs = [make_env("1dlhb") for _ in range(2)]
    for env in envs:
        env.reset(seed=7)
    compiled = CompiledGrids(envs)
    planner = PrivilegedPlanner(envs[0])
    won = 0
    for tick in range(400):
        action = (0, 2, 3, 5, 4, 3, 1, 3)[tick % 8] if won else planner.act()
        actions = [action, (2, 0, 5, 3)[tick % 4]]
        result = compiled.step(actions)
        for n, env in enumerate(envs):
            _, reward, terminated, truncated, _ = env.step(actions[n])
            where = f"env {n} tick {tick}"
            assert result.reward[n] == reward, where
            assert result.terminated[n] == terminated, where
            assert result.truncated[n] == truncated, where
            _assert_same(compiled, n, env, where)
            if n == 0 and terminated:
                won += 1
    assert won > 10  # the first win and the pickups after it
    assert result.truncated.all()  # 400 steps, past 1Dlhb's 288
