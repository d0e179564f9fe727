"""CPU cost of the agent map's hot paths: the compiled EgoMap against its Python
reference, on the same recorded play.

One Task 0 episode's play (random actions and the map's own frontier/revisit walks,
as ``tests/test_egomap_kernels.py`` plays) is recorded once, then replayed into each
map, timing with ``time.process_time`` every step, and at every 4th step
``reachable``, ``plan_frontier`` and ``plan_revisit``. Reference and compiled runs
alternate (A B A B ...), so load drifts hit both alike.

Run: .venv/bin/python benchmarks/egomap.py [rounds]
"""

from __future__ import annotations

import statistics
import sys
import time

import numpy as np

from kix_cli.envs.catalog import make_env
from kix_cli.envs.fast_view import FastObservationWrapper
from kix_cli.knowledge.egomap import EgoMap, ReferenceEgoMap

_OPS = ("step", "reachable", "plan_frontier", "plan_revisit")


def record(steps: int = 2000, seed: int = 0) -> tuple[int, list[np.ndarray], list[int]]:
    """The map radius, the images (the first, then one per step) and the actions."""
    env = FastObservationWrapper(make_env("full"))
    obs, _ = env.reset(seed=seed)
    radius = max(env.unwrapped.width, env.unwrapped.height)
    ego = EgoMap(radius)
    ego.reset(obs["image"])
    rng = np.random.default_rng(seed)
    images, actions, walk = [obs["image"].copy()], [], []
    for _ in range(steps):
        if not walk and rng.random() < 0.15:
            walk = ego.plan_frontier() or ego.plan_revisit()
        action = walk.pop(0) if walk else int(rng.choice([0, 1, 2, 2, 2, 3, 4, 5]))
        after, _, terminated, truncated, _ = env.step(action)
        ego.step(images[-1], action, after["image"])
        images.append(after["image"].copy())
        actions.append(action)
        if terminated or truncated:
            break
    return radius, images, actions


def replay(cls: type[EgoMap], radius: int, images: list[np.ndarray], actions: list[int]):
    """Total CPU seconds per operation over one replay."""
    ego = cls(radius)
    ego.reset(images[0])
    spent = dict.fromkeys(_OPS, 0.0)
    clock = time.process_time
    for t, action in enumerate(actions):
        start = clock()
        ego.step(images[t], action, images[t + 1])
        spent["step"] += clock() - start
        if t % 4:
            continue
        for op in _OPS[1:]:
            start = clock()
            getattr(ego, op)()
            spent[op] += clock() - start
    return spent


def main(rounds: int = 5) -> None:
    radius, images, actions = record()
    counts = {"step": len(actions), **dict.fromkeys(_OPS[1:], (len(actions) + 3) // 4)}
    replay(EgoMap, radius, images, actions)  # compile or load the kernels first
    runs: dict[str, list[dict[str, float]]] = {"reference": [], "compiled": []}
    for _ in range(rounds):
        runs["reference"].append(replay(ReferenceEgoMap, radius, images, actions))
        runs["compiled"].append(replay(EgoMap, radius, images, actions))
    print(f"{len(actions)} steps, {rounds} interleaved rounds; µs per call, median (best)")
    print(f"{'op':14} {'reference':>18} {'compiled':>18} {'ratio':>7}")
    for op in _OPS:
        cells = []
        for name in ("reference", "compiled"):
            per_call = [run[op] / counts[op] * 1e6 for run in runs[name]]
            cells.append((statistics.median(per_call), min(per_call)))
        (ref, ref_best), (fast, fast_best) = cells
        print(
            f"{op:14} {ref:9.1f} ({ref_best:6.1f}) {fast:9.1f} ({fast_best:6.1f}) "
            f"{ref / fast:6.1f}×"
        )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 5)
