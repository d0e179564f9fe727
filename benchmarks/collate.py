"""Cost per graph of kix's collate against torch-geometric's Batch.from_data_list.

Run: .venv/bin/python benchmarks/collate.py
"""

from __future__ import annotations

import time

import torch
from torch_geometric.data import Batch, Data

from kix_cli.envs import make_env
from kix_cli.envs.planner import PrivilegedPlanner
from kix_cli.knowledge import ObjectViewWrapper, collate, phi, psi


def main(n: int = 2000, repeats: int = 5) -> None:
    env = ObjectViewWrapper(make_env(0))
    obs, _ = env.reset(seed=0)
    planner = PrivilegedPlanner(env)
    graphs = []
    while len(graphs) < n:
        graphs.append(psi(phi(obs)))
        obs, _r, terminated, truncated, _ = env.step(planner.act())
        if terminated or truncated:
            obs, _ = env.reset(seed=len(graphs))
            planner.reset()
    data = [
        Data(
            x=torch.from_numpy(g.x),
            edge_index=torch.from_numpy(g.edge_index),
            edge_attr=torch.from_numpy(g.edge_attr),
        )
        for g in graphs
    ]

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            times.append(time.perf_counter() - start)
        return min(times) / n * 1e6

    ours = best(lambda: collate(graphs).to_torch())
    theirs = best(lambda: Batch.from_data_list(data))
    print(f"{n} type graphs from Task 0 play")
    print(f"kix collate + to_torch : {ours:6.2f} us/graph")
    print(f"Batch.from_data_list   : {theirs:6.2f} us/graph  ({theirs / ours:.0f}x)")


if __name__ == "__main__":
    main()
