"""The fast observation path and fast Φ/Ψ against minigrid's gen_obs and the reference Φ/Ψ."""

from __future__ import annotations

import numpy as np
import pytest
from minigrid.core.grid import Grid
from minigrid.core.world_object import Ball, Box, Door, Key, Wall

from kix_cli.envs import make_env
from kix_cli.envs.fast_view import FastObservationWrapper, visibility
from kix_cli.envs.planner import PlannerError, PrivilegedPlanner
from kix_cli.envs.tasks import locate
from kix_cli.knowledge import ObjectViewWrapper, phi, psi
from kix_cli.knowledge.fast_graphs import GraphCache, fast_graphs, fast_phi

TASKS = [0, 1, 2, 3, "1dlhb"]
N_ACTIONS = 6  # left, right, forward, pickup, drop, toggle ("done" is a no-op)
TOGGLE, PICKUP = 5, 3


# ----------------------------------------------------------------- comparisons
def assert_same_obs(ref: dict, fast: dict, where: str = "") -> None:
    assert set(fast) == set(ref), where
    assert fast["image"].dtype == ref["image"].dtype == np.uint8, where
    assert fast["image"].shape == ref["image"].shape == (7, 7, 3), where
    assert np.array_equal(fast["image"], ref["image"]), f"image differs {where}"
    assert fast["direction"] == ref["direction"], where
    assert fast["mission"] == ref["mission"], where
    assert fast["object_ids"].dtype == ref["object_ids"].dtype, where
    assert np.array_equal(fast["object_ids"], ref["object_ids"]), f"object_ids differ {where}"
    assert fast["carried_id"] == ref["carried_id"], where
    assert fast["carried_id"].dtype == ref["carried_id"].dtype, where


def _assert_arrays_equal(a: np.ndarray, b: np.ndarray, what: str) -> None:
    assert a.dtype == b.dtype, f"{what}: dtype {a.dtype} != {b.dtype}"
    assert a.shape == b.shape, f"{what}: shape {a.shape} != {b.shape}"
    assert np.array_equal(a, b), f"{what}: {a} != {b}"


def assert_same_graphs(
    ref_obs: dict, fast_obs: dict, where: str = "", cache: GraphCache | None = None
) -> None:
    g_ref = phi(ref_obs)
    k_ref = psi(g_ref)
    _assert_graphs_equal(fast_graphs(fast_obs), (g_ref, k_ref), where)
    assert fast_phi(fast_obs).edges() == g_ref.edges(), where
    if cache is not None:
        _assert_graphs_equal(cache(fast_obs), (g_ref, k_ref), f"cached {where}")


def _assert_graphs_equal(fast, ref, where: str) -> None:
    (g, k), (g_ref, k_ref) = fast, ref
    for field in ("ids", "types", "colors", "states", "positions", "edge_index", "edge_type"):
        _assert_arrays_equal(getattr(g, field), getattr(g_ref, field), f"phi.{field} {where}")
    assert g.carried == g_ref.carried, where
    for field in ("x", "edge_index", "edge_attr"):
        _assert_arrays_equal(getattr(k, field), getattr(k_ref, field), f"psi.{field} {where}")


# ------------------------------------------------------------ property test
def _drive(task, seeds, budget: int, policy: str, episode_cap: int, rng_seed: int = 0) -> dict:
    """Step a reference and a fast env in lockstep with the same actions; compare all."""
    ref = ObjectViewWrapper(make_env(task))
    fast = FastObservationWrapper(make_env(task))
    rng = np.random.default_rng(rng_seed)
    stats = {"steps": 0, "episodes": 0, "goal_moved": 0, "toggles": 0, "carrying": 0}
    cache = GraphCache(max_entries=500)  # small, so that it also starts over
    for seed in seeds:
        if stats["steps"] >= budget:
            break
        o_ref, _ = ref.reset(seed=seed)
        o_fast, _ = fast.reset(seed=seed)
        assert_same_obs(o_ref, o_fast, f"task {task} seed {seed} reset")
        assert_same_graphs(o_ref, o_fast, f"task {task} seed {seed} reset")
        planner = None if policy == "random" else PrivilegedPlanner(ref)
        stats["episodes"] += 1
        for t in range(episode_cap):
            explore = policy == "random" or (policy == "mixed" and rng.random() < 0.2)
            if explore:
                action = int(rng.integers(N_ACTIONS))
            else:
                try:
                    action = planner.act()
                except PlannerError:
                    break
            o_ref, r_ref, term_ref, trunc_ref, i_ref = ref.step(action)
            o_fast, r_fast, term_fast, trunc_fast, i_fast = fast.step(action)
            where = f"task {task} seed {seed} step {t} action {action}"
            assert (r_fast, term_fast, trunc_fast, i_fast) == (r_ref, term_ref, trunc_ref, i_ref)
            assert_same_obs(o_ref, o_fast, where)
            assert_same_graphs(o_ref, o_fast, where, cache)
            stats["steps"] += 1
            stats["goal_moved"] += bool(i_ref.get("goal_moved"))
            stats["toggles"] += action == TOGGLE
            stats["carrying"] += bool(o_ref["carried_id"])
            if term_ref or trunc_ref or stats["steps"] >= budget:
                break
    stats["cache_hits"] = cache.hits
    return stats


def _property(task, steps: int) -> None:
    # A third each: uniform random actions, the planner, and the planner with 20%
    # random actions (which drops, re-picks and toggles in states the planner avoids).
    third = steps // 3 + 1
    random = _drive(task, range(0, 10_000), third, "random", episode_cap=150)
    planned = _drive(task, range(1000, 11_000), third, "planner", episode_cap=2000)
    mixed = _drive(task, range(2000, 12_000), third, "mixed", episode_cap=400, rng_seed=1)
    total = random["steps"] + planned["steps"] + mixed["steps"]
    assert random["cache_hits"] > 0
    assert total >= steps
    # The trajectories did exercise what changes the grid.
    assert planned["carrying"] > 0 and random["toggles"] > 0
    if task == 3:
        assert planned["goal_moved"] > 0


@pytest.mark.parametrize("task", TASKS)
def test_fast_path_matches_reference_on_trajectories(task):
    _property(task, 2_000)


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_fast_path_matches_reference_over_10000_steps(task):
    _property(task, 10_000)


# ------------------------------------------------------------------ visibility
def test_visibility_table_matches_process_vis_on_random_views():
    rng = np.random.default_rng(0)
    for density in (0.1, 0.3, 0.5, 0.7):
        for _ in range(500):
            opaque = rng.random((7, 7)) < density
            grid = Grid(7, 7)
            for i, j in zip(*np.nonzero(opaque)):
                grid.set(int(i), int(j), Wall())
            expected = grid.process_vis(agent_pos=(3, 6))
            assert np.array_equal(visibility(opaque), expected), opaque.astype(int).T


def test_visibility_reproduces_the_diagonal_leak():
    # A wall straight ahead still lets minigrid see diagonally past it.
    opaque = np.zeros((7, 7), dtype=bool)
    opaque[:, 5] = True  # a wall across the whole row in front of the agent
    opaque[3, 5] = False
    grid = Grid(7, 7)
    for i in range(7):
        if i != 3:
            grid.set(i, 5, Wall())
    assert np.array_equal(visibility(opaque), grid.process_vis(agent_pos=(3, 6)))


# ----------------------------------------------------------------- edge cases
def _twins(task, seed: int = 0):
    ref = ObjectViewWrapper(make_env(task))
    fast = FastObservationWrapper(make_env(task))
    ref.reset(seed=seed)
    fast.reset(seed=seed)
    return ref, fast


def _observe_both(ref, fast) -> tuple[dict, dict]:
    """Observations after editing both envs' state outside step()."""
    fast.resync()
    return ref._add_ids(ref.unwrapped.gen_obs()), fast.observation()


def _edit(ref, fast, edit) -> None:
    edit(ref.unwrapped)
    edit(fast.unwrapped)


def test_agent_on_and_next_to_the_grid_border_sees_walls_outside():
    ref, fast = _twins(0)
    w, h = ref.unwrapped.grid.width, ref.unwrapped.grid.height
    poses = [(x, y) for x in (0, 1, w - 2, w - 1) for y in (0, 1, h // 2, h - 2, h - 1)]
    for pos in poses:
        for direction in range(4):

            def place(base, pos=pos, direction=direction):
                base.grid.set(*pos, None)  # the border wall itself, for the edge poses
                base.agent_pos, base.agent_dir = pos, direction

            _edit(ref, fast, place)
            o_ref, o_fast = _observe_both(ref, fast)
            assert_same_obs(o_ref, o_fast, f"pose {pos} dir {direction}")
            assert_same_graphs(o_ref, o_fast, f"pose {pos} dir {direction}")


@pytest.mark.parametrize("held", [Key("red"), Ball("blue"), Box("purple")])
def test_carried_object_is_drawn_at_the_agent_cell(held):
    ref, fast = _twins(2, seed=3)

    def hold(base):
        base.carrying = type(held)(held.color)

    _edit(ref, fast, hold)
    o_ref, o_fast = _observe_both(ref, fast)
    assert o_fast["carried_id"] > 0
    assert tuple(o_fast["image"][3, 6]) == held.encode()
    assert_same_obs(o_ref, o_fast)
    assert_same_graphs(o_ref, o_fast)


@pytest.mark.parametrize("state", ["open", "closed", "locked"])
def test_doors_in_every_state_occlude_like_minigrid(state):
    ref, fast = _twins(0, seed=5)
    width, height = ref.unwrapped.grid.width, ref.unwrapped.grid.height
    door_positions = [
        (x, y)
        for y in range(ref.unwrapped.grid.height)
        for x in range(ref.unwrapped.grid.width)
        if isinstance(ref.unwrapped.grid.get(x, y), Door)
    ]
    assert door_positions
    for x, y in door_positions:
        # Stand two cells from the door on each side, looking through it.
        for dx, dy, direction in ((-2, 0, 0), (2, 0, 2), (0, -2, 1), (0, 2, 3)):
            pos = (x + dx, y + dy)
            inside = 0 < pos[0] < width - 1 and 0 < pos[1] < height - 1
            if not inside or pos in door_positions:
                continue

            def setup(base, pos=pos, direction=direction, door=(x, y)):
                cell = base.grid.get(*door)
                cell.is_open, cell.is_locked = state == "open", state == "locked"
                base.grid.set(*pos, None)
                base.agent_pos, base.agent_dir = pos, direction

            _edit(ref, fast, setup)
            o_ref, o_fast = _observe_both(ref, fast)
            assert_same_obs(o_ref, o_fast, f"door {(x, y)} {state} from {pos}")
            assert_same_graphs(o_ref, o_fast, f"door {(x, y)} {state} from {pos}")


def _face(base, target) -> None:
    """Put the agent on a free cell next to ``target``, facing it."""
    for (dx, dy), direction in (((-1, 0), 0), ((0, -1), 1), ((1, 0), 2), ((0, 1), 3)):
        cell = (target[0] + dx, target[1] + dy)
        if base.grid.get(*cell) is None:
            base.agent_pos, base.agent_dir = cell, direction
            return
    raise AssertionError(f"no free cell next to {target}")


def test_toggling_doors_through_step_updates_the_cache():
    ref, fast = _twins(2, seed=1)
    base = ref.unwrapped
    door = next(d for d in base.get_room(1, 1).doors if d is not None)
    pos = locate(base, door)
    _edit(ref, fast, lambda b: _face(b, pos))
    fast.resync()
    for action in (TOGGLE, TOGGLE, 2, 2):  # locked without key: stays; then walk at it
        o_ref, *_ = ref.step(action)
        o_fast, *_ = fast.step(action)
        assert_same_obs(o_ref, o_fast, f"action {action}")
    _edit(ref, fast, lambda b: setattr(b, "carrying", Key(door.color)))
    for action in (TOGGLE, 2, TOGGLE, TOGGLE, 1, 1, 2):  # unlock, open/close, turn away
        o_ref, *_ = ref.step(action)
        o_fast, *_ = fast.step(action)
        assert_same_obs(o_ref, o_fast, f"action {action}")
        assert_same_graphs(o_ref, o_fast, f"action {action}")
    assert not fast.unwrapped.grid.get(*pos).is_locked


def test_box_toggled_through_step_reveals_its_contents():
    ref, fast = _twins(1, seed=2)
    pos = locate(ref.unwrapped, ref.unwrapped.goal_box)
    _edit(ref, fast, lambda b: _face(b, pos))
    fast.resync()
    o_ref, o_fast = _observe_both(ref, fast)
    assert tuple(o_fast["image"][3, 5]) == Box(ref.unwrapped.box_color).encode()
    for action in (TOGGLE, PICKUP):
        o_ref, *_ = ref.step(action)
        o_fast, *_ = fast.step(action)
        assert_same_obs(o_ref, o_fast, f"action {action}")
        assert_same_graphs(o_ref, o_fast, f"action {action}")
    # The ball was revealed, then picked up: the episode's goal.
    assert fast.unwrapped.carrying is fast.unwrapped.obj


def test_task3_goal_move_is_seen_by_the_fast_path():
    ref, fast = _twins(3, seed=4)
    planner = PrivilegedPlanner(ref)
    moved = False
    for _ in range(ref.unwrapped.max_steps):
        action = planner.act()
        o_ref, _r, term, trunc, info = ref.step(action)
        o_fast, *_rest, info_fast = fast.step(action)
        assert info_fast == info
        assert_same_obs(o_ref, o_fast)
        if info["goal_moved"]:
            moved = True
            # The fast obs matches minigrid's own gen_obs on the moved layout.
            assert np.array_equal(o_fast["image"], fast.unwrapped.gen_obs()["image"])
        if term or trunc:
            break
    assert moved and term


def test_fast_wrapper_does_not_call_gen_obs_while_stepping():
    fast = FastObservationWrapper(make_env(0))
    base = fast.unwrapped
    calls = []
    original = type(base).gen_obs
    type(base).gen_obs = lambda self: calls.append(1) or original(self)
    try:
        fast.reset(seed=0)
        for action in (0, 1, 2, 3, 4, 5):
            fast.step(action)
    finally:
        type(base).gen_obs = original
    assert calls == []
    # gen_obs works again outside the wrapper's step.
    assert base.gen_obs()["image"].shape == (7, 7, 3)


def test_fast_phi_rejects_observations_without_identities():
    with pytest.raises(KeyError):
        fast_phi({"image": np.zeros((7, 7, 3), dtype=np.uint8)})


def test_cached_graphs_are_shared_read_only():
    fast = FastObservationWrapper(make_env(0))
    obs, _ = fast.reset(seed=0)
    cache = GraphCache()
    first = cache(obs)
    again = cache(fast.observation())
    assert again[0] is first[0] and (cache.hits, cache.misses) == (1, 1)
    with pytest.raises(ValueError):
        first[0].positions[0, 0] = 5
    with pytest.raises(ValueError):
        first[1].x[0, 0] = 5.0
    # Operations that extend graphs copy, so they still work on cached ones.
    if first[0].num_nodes > 1:
        assert first[1].with_activation(1).edge_index.shape[1] == first[1].edge_index.shape[1] + 1


def test_identity_lookup_matches_reference_wrapper() -> None:
    """identity_of/object_of agree between the fast and the reference wrapper."""
    from kix_cli.envs.catalog import make_env
    from kix_cli.envs.fast_view import FastObservationWrapper
    from kix_cli.knowledge import ObjectViewWrapper

    fast = FastObservationWrapper(make_env(0))
    ref = ObjectViewWrapper(make_env(0))
    obs, _ = fast.reset(seed=3)
    ref.reset(seed=3)
    ids = [int(i) for i in np.unique(obs["object_ids"]) if i]
    assert ids
    for identity in ids:
        obj = fast.object_of(identity)
        assert obj is not None and fast.identity_of(obj) == identity
        twin = ref.object_of(identity)
        assert (twin.type, twin.color, twin.cur_pos) == (obj.type, obj.color, obj.cur_pos)
        assert ref.identity_of(twin) == identity
    assert fast.object_of(999) is None and ref.object_of(999) is None


def test_fast_graphs_reject_an_encoding_with_no_node() -> None:
    """A visible object cell (or the carried one) whose colour or state no node has
    is an error naming the cell's encoding, as in the Python passes."""
    image = np.zeros((7, 7, 3), dtype=np.uint8)
    ids = np.zeros((7, 7), dtype=np.int64)
    image[2, 3] = (4, 0, 7)  # a door with state 7
    ids[2, 3] = 5
    with pytest.raises(KeyError, match=r"\(4, 0, 7\)"):
        fast_graphs({"image": image, "object_ids": ids, "carried_id": 0})
    image[2, 3] = (4, 0, 0)
    graph, _ = fast_graphs({"image": image, "object_ids": ids, "carried_id": 0})
    assert graph.ids.tolist() == [0, 5]
    image[3, 6] = (5, 9, 0)  # the carried key, with colour 9
    with pytest.raises(KeyError, match=r"\(5, 9, 0\)"):
        fast_graphs({"image": image, "object_ids": ids, "carried_id": 8})
