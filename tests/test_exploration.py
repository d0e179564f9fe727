"""The agent's own map, frontier exploration and failing fast (beyond the paper)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from kix_registry.manager import discover
from minigrid.core.world_object import Ball, Door, Key, Wall

from kix_cli.envs.catalog import make_env
from kix_cli.envs.fast_view import FastObservationWrapper
from kix_cli.execution.runner import KixRunner
from kix_cli.interaction.recommender import EXPLORE, Recommender
from kix_cli.knowledge.egomap import FORWARD, EgoMap
from kix_cli.knowledge.fast_graphs import fast_graphs
from kix_cli.knowledge.metapolicy import MetaPolicy, MetaPolicyConfig
from kix_cli.learning.config import TrainConfig, make_config
from kix_cli.learning.stats import RunStats
from kix_cli.training import meta_interactions
from tests.scenes import FixedAction, Scene


def _own_frame(base, start) -> tuple[int, int, int]:
    """The true pose, expressed in the frame the map dead-reckons in."""
    (x0, y0), d0 = start
    dx, dy = int(base.agent_pos[0]) - x0, int(base.agent_pos[1]) - y0
    for _ in range(d0):  # rotate the displacement back by the starting heading
        dx, dy = dy, -dx
    return dx, dy, (int(base.agent_dir) - d0) % 4


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dead_reckoning_tracks_the_true_pose(seed: int) -> None:
    """The map never reads the pose, yet after 1,500 random actions (bumping into
    walls, doors and objects) it still knows exactly where the agent is."""
    env = FastObservationWrapper(make_env("full"))
    obs, _ = env.reset(seed=seed)
    base = env.unwrapped
    ego = EgoMap(max(base.width, base.height))
    ego.reset(obs["image"])
    start = (tuple(int(v) for v in base.agent_pos), int(base.agent_dir))
    centre = ego.size // 2
    rng = np.random.default_rng(seed)
    for _ in range(1500):
        action = int(rng.choice([0, 1, 2, 2, 2, 3, 4, 5]))
        after, *_ = env.step(action)
        ego.step(obs["image"], action, after["image"])
        obs = after
        x, y, d = _own_frame(base, start)
        assert (ego.x - centre, ego.y - centre, ego.dir) == (x, y, d)
    assert ego.seen_fraction() > 0.05


def _walled_scene(build):
    env = FastObservationWrapper(Scene(build))
    obs, _ = env.reset(seed=0)
    ego = EgoMap(11)
    ego.reset(obs["image"])
    return env, obs, ego


def test_frontier_plan_ends_facing_a_cell_never_seen() -> None:
    def build(env):
        env.agent_pos, env.agent_dir = (5, 5), 0  # facing east; west of it is unseen

    env, obs, ego = _walled_scene(build)
    plan = ego.plan_frontier()
    assert plan, "the room behind the agent is unseen, so there is a frontier"
    # Where the plan ends, on the map it was planned on: facing an unseen cell.
    vec = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}
    x, y, d = ego.x, ego.y, ego.dir
    for action in plan:
        if action == FORWARD:
            assert ego.walkable(x + vec[d][0], y + vec[d][1])  # only over known free cells
            x, y = x + vec[d][0], y + vec[d][1]
        else:
            d = (d + (1 if action == 1 else -1)) % 4
    faced = (x + vec[d][0], y + vec[d][1])
    assert ego.unseen(*faced)
    for action in plan:
        after, *_ = env.step(action)
        ego.step(obs["image"], action, after["image"])
        obs = after
    assert (ego.x, ego.y, ego.dir) == (x, y, d)
    assert not ego.unseen(*faced)  # walking the plan brought it into view


def test_no_frontier_inside_a_fully_seen_closed_room() -> None:
    def build(env):
        # A 3x3 closet around the agent, closed by a locked door: nothing to explore.
        for x in range(3, 8):
            for y in range(3, 8):
                if x in (3, 7) or y in (3, 7):
                    env.grid.set(x, y, Wall())
        env.grid.set(7, 5, Door("red", is_locked=True))
        env.agent_pos, env.agent_dir = (5, 5), 0

    env, obs, ego = _walled_scene(build)
    for action in (0, 0, 0):  # look all round
        after, *_ = env.step(action)
        ego.step(obs["image"], action, after["image"])
        obs = after
    assert ego.plan_frontier() == []


def _walk(ego: EgoMap, plan: list[int]) -> tuple[int, int, int]:
    """Where a plan ends on the map it was planned on (only over known free cells)."""
    vec = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}
    x, y, d = ego.x, ego.y, ego.dir
    for action in plan:
        if action == FORWARD:
            assert ego.walkable(x + vec[d][0], y + vec[d][1])
            x, y = x + vec[d][0], y + vec[d][1]
        else:
            d = (d + (1 if action == 1 else -1)) % 4
    return x, y, d


def _closed_room(env) -> None:
    """A 5x3 room with the agent in its middle, facing east: nothing beyond it to see."""
    for x in range(2, 9):
        for y in range(3, 8):
            if x in (2, 8) or y in (3, 7):
                env.grid.set(x, y, Wall())
    env.agent_pos, env.agent_dir = (5, 5), 0


def _play(env, ego: EgoMap, obs, actions) -> dict:
    """Step the world and the agent's map together; the last observation."""
    for action in actions:
        after, *_ = env.step(action)
        ego.step(obs["image"], action, after["image"])
        obs = after
    return obs


def test_revisit_walks_back_to_the_cell_seen_longest_ago() -> None:
    """In a closed room with nothing left unseen, the revisiting walk ends on the
    free cell whose last sighting is the oldest: the one behind the agent."""

    env, obs, ego = _walled_scene(_closed_room)
    obs = _play(env, ego, obs, (0, 0, 0, 0, FORWARD, FORWARD))  # look all round, go east
    assert ego.plan_frontier() == []
    plan = ego.plan_revisit()
    x, y, _ = _walk(ego, plan)
    free = [(cx, cy) for cx in range(ego.size) for cy in range(ego.size) if ego.walkable(cx, cy)]
    oldest = min(int(ego.seen_at[c]) for c in free)
    assert int(ego.seen_at[x, y]) == oldest
    assert x < ego.x  # back west, where the agent stood looking round
    # Once there and looking, that part of the map is fresh again.
    _play(env, ego, obs, plan)
    assert int(ego.seen_at[x, y]) == ego.clock


@pytest.mark.parametrize("carried", ["red", "blue", None])
def test_directed_walk_faces_the_locked_door_of_the_key_in_hand(carried) -> None:
    """The agent saw a locked red door, turned away and walked off; with the red key
    in hand the walk leads back to face it, with another key or none there is none."""

    def build(env):
        for y in range(1, 10):
            env.grid.set(7, y, Wall())
        env.grid.set(7, 5, Door("red", is_locked=True))
        env.agent_pos, env.agent_dir = (5, 5), 0  # facing the door

    env, obs, ego = _walled_scene(build)
    env.unwrapped.carrying = Key(carried) if carried else None  # reset() empties the hands
    obs = _play(env, ego, obs, (0, 0, FORWARD, FORWARD, 0))  # turn round, west, look north
    plan = ego.plan_to_unlock(obs["image"])
    if carried != "red":
        assert plan == []
        return
    x, y, d = _walk(ego, plan)
    vec = {0: (1, 0), 1: (0, 1), 2: (-1, 0), 3: (0, -1)}
    faced = ego.cells[x + vec[d][0], y + vec[d][1]]
    assert tuple(int(v) for v in faced) == (4, 0, 2)  # door, red, locked
    for action in plan:  # and in the world: the door is in front
        obs, *_ = env.step(action)
    base = env.unwrapped
    front = base.grid.get(*base.front_pos)
    assert front is not None and front.type == "door" and front.is_locked


@pytest.mark.parametrize("carried", ["red", None])
def test_each_explore_mode_is_one_explorer_planning_on_the_same_map(carried) -> None:
    """The four modes behind one interface: step never walks, frontier walks to the
    nearest unseen cell, revisit too while there is one, and directed first walks to
    the door of the key in hand (a walk new objects in view do not end)."""
    from kix_cli.execution.exploration import EXPLORERS, Walk, explorer
    from kix_cli.learning.choices import EXPLORE_MODES

    assert tuple(EXPLORERS) == EXPLORE_MODES

    def build(env):
        for y in range(1, 10):
            env.grid.set(7, y, Wall())
        env.grid.set(7, 5, Door("red", is_locked=True))
        env.agent_pos, env.agent_dir = (5, 5), 0

    env, obs, ego = _walled_scene(build)
    env.unwrapped.carrying = Key(carried) if carried else None
    obs = _play(env, ego, obs, (0, 0, FORWARD, FORWARD, 0))
    image = obs["image"]
    frontier, unlock = ego.plan_frontier(), ego.plan_to_unlock(image)
    assert frontier and bool(unlock) == (carried == "red")
    assert explorer("step").plan(ego, image) is None
    assert explorer("frontier").plan(ego, image) == Walk(frontier)
    assert explorer("revisit").plan(ego, image) == Walk(frontier)
    expected = Walk(unlock, interruptible=False) if unlock else Walk(frontier)
    assert explorer("directed").plan(ego, image) == expected


@pytest.mark.parametrize("mode", ["step", "frontier", "revisit", "directed"])
def test_explore_modes_walk_only_where_they_say(mode: str) -> None:
    """Nothing to explore in a closed room: step and frontier take single random
    steps (step mode keeps to them even with fail-fast's map), revisit walks."""

    skills, policies = _skills_and_policies()
    env = FastObservationWrapper(Scene(_closed_room))
    runner = KixRunner(
        [env], _recommender(True), skills, policies, "kix-r", 0, explore_mode=mode, fail_fast=True
    )
    for _ in range(200):
        runner.tick()
    walked = runner.explore_steps
    if mode == "step":
        assert walked == 0
    elif mode == "frontier":
        assert 0 < walked < 20  # the few steps to look round, then nothing left unseen
    else:  # revisit, and directed with no key in hand
        assert walked > 100


def test_a_door_behind_its_blocking_ball_is_not_approachable() -> None:
    env, obs, ego = _walled_scene(_door_behind_a_ball(key=(5, 3)))
    graph, _ = fast_graphs(obs)
    nodes = {graph.node(k)["type"]: k for k in range(1, graph.num_nodes)}
    door, ball, key = (graph.positions[nodes[t]] for t in ("door", "ball", "key"))
    assert not ego.approachable(*ego.to_map(int(door[0]), int(door[1])))
    assert ego.approachable(*ego.to_map(int(ball[0]), int(ball[1])))
    assert ego.approachable(*ego.to_map(int(key[0]), int(key[1])))


def locked_door_ahead(env) -> None:
    """A wall with a locked red door in it, right in front of the agent."""
    for y in range(1, 10):
        env.grid.set(7, y, Wall())
    env.grid.set(7, 5, Door("red", is_locked=True))
    env.agent_pos, env.agent_dir = (6, 5), 0


def _skills_and_policies():
    registry = discover()
    names = registry.interaction_names("kix-r")
    skills = {n: registry.get(n).skill for n in names}
    policies = {n: FixedAction(FORWARD) for n in names}
    return skills, policies


def scene_runner(build, recommender, skills, policies, **options) -> KixRunner:
    """A KIX-R runner on one ``Scene(build)`` (seed 0)."""
    env = FastObservationWrapper(Scene(build))
    return KixRunner([env], recommender, skills, policies, "kix-r", seed=0, **options)


def _door_behind_a_ball(key: tuple[int, int]):
    """A wall across x = 8 with a locked red door; the only near-side cell beside the
    door holds a ball, a red key lies at ``key``."""

    def build(env):
        for y in range(1, 10):
            env.grid.set(8, y, Wall())
        env.grid.set(8, 5, Door("red", is_locked=True))
        env.grid.set(7, 5, Ball("green"))
        env.grid.set(*key, Key("red"))
        env.agent_pos, env.agent_dir = (4, 5), 0

    return build


def _recommender(explore: bool) -> Recommender:
    registry = discover()
    names = meta_interactions(registry, "kix-r")
    skills = {n: registry.get(n).skill for n in names}
    torch.manual_seed(0)
    interactions = [*names, EXPLORE] if explore else names
    return Recommender.for_skills(MetaPolicy(MetaPolicyConfig(interactions=interactions)), skills)


@pytest.mark.parametrize(
    ("fail_fast", "preconditions"), [(False, True), (True, True), (True, False)]
)
def test_fail_fast_ends_an_impossible_open_after_one_step(
    fail_fast: bool, preconditions: bool
) -> None:
    """Only a locked door is in view: ``open`` and ``open-with-key`` (no key in hand)
    cannot succeed. Without fail-fast each attempt runs the skill's whole budget; so
    it does with fail-fast on the agent's map alone (the learned preset): the door is
    within reach, and no declared precondition is checked."""

    def build(env):
        for y in range(1, 10):
            env.grid.set(7, y, Wall())
        env.grid.set(7, 5, Door("red", is_locked=True))
        env.agent_pos, env.agent_dir = (6, 5), 0  # right in front of the door

    skills, policies = _skills_and_policies()
    env = FastObservationWrapper(Scene(build))
    runner = KixRunner(
        [env],
        _recommender(False),
        skills,
        policies,
        "kix-r",
        seed=0,
        fail_fast=fail_fast,
        fail_fast_preconditions=preconditions,
    )
    transitions = []
    while len(transitions) < 6:
        transitions += [t for _, t in runner.tick().transitions]
    assert {t.interaction for t in transitions} <= {"open", "open-with-key"}
    assert not any(t.success for t in transitions)
    cut = fail_fast and preconditions
    steps = {t.steps for t in transitions}
    assert steps == ({1} if cut else {8})
    assert (runner.fast_failures > 0) == cut
    assert sum(runner.failed_attempts.values()) == len(transitions)


def test_frontier_exploration_is_one_decision_of_many_steps() -> None:
    def build(env):
        env.agent_pos, env.agent_dir = (5, 5), 0
        env.grid.set(6, 5, Key("red"))  # the one object in view; the room behind is unseen

    skills, policies = _skills_and_policies()
    env = FastObservationWrapper(Scene(build))
    runner = KixRunner(
        [env], _recommender(True), skills, policies, "kix-r", seed=0, explore_mode="frontier"
    )
    explores = []
    for _ in range(300):
        explores += [t for _, t in runner.tick().transitions if t.interaction == EXPLORE]
    assert explores and max(t.steps for t in explores) > 1
    assert runner.explore_steps >= sum(t.steps for t in explores)
    assert runner.maps[0] is not None and runner.maps[0].seen_fraction() > 0.2


def test_unknown_explore_mode_is_refused() -> None:
    skills, policies = _skills_and_policies()
    env = FastObservationWrapper(Scene(lambda env: None))
    with pytest.raises(ValueError, match="explore mode"):
        KixRunner([env], _recommender(True), skills, policies, "kix-r", 0, explore_mode="walk")


def test_old_checkpoints_keep_random_step_exploration() -> None:
    old = TrainConfig.from_dict({"agent": "kix-r"})
    assert old.explore_mode == "step" and not old.fail_fast
    assert make_config("paper").explore_mode == "step" and not make_config("paper").fail_fast


def test_interaction_statistics_report_failures_and_their_steps() -> None:
    stats = RunStats()
    for success, steps in [(True, 3), (False, 1), (False, 9)]:
        stats.add_decision("open", success, steps)
    summary = stats.summary()
    assert summary["interaction_failed/open"] == pytest.approx(2 / 3)
    assert summary["failed_steps/open"] == pytest.approx(5.0)
    assert summary["interaction_steps/open"] == pytest.approx(13 / 3)
    copy = RunStats()
    copy.replay(stats.drain())
    assert copy.summary()["failed_steps/open"] == pytest.approx(5.0)
    stats.add_decision(EXPLORE, False, 12)  # exploring has steps, no success to judge
    summary = stats.summary()
    assert (
        summary["interaction_steps/explore"] == 12 and "interaction_failed/explore" not in summary
    )


@pytest.mark.parametrize("masked", [False, True])
def test_unreachable_targets_are_not_offered(masked: bool) -> None:
    """A locked door behind its blocking ball, a key in reach: with the affordance mask
    the door is never recommended (open-with-key would apply once the key is held)."""
    registry = discover()
    names = registry.interaction_names("kix-r")
    skills = {n: registry.get(n).skill for n in names}
    policies = {n: FixedAction(6) for n in names}  # "done": nothing ever changes
    policies["pickup"] = FixedAction(3)
    build = _door_behind_a_ball(key=(5, 4))
    runner = scene_runner(build, _recommender(False), skills, policies, mask_unreachable=masked)
    targets = []
    for _ in range(400):
        for _, t in runner.tick().transitions:
            graph = t.decision
            x = graph.type_graph.x[graph.target_node]
            targets.append(int(np.argmax(x[:5])))
    door = 1  # NODE_TYPES index of "door"
    assert targets
    assert (door in targets) != masked


def test_a_batch_ending_mid_walk_bootstraps_from_the_walk_decision() -> None:
    def build(env):
        env.agent_pos, env.agent_dir = (5, 5), 0
        env.grid.set(6, 5, Key("red"))

    skills, policies = _skills_and_policies()
    runner = scene_runner(build, _recommender(True), skills, policies, explore_mode="frontier")
    for _ in range(300):
        runner.tick()
        walk = runner.explorations[0]
        if walk is not None and walk.decision is not None:
            break
    assert walk is not None and walk.decision is not None, "no frontier walk chosen"
    assert runner.attempts[0] is None and runner.in_progress(0) is walk.decision


def test_history_counts_are_per_object_capped_and_nameless() -> None:
    from kix_cli.knowledge.graphs import HISTORY_CAP, TypeGraph, with_history

    graph = TypeGraph(
        np.ones((3, 4), dtype=np.float32),
        np.zeros((2, 0), dtype=np.int64),
        np.zeros((0, 4), dtype=np.float32),
    )
    counts = {7: np.array([[5, 0], [1, 0]], dtype=np.float32)}  # object 7: 5 failures, 1 success
    wide = with_history(graph, np.array([0, 7, 9]), counts, interactions=2)
    assert wide.x.shape == (3, 4 + 4)
    np.testing.assert_array_equal(wide.x[:, :4], graph.x)  # the type features are kept
    np.testing.assert_allclose(wide.x[1, 4:], [1.0, 0.0, 1 / HISTORY_CAP, 0.0])
    assert not wide.x[[0, 2], 4:].any()  # the agent and object 9 have no history yet


def test_history_features_are_each_nodes_capped_counts_bit_for_bit() -> None:
    """with_history against the node-by-node computation it replaced, on float32
    counts as the runner keeps them (repeated identities, absent ones, none at all)."""
    from kix_cli.knowledge.graphs import HISTORY_CAP, TypeGraph, with_history

    rng = np.random.default_rng(1)
    for _ in range(200):
        n = int(rng.integers(1, 9))
        graph = TypeGraph(
            rng.random((n, 5)).astype(np.float32),
            np.zeros((2, 0), dtype=np.int64),
            np.zeros((0, 4), dtype=np.float32),
        )
        ids = rng.integers(0, 6, n)
        counts = {
            int(i): rng.integers(0, 6, (2, 3)).astype(np.float32)
            for i in rng.choice(8, int(rng.integers(0, 5)), replace=False)
        }
        expected = np.zeros((n, 6), dtype=np.float32)
        for node, identity in enumerate(ids.tolist()):
            if identity in counts:
                expected[node] = np.minimum(counts[identity], HISTORY_CAP).reshape(-1) / HISTORY_CAP
        got = with_history(graph, ids, counts, interactions=3)
        assert got.x.dtype == np.float32
        assert np.array_equal(got.x, np.concatenate([graph.x, expected], axis=1))


def test_a_table_of_history_counts_gives_with_historys_features_bit_for_bit() -> None:
    """The runner's table of counts by identity, filled decision by decision
    (identities past the table's end included), gives with_history's graph, and
    its compiled twin the same bits."""
    from kix_cli.knowledge.fast_graphs import fast_with_history_table
    from kix_cli.knowledge.graphs import TypeGraph, with_history, with_history_table

    rng = np.random.default_rng(2)
    for _ in range(40):
        counts: dict[int, np.ndarray] = {}
        table = np.zeros((4, 2, 3), dtype=np.float32)
        for _ in range(30):
            identity = int(rng.integers(0, 12))
            outcome, interaction = int(rng.integers(0, 2)), int(rng.integers(0, 3))
            counts.setdefault(identity, np.zeros((2, 3), dtype=np.float32))
            counts[identity][outcome, interaction] += 1
            if identity >= len(table):
                grown = np.zeros((2 * identity + 1, 2, 3), dtype=np.float32)
                grown[: len(table)] = table
                table = grown
            table[identity, outcome, interaction] += 1
            n = int(rng.integers(1, 9))
            graph = TypeGraph(
                rng.random((n, 5)).astype(np.float32),
                np.zeros((2, 0), dtype=np.int64),
                np.zeros((0, 4), dtype=np.float32),
            )
            ids = rng.integers(0, 40, n)  # some far past the table's end
            got = with_history_table(graph, ids, table)
            assert got.x.dtype == np.float32
            assert np.array_equal(got.x, with_history(graph, ids, counts, interactions=3).x)
            fast = fast_with_history_table(graph, ids, table)  # the runner's, compiled
            assert fast.x.dtype == np.float32
            assert np.array_equal(fast.x.view(np.int32), got.x.view(np.int32))


@pytest.mark.parametrize("history", [False, True])
def test_failures_on_an_object_show_in_its_node(history: bool) -> None:
    """A locked door and no key: every recommendation fails fast. With history
    features the door's node records the failures, so the meta-policy's input changes
    from one try to the next; without them every decision sees the same graph."""
    from kix_cli.knowledge.graphs import HISTORY_CAP

    skills, policies = _skills_and_policies()
    registry = discover()
    names = meta_interactions(registry, "kix-r")
    torch.manual_seed(0)
    config = MetaPolicyConfig(interactions=names, history_features=history)
    recommender = Recommender.for_skills(MetaPolicy(config), skills)
    runner = scene_runner(locked_door_ahead, recommender, skills, policies, fail_fast=True)
    decisions = []
    while len(decisions) < 8:
        decisions += [t.decision for _, t in runner.tick().transitions]
    widths = {d.type_graph.x.shape[1] for d in decisions}
    assert widths == {config.node_features + config.history_width}
    graphs = {d.type_graph.x.tobytes() for d in decisions}
    if not history:
        assert len(graphs) == 1 and config.history_width == 0
        return
    door = decisions[-1].target_node
    seen = decisions[-1].type_graph.x[door, config.node_features :]
    earlier = [d.interaction for d in decisions[:-1]]
    expected = [min(earlier.count(p), HISTORY_CAP) / HISTORY_CAP for p in range(len(names))]
    np.testing.assert_allclose(seen[: len(names)], expected)  # failures, capped
    assert not seen[len(names) :].any()  # and no success
    assert len(graphs) > 1
    # The policy reads the wider graphs, in numpy (acting) as in torch (PPO).
    logprob, *_ = recommender.evaluate(decisions)
    assert torch.isfinite(logprob).all()


def test_a_walk_ends_when_an_identity_not_known_at_its_start_comes_into_view() -> None:
    """``Exploration.stepped`` against the ``np.isin`` test it replaces, on random
    views: identities above, below and among the known ones, no object (0) at all."""
    from kix_cli.execution.exploration import Exploration

    rng = np.random.default_rng(3)
    ended = [0, 0]
    for trial in range(500):
        start = rng.integers(0, 12, (7, 7)) * (rng.random((7, 7)) < 0.4)
        walk = Exploration.start([2] * 5, None, start, interruptible=trial % 7 != 0)
        view = rng.integers(0, 15, (7, 7)) * (rng.random((7, 7)) < rng.random())
        known = list(walk.known_ids)
        assert walk.known_ids == frozenset(np.unique(start).tolist())
        new = bool(np.any((view != 0) & ~np.isin(view, known)))
        expected = (walk.interruptible and new) or len(walk.actions) == 0
        assert walk.stepped(view) == expected
        ended[expected] += 1
    assert min(ended) > 50  # both outcomes seen
    walk = Exploration.start([2], None, np.zeros((7, 7), dtype=np.int64), interruptible=True)
    walk.actions.append(2)
    assert not walk.stepped(np.zeros((7, 7), dtype=np.int64))
    assert walk.stepped(np.full((7, 7), 3))
    # a view of no identities (negative values) takes the general test
    walk = Exploration.start([2, 2], None, np.full((7, 7), -2), interruptible=True)
    assert walk.known_ids == frozenset({-2}) and not walk.stepped(np.full((7, 7), -2))
    assert walk.stepped(np.full((7, 7), -3))
