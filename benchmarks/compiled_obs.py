"""CPU cost of the observation dict and the interaction snapshot: the fast view's and
``InteractionState.from_env`` against the compiled ones.

A batch of Task 0 environments plays the same random actions (biased toward
forward, pickup and toggle, as ``tests/test_compiled_obs.py`` plays) from the same
resets. After every step, and only that is timed:

* fast view: ``FastObservationWrapper.observation()`` of every environment (the
  wrapper's own call inside ``step`` is deferred to this one, so its view cache is
  as a stepped wrapper's), then ``InteractionState.from_env`` for one target per
  environment (the goal, or a box, as an executing skill's target), with the last
  snapshot as ``previous``;
* compiled: ``CompiledGrids.observation_dicts()`` (the same dicts, one compiled call
  for the batch), ``CompiledGrids.snapshots`` (the snapshot rows) and
  ``CompiledGrids.interaction_states`` (rows and the dataclasses) for the same pairs;
* compiled arrays: ``CompiledGrids.observations()`` (the batch arrays, no dicts).

Stepping, resets and loading are outside the timing. Rounds alternate the variants;
each figure is the best of the rounds, in process_time µs per environment (per
pair for snapshots). The compiled observations and snapshots of the last step are
checked against the wrapper's and from_env's, so the variants do the same work. The
machine's load average is printed with the figures.

Run: .venv/bin/python benchmarks/compiled_obs.py [rounds]
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np

# benchmarks/ is on sys.path when this file runs as a script, as its Run line says.
from compiled_step import print_header
from kix_registry.state import InteractionState

from kix_cli.envs.catalog import make_env
from kix_cli.envs.compiled_step import CompiledGrids
from kix_cli.envs.fast_view import FastObservationWrapper

_BIAS = [0.12, 0.12, 0.3, 0.16, 0.08, 0.2, 0.02]
_TICKS = 200  # short of the 3,600-step limit; a random win just plays on in every variant
_BOX = 7


class _Deferred(FastObservationWrapper):
    """The wrapper with the observation of its ``step`` left to :meth:`observe`."""

    def observation(self) -> Any:  # type: ignore[override]
        return None

    def observe(self) -> dict[str, Any]:
        return FastObservationWrapper.observation(self)


def _targets(grids: CompiledGrids) -> list[int]:
    """One target per environment: the goal for even ones, a box for odd ones."""
    targets = []
    for n in range(len(grids)):
        boxes = np.flatnonzero(grids.obj_enc[n, : grids.object_counts[n], 0] == _BOX)
        targets.append(int(grids.target[n]) if n % 2 == 0 else int(boxes[0]))
    return targets


def _round(batch: int, actions: np.ndarray, variant: str) -> dict[str, float]:
    """CPU µs per environment (per pair) of each timed call of one variant."""
    envs = [_Deferred(make_env("full")) for _ in range(batch)]
    for seed, env in enumerate(envs):
        env.reset(seed=seed)
        env.observe()
    grids = CompiledGrids([env.env for env in envs])
    envs_index = np.arange(batch)
    targets = _targets(grids)
    objects = [grids.objects(n)[t] for n, t in enumerate(targets)]
    spent: dict[str, float] = {}
    clock = time.process_time
    previous: list[InteractionState | None] = [None] * batch
    if variant == "fast view":
        for tick in actions:
            for env, action in zip(envs, tick.tolist()):
                env.step(action)
            start = clock()
            for env in envs:
                env.observe()
            middle = clock()
            previous = [
                InteractionState.from_env(env, obj, prev)
                for env, obj, prev in zip(envs, objects, previous)
            ]
            end = clock()
            spent["observation"] = spent.get("observation", 0.0) + middle - start
            spent["snapshot"] = spent.get("snapshot", 0.0) + end - middle
        return {k: v / actions.size * 1e6 for k, v in spent.items()}
    grids.observations()
    for tick in actions:
        grids.step(tick)
        start = clock()
        if variant == "compiled":
            grids.observation_dicts()
        else:
            grids.observations()
        middle = clock()
        if variant == "compiled":
            grids.snapshots(envs_index, targets, previous)
            rows = clock()
            previous = grids.interaction_states(envs_index, targets, previous)
            end = clock()
            spent["snapshot rows"] = spent.get("snapshot rows", 0.0) + rows - middle
            spent["snapshot"] = spent.get("snapshot", 0.0) + end - rows
        spent["observation"] = spent.get("observation", 0.0) + middle - start
    if variant == "compiled":  # the same observations and snapshots as the wrapper's
        expected = []
        for tick in actions:
            for env, action in zip(envs, tick.tolist()):
                env.step(action)
                env.observe()  # the wrapper numbers what it observes
        obs = grids.observation_dicts()
        for n, env in enumerate(envs):
            want = env.observe()
            assert all(np.array_equal(obs[n][k], v) for k, v in want.items()), n
            expected.append(InteractionState.from_env(env, objects[n], previous[n]))
        assert grids.interaction_states(envs_index, targets, previous) == expected
    return {k: v / actions.size * 1e6 for k, v in spent.items()}


def main(rounds: int = 5) -> None:
    variants = ("fast view", "compiled", "compiled arrays")
    warm = [make_env("full") for _ in range(2)]
    for env in warm:
        env.reset(seed=0)
    grids = CompiledGrids(warm)  # compiles (or loads from numba's cache) the kernels
    grids.step([2, 5])
    grids.interaction_states([0, 1], [1, 2])
    load_before = os.getloadavg()
    results: dict[tuple[int, str, str], list[float]] = {}
    for batch in (16, 64):
        actions = np.random.default_rng(batch).choice(7, size=(_TICKS, batch), p=_BIAS)
        for _ in range(rounds):
            for variant in variants:
                for call, cost in _round(batch, actions, variant).items():
                    results.setdefault((batch, variant, call), []).append(cost)
    print_header(_TICKS, rounds, load_before)
    columns = (
        ("fast view", "observation", "observation()"),
        ("compiled", "observation", "observation_dicts()"),
        ("compiled arrays", "observation", "observations()"),
        ("fast view", "snapshot", "from_env"),
        ("compiled", "snapshot rows", "snapshots()"),
        ("compiled", "snapshot", "interaction_states()"),
    )
    print(f"{'batch':>5} " + " ".join(f"{title:>22}" for _, _, title in columns))
    for batch in (16, 64):
        cells = [f"{min(results[batch, v, c]):19.2f} µs" for v, c, _ in columns]
        print(f"{batch:>5} " + " ".join(cells))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
