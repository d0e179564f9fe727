"""Cost of one acting forward pass of the paper's CNN: numpy against torch.

Run: .venv/bin/python benchmarks/acting.py
"""

from __future__ import annotations

import time

import numpy as np
import torch
from kix_registry.nets import KixCNNPolicy

from kix_cli.execution.inference import policy_forward


def _best_us(call, obs, repeats: int = 5, calls: int = 500) -> float:
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            call(obs)
        best = min(best, (time.perf_counter() - start) / calls)
    return best * 1e6


def main() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    module = KixCNNPolicy(in_channels=4)
    in_numpy = policy_forward(module)
    in_torch = policy_forward(module, use_numpy=False)
    print("batch  numpy µs  torch µs")
    for batch in (1, 4, 16, 64):
        obs = np.random.default_rng(batch).integers(0, 11, (batch, 4, 7, 7)).astype(np.float32)
        print(f"{batch:5}  {_best_us(in_numpy, obs):8.0f}  {_best_us(in_torch, obs):8.0f}")


if __name__ == "__main__":
    main()
