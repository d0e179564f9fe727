"""The task variants' defining properties, over many seeds, and their solvability."""

from __future__ import annotations

from collections import deque

import gymnasium as gym
import numpy as np
import pytest
from minigrid.core.world_object import Box, Key

import kix_cli  # noqa: F401  (registers the KIX/* IDs)
from kix_cli.envs import ENVS, UnknownEnvError, make_env, resolve_env, task_spec
from kix_cli.envs.planner import PrivilegedPlanner, run_planner_episode
from kix_cli.envs.tasks import CENTRAL_ROOM, interior_room, locate

SEEDS = range(200)
# Seed sweeps: the first 40 seeds by default, all 200 with the slow tests.
SEED_SPLIT = [
    pytest.param(SEEDS[:40], id="first-40"),
    pytest.param(SEEDS[40:], id="the-rest", marks=pytest.mark.slow),
]


def _layout(env: gym.Env) -> np.ndarray:
    return env.unwrapped.grid.encode()


def test_every_kix_id_is_registered_and_makes_its_class():
    for spec in ENVS:
        env = gym.make(spec.id)
        env.reset(seed=0)
        assert env.unwrapped.__class__.__name__ == spec.entry_point.split(":")[1]


def test_short_names_resolve():
    assert resolve_env("full") == "KIX/ObstructedMaze-Full-Task0-v0"
    assert resolve_env("1Dlhb") == "KIX/ObstructedMaze-1Dlhb-v0"
    assert resolve_env("task2") == "KIX/ObstructedMaze-Full-Task2-v0"
    assert resolve_env("MiniGrid-ObstructedMaze-1Dlhb-v0") == "MiniGrid-ObstructedMaze-1Dlhb-v0"
    assert task_spec(3).id == "KIX/ObstructedMaze-Full-Task3-v0"
    with pytest.raises(UnknownEnvError, match="unknown environment"):
        resolve_env("no-such-env")
    with pytest.raises(UnknownEnvError, match="task 4"):
        task_spec(4)


def test_task0_is_obstructedmaze_full_v1():
    ours, theirs = make_env(0), gym.make("MiniGrid-ObstructedMaze-Full-v1")
    for seed in range(20):
        a, _ = ours.reset(seed=seed)
        b, _ = theirs.reset(seed=seed)
        assert np.array_equal(_layout(ours), _layout(theirs))
        assert np.array_equal(a["image"], b["image"])


def test_transfer_env_is_1dlhb_v0():
    ours, theirs = make_env("1dlhb"), gym.make("MiniGrid-ObstructedMaze-1Dlhb-v0")
    for seed in range(20):
        ours.reset(seed=seed)
        theirs.reset(seed=seed)
        assert np.array_equal(_layout(ours), _layout(theirs))


def test_task1_goal_is_inside_a_box_in_its_corner_room():
    task0, task1 = make_env(0), make_env(1)
    for seed in SEEDS:
        task0.reset(seed=seed)
        task1.reset(seed=seed)
        base0, base1 = task0.unwrapped, task1.unwrapped
        goal = base1.obj
        assert goal.type == "ball" and goal.color == "blue"
        assert locate(base1, goal) is None, "the ball must not lie on the floor"
        boxes = [c for c in base1.grid.grid if isinstance(c, Box) and c.contains is goal]
        assert len(boxes) == 1
        box_pos = locate(base1, boxes[0])
        # Same layout as Task 0 except that the ball's cell now holds a box.
        assert box_pos == locate(base0, base0.obj)
        room = interior_room(base1, box_pos)
        assert room is not None and room.top != base1.get_room(*CENTRAL_ROOM).top
        diff = np.argwhere((_layout(task0) != _layout(task1)).any(axis=2))
        assert [tuple(p) for p in diff] == [box_pos]


def test_task1_toggling_the_box_reveals_the_ball():
    env = make_env(1)
    env.reset(seed=3)
    base = env.unwrapped
    box_pos = next(
        (i % base.width, i // base.width)
        for i, c in enumerate(base.grid.grid)
        if isinstance(c, Box) and c.contains is base.obj
    )
    base.grid.get(*box_pos).toggle(base, box_pos)
    assert base.grid.get(*box_pos) is base.obj


def _reachable_in_room(base, room, start, movable=()):
    """Object cells of ``room``'s interior the agent can face, walking over empty cells
    and over ``movable`` objects (which it can pick up and set aside)."""
    seen, faced, queue = {start}, set(), deque([start])
    while queue:
        x, y = queue.popleft()
        for nxt in ((x + 1, y), (x - 1, y), (x, y + 1), (x, y - 1)):
            if interior_room(base, nxt) is not room or nxt in seen:
                continue
            cell = base.grid.get(*nxt)
            if cell is not None:
                faced.add(nxt)
            if cell is None or cell in movable:
                seen.add(nxt)
                queue.append(nxt)
    return faced


def test_task2_central_doors_locked_with_loose_matching_keys_reachable():
    task0, task2 = make_env(0), make_env(2)
    for seed in SEEDS:
        task0.reset(seed=seed)
        task2.reset(seed=seed)
        base = task2.unwrapped
        center = base.get_room(*CENTRAL_ROOM)
        doors = [d for d in center.doors if d is not None]
        assert len(doors) == 4 and all(d.is_locked and not d.is_open for d in doors)
        assert all(not d.is_locked for d in task0.unwrapped.get_room(*CENTRAL_ROOM).doors)
        keys = [k for k in base.central_keys]
        assert sorted(k.color for k in keys) == sorted(d.color for d in doors)
        start = tuple(int(v) for v in base.agent_pos)
        # Some key can be picked up at once, and every key once the others are set aside.
        assert any(locate(base, k) in _reachable_in_room(base, center, start) for k in keys)
        faced = _reachable_in_room(base, center, start, movable=keys)
        for key in keys:
            pos = locate(base, key)
            assert pos is not None, "keys lie on the floor, not in boxes"
            assert interior_room(base, pos) is center
            assert pos in faced, f"seed {seed}: key at {pos} cannot be reached"
        # No key of the central room hides in a box.
        for cell in base.grid.grid:
            if isinstance(cell, Box) and cell.contains is not None:
                assert cell.contains not in keys


@pytest.mark.parametrize("seeds", SEED_SPLIT)
def test_task3_goal_moves_once_on_first_entry_to_a_neighbouring_room(seeds):
    env = make_env(3)
    for seed in seeds:
        env.reset(seed=seed)
        base = env.unwrapped
        planner = PrivilegedPlanner(env)
        goal_room = interior_room(base, locate(base, base.obj))
        start = locate(base, base.obj)
        doorways = {p for p, d in zip(goal_room.door_pos, goal_room.doors) if d is not None}
        positions, moved_steps, entered_at = [start], [], None
        for _ in range(base.max_steps):
            obs, _reward, terminated, truncated, info = env.step(planner.act())
            inside = base.in_goal_room(base.agent_pos)
            pos = tuple(int(v) for v in base.agent_pos)
            assert inside == (interior_room(base, pos) is goal_room or pos in doorways)
            if inside and entered_at is None:
                entered_at = base.step_count
            if info["goal_moved"]:
                moved_steps.append(base.step_count)
                # The observation of that step already shows the moved ball.
                assert np.array_equal(obs["image"], base.gen_obs()["image"])
            where = locate(base, base.obj)
            if where is not None and where != positions[-1]:
                positions.append(where)
            if terminated or truncated:
                break
        assert terminated, f"seed {seed}: planner did not finish"
        assert moved_steps == [entered_at], f"seed {seed}: moves {moved_steps}, entry {entered_at}"
        assert len(positions) == 2, f"seed {seed}: goal positions {positions}"
        step, old, new = base.goal_move
        assert (step, old, new) == (entered_at, start, positions[1])
        new_room = interior_room(base, new)
        assert new_room is not None and new_room is not goal_room
        joined = [r for r, d in zip(goal_room.neighbors, goal_room.doors) if d is not None]
        assert new_room in joined


@pytest.mark.parametrize("seeds", SEED_SPLIT)
@pytest.mark.parametrize("env_name", ["full", "task1", "task2", "task3", "1dlhb"])
def test_planner_solves_every_seed(env_name, seeds):
    env = make_env(env_name)
    for seed in seeds:
        episode = run_planner_episode(env, seed)
        assert episode.success, f"{env_name} seed {seed}: {episode}"
        max_steps = env.unwrapped.max_steps
        # minigrid's reward, unchanged by the task variants.
        assert episode.episode_return == pytest.approx(1 - 0.9 * episode.steps / max_steps)
        assert env.unwrapped.carrying is env.unwrapped.obj


def test_episode_ends_only_when_the_blue_ball_is_picked_up():
    env = make_env(2)
    env.reset(seed=1)
    base = env.unwrapped
    key = base.central_keys[0]
    pos = locate(base, key)
    # Stand next to a central key, face it and pick it up: not the goal, no reward.
    for cell, direction in (((pos[0] - 1, pos[1]), 0), ((pos[0] + 1, pos[1]), 2)):
        if base.grid.get(*cell) is None:
            base.agent_pos, base.agent_dir = cell, direction
            break
    _obs, reward, terminated, _t, _i = env.step(base.actions.pickup)
    assert isinstance(key, Key)
    assert base.carrying is key and reward == 0 and not terminated


@pytest.mark.parametrize("wrapper", ["ObjectViewWrapper", "FastObservationWrapper"])
def test_wrapped_envs_pass_gymnasiums_check_env(wrapper):
    """The observation wrappers record their constructor arguments, so gymnasium can
    rebuild a wrapped env from its spec, and check_env accepts it."""
    import warnings

    from gymnasium.utils.env_checker import check_env

    from kix_cli.envs.fast_view import FastObservationWrapper
    from kix_cli.knowledge.view import ObjectViewWrapper

    cls = {"ObjectViewWrapper": ObjectViewWrapper, "FastObservationWrapper": FastObservationWrapper}
    env = cls[wrapper](make_env("1dlhb"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minigrid's own space warnings
        check_env(env, skip_render_check=True)
    assert env.spec.additional_wrappers[-1].name == wrapper


def test_gymnasium_make_with_the_module_prefix_needs_no_import_first():
    """gymnasium 1.x's ``make("kix_cli:KIX/...")`` imports kix_cli itself (as SB3 and
    CleanRL scripts make an environment by name), and the spec carries the step limit."""
    import subprocess
    import sys

    from kix_cli.envs.catalog import ENVS

    code = (
        "import sys, gymnasium as gym\n"
        "assert 'kix_cli' not in sys.modules\n"
        "for env_id in sys.argv[1:]:\n"
        "    env = gym.make('kix_cli:' + env_id)\n"
        "    print(env_id, env.spec.max_episode_steps, env.unwrapped.max_steps)\n"
    )
    ids = [spec.id for spec in ENVS]
    result = subprocess.run(
        [sys.executable, "-c", code, *ids], capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    rows = [line.split() for line in result.stdout.splitlines()]
    assert [row[0] for row in rows] == ids
    for spec, (_, limit, own) in zip(ENVS, rows, strict=True):
        assert int(limit) == int(own) == spec.max_episode_steps


def test_the_step_limit_truncates_where_minigrid_does():
    import gymnasium as gym

    env = gym.make("KIX/ObstructedMaze-1Dlhb-v0")
    env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        _, _, terminated, truncated, _ = env.step(6)  # "done": a no-op in ObstructedMaze
        steps += 1
        assert not terminated
    assert steps == env.spec.max_episode_steps == env.unwrapped.max_steps == 288
