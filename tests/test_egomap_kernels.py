"""The agent map's compiled paths are its Python reference, bit for bit.

An :class:`EgoMap` (kernels) and a :class:`ReferenceEgoMap` (the Python they replace)
are fed the same observations and actions over play on every task: random actions
(turns, forward, pickup, drop, toggle), and now and then a walk the map itself
planned, so the map grows beyond what random play sees and the plans are used as the
runner uses them. After every step the two hold the same cells, stamps, clock and
pose; at every few steps they give the same reachable cells (as sets and in the same
iteration order), the same frontier, revisit, unlock and face-a-cell plans (the same
actions, so the same tie-breaks), under several action budgets. A map smaller than
the grid makes observations and moves run off its edge.
"""

from __future__ import annotations

import numpy as np
import pytest

from kix_cli.envs.catalog import ENVS, make_env
from kix_cli.envs.fast_view import FastObservationWrapper
from kix_cli.execution.reachability import reachable_mask, within_reach
from kix_cli.knowledge.egomap import EgoMap, ReferenceEgoMap
from kix_cli.knowledge.fast_graphs import fast_graphs

_BUDGETS = (0, 1, 3, 8, 64)


def _same_map(fast: EgoMap, slow: ReferenceEgoMap) -> None:
    assert np.array_equal(fast.cells, slow.cells)
    assert np.array_equal(fast.seen_at, slow.seen_at)
    assert (fast.clock, fast.x, fast.y, fast.dir) == (slow.clock, slow.x, slow.y, slow.dir)
    assert all(type(v) is int for v in (fast.x, fast.y, fast.dir))


def _same_answers(fast: EgoMap, slow: ReferenceEgoMap, image: np.ndarray, rng) -> int:
    """Every query both maps answer; the number of non-empty plans among them."""
    reach_fast, reach_slow = fast.reachable(), slow.reachable()
    assert reach_fast == reach_slow
    assert list(reach_fast) == list(reach_slow)  # the same insertion order
    plans = [
        (fast.plan_frontier(), slow.plan_frontier()),
        (fast.plan_revisit(), slow.plan_revisit()),
        (fast.plan_to_unlock(image), slow.plan_to_unlock(image)),
    ]
    for budget in _BUDGETS:
        plans.append((fast.plan_frontier(budget), slow.plan_frontier(budget)))
        plans.append((fast.plan_revisit(budget), slow.plan_revisit(budget)))
    # Cells of the map, seen or not (some beyond it), and encodings it holds.
    for _ in range(3):
        x, y = (int(v) for v in rng.integers(-1, fast.size + 1, size=2))
        plans.append((fast.plan_to_face_cell(x, y), slow.plan_to_face_cell(x, y)))
        assert fast.approachable(x, y) == slow.approachable(x, y)
        if 0 <= x < fast.size and 0 <= y < fast.size:
            cell = tuple(int(v) for v in fast.cells[x, y])
            plans.append((fast.plan_to_face(cell, 16), slow.plan_to_face(cell, 16)))
    # View positions (right, forward), some far beyond the view and off the map.
    positions = rng.integers(-fast.size, fast.size, size=(12, 2))
    positions[1] = (0, 1)  # in front
    nodes = rng.permutation(12)
    for carried in (-1, 3):
        reach = fast.within_reach(positions, nodes, carried)
        assert reach.dtype == bool
        assert reach.tolist() == slow.within_reach(positions, nodes, carried).tolist()
    for got, expected in plans:
        assert got == expected
        assert all(type(a) is int for a in got)
    return sum(bool(got) for got, _ in plans)


def _play(spec_name: str, steps: int, seed: int, radius: int | None = None) -> int:
    env = FastObservationWrapper(make_env(spec_name))
    obs, _ = env.reset(seed=seed)
    base = env.unwrapped
    size = radius if radius is not None else max(base.width, base.height)
    fast, slow = EgoMap(size), ReferenceEgoMap(size)
    fast.reset(obs["image"])
    slow.reset(obs["image"])
    _same_map(fast, slow)
    rng = np.random.default_rng(seed)
    walk: list[int] = []
    planned = 0
    for t in range(steps):
        if t % 7 == 0:
            planned += _same_answers(fast, slow, obs["image"], rng)
            graph, _ = fast_graphs(obs)
            nodes = list(range(graph.num_nodes))
            assert reachable_mask(fast, graph, nodes).tolist() == [
                within_reach(slow, graph, n) for n in nodes
            ]
        if not walk and rng.random() < 0.15:
            walk = fast.plan_frontier() or fast.plan_revisit()
        action = walk.pop(0) if walk else int(rng.choice([0, 1, 2, 2, 2, 3, 4, 5]))
        after, _, terminated, truncated, _ = env.step(action)
        fast.step(obs["image"], action, after["image"])
        slow.step(obs["image"], action, after["image"])
        _same_map(fast, slow)
        obs = after
        if terminated or truncated:
            seed += 1000
            obs, _ = env.reset(seed=seed)
            fast.reset(obs["image"])
            slow.reset(obs["image"])
            _same_map(fast, slow)
            walk = []
    return planned


@pytest.mark.parametrize("spec", [spec.name for spec in ENVS])
def test_compiled_map_is_the_reference(spec: str) -> None:
    # 600 steps on each of the five tasks: 3,000 in all, and plans that are not empty.
    assert _play(spec, 600, seed=0) > 50


@pytest.mark.parametrize("radius", [2, 4])
def test_compiled_map_is_the_reference_off_its_edge(radius: int) -> None:
    assert _play("full", 400, seed=3, radius=radius) > 0


@pytest.mark.slow
@pytest.mark.parametrize("spec", [spec.name for spec in ENVS])
def test_compiled_map_is_the_reference_long(spec: str) -> None:
    for seed in (1, 2, 3):
        assert _play(spec, 5000, seed=seed) > 0
