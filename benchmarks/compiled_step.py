"""CPU cost of one environment step: minigrid's against the compiled grid step.

A batch of Task 0 environments plays the same random actions (biased toward
forward, pickup and toggle, as ``tests/test_compiled_step.py`` plays) from the same
resets through each of:

* minigrid: ``env.step`` of the gymnasium environment (its ``gen_obs`` included);
* minigrid + fast view: ``FastObservationWrapper.step`` (minigrid's step logic, the
  image and object identities from the synced arrays: today's collection path);
* compiled step: ``CompiledGrids.step`` (no observation: ``observe_every_state``
  off, so no state is observed for the object identities);
* compiled step + image: ``CompiledGrids.step`` then ``CompiledGrids.images``.

``benchmarks/compiled_obs.py`` times the observation dict with the identities.

Resets and loading are outside the timed loop. Rounds alternate the variants
(A B C D A B C D ...); each figure is the best of the rounds, in process_time µs per
environment step. The compiled final states are checked against minigrid's, so the
variants do the same work. The machine's load average is printed with the figures.

Run: .venv/bin/python benchmarks/compiled_step.py [rounds]
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

from kix_cli.envs.catalog import make_env
from kix_cli.envs.compiled_step import CompiledGrids, grid_state
from kix_cli.envs.fast_view import FastObservationWrapper

_BIAS = [0.12, 0.12, 0.3, 0.16, 0.08, 0.2, 0.02]
_TICKS = 200  # short of the 3,600-step limit; a random win just plays on in every variant


def _minigrid(envs: list, actions: np.ndarray) -> None:
    for tick in actions:
        for env, action in zip(envs, tick.tolist()):
            env.step(action)


def _compiled(grids: CompiledGrids, actions: np.ndarray, images: bool) -> None:
    for tick in actions:
        grids.step(tick)
        if images:
            grids.images()


def _round(batch: int, actions: np.ndarray, variant: str) -> float:
    """CPU µs per environment step of one variant."""
    envs = [make_env("full") for _ in range(batch)]
    if variant == "fast view":
        envs = [FastObservationWrapper(env) for env in envs]
    for seed, env in enumerate(envs):
        env.reset(seed=seed)
    compiled = variant.startswith("compiled")
    grids = CompiledGrids(envs, observe_every_state=False) if compiled else None
    start = time.process_time()
    if grids is None:
        _minigrid(envs, actions)
    else:
        _compiled(grids, actions, images=variant.endswith("image"))
    spent = time.process_time() - start
    if grids is not None:  # the compiled state is minigrid's after the same actions
        _minigrid(envs, actions)
        for n, env in enumerate(envs):
            expected, got = grid_state(env), grids.state(n)
            assert all(np.array_equal(got[k], v) for k, v in expected.items()), n
    return spent / actions.size * 1e6


def print_header(ticks: int, rounds: int, load_before: tuple[float, float, float]) -> None:
    """The figures' title and the machine's load average before the rounds and now;
    ``benchmarks/compiled_obs.py`` prints the same."""
    load_after = os.getloadavg()
    print(f"Task 0, {ticks} steps per environment, best of {rounds} (process_time)")
    print(
        "load average (1, 5, 15 min): "
        f"before {', '.join(f'{v:.2f}' for v in load_before)}; "
        f"after {', '.join(f'{v:.2f}' for v in load_after)}; {os.cpu_count()} cores"
    )


def main(rounds: int = 5) -> None:
    variants = ("minigrid", "fast view", "compiled step", "compiled step + image")
    warm = [make_env("full") for _ in range(2)]
    for env in warm:
        env.reset(seed=0)
    grids = CompiledGrids(warm)  # compiles (or loads from numba's cache) the kernels
    grids.step([2, 5])
    grids.images()
    load_before = os.getloadavg()
    results: dict[tuple[int, str], list[float]] = {}
    for batch in (16, 64):
        actions = np.random.default_rng(batch).choice(7, size=(_TICKS, batch), p=_BIAS)
        for _ in range(rounds):
            for variant in variants:
                cost = _round(batch, actions, variant)
                results.setdefault((batch, variant), []).append(cost)
    print_header(_TICKS, rounds, load_before)
    print(f"{'batch':>5} " + " ".join(f"{v:>22}" for v in variants))
    for batch in (16, 64):
        cells = [f"{min(results[batch, v]):19.2f} µs" for v in variants]
        print(f"{batch:>5} " + " ".join(cells))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
