"""Cost of the meta-policy's PPO re-evaluation on a real batch, by lever.

Collects one meta batch (``kix bench``'s workload: the bundled skills, a learning
meta-policy), then times four epochs of minibatch forward + backward passes over it:

``plain``     activated graphs built for every minibatch, torch-geometric's GATv2Conv
``built once`` the activated graphs built once per update
``shared``    decisions on the same activated graphs share one forward pass
``fused``     the GATv2 layers computed by ``fused_gatv2`` (the default)

Run: .venv/bin/python benchmarks/meta_update.py [meta_1dlhb|meta_task0]
Each figure is the best of five interleaved repetitions, in ms per update.
"""

from __future__ import annotations

import sys
import time
from typing import Any

import numpy as np
import torch

from kix_cli.bench import WORKLOADS, train_fps
from kix_cli.interaction.recommender import score_key
from kix_cli.knowledge.graphs import activation_batch
from kix_cli.learning import kix

LEVERS = ("plain", "built once", "shared", "fused")


def _capture(workload: str) -> tuple[list[Any], Any]:
    captured: list[tuple[list[Any], Any]] = []
    original = kix.MetaLearner.optimize

    def optimize(self: Any, shares: list[Any]) -> dict[str, float]:
        captured.append(([d for share in shares for d in share[0]], self.recommender))
        return original(self, shares)

    kix.MetaLearner.optimize = optimize  # type: ignore[method-assign]
    try:
        train_fps(seconds=8, **WORKLOADS[workload])
    finally:
        kix.MetaLearner.optimize = original  # type: ignore[method-assign]
    return captured[-1]


def _update_ms(decisions: list[Any], recommender: Any, lever: str, seed: int) -> float:
    rng = np.random.default_rng(seed)
    recommender.policy.fused = lever == "fused"
    start = time.perf_counter()
    batches = keys = None
    if lever != "plain":
        batches = [activation_batch(d.type_graph, d.candidates) for d in decisions]
    if lever in ("shared", "fused"):
        keys = [score_key(d.type_graph, d.candidates) for d in decisions]
    for _epoch in range(4):
        order = rng.permutation(len(decisions))
        for first in range(0, len(order), 64):
            rows = order[first : first + 64].tolist()
            out = recommender.evaluate(
                [decisions[j] for j in rows],
                None if batches is None else [batches[j] for j in rows],
                None if keys is None else [keys[j] for j in rows],
            )
            recommender.policy.zero_grad()
            sum(t.sum() for t in out).backward()
    return (time.perf_counter() - start) * 1e3


def main(workload: str = "meta_1dlhb") -> None:
    torch.set_num_threads(1)
    decisions, recommender = _capture(workload)
    best = {lever: float("inf") for lever in LEVERS}
    for repeat in range(5):
        for lever in LEVERS:
            best[lever] = min(best[lever], _update_ms(decisions, recommender, lever, repeat))
    print(f"{workload}: {len(decisions)} decisions per update, ms per 4-epoch re-evaluation")
    for lever in LEVERS:
        print(f"  {lever:<11} {best[lever]:7.1f}  ({best['plain'] / best[lever]:.2f}x)")


if __name__ == "__main__":
    main(*sys.argv[1:])
