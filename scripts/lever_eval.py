"""Evaluate a KIX checkpoint with some runner settings changed, on validation seeds.

Usage: .venv/bin/python scripts/lever_eval.py CKPT EPISODES [FIELD=VALUE ...]

FIELD is a TrainConfig field the runner reads (``explore_mode``, ``fail_fast``,
``mask_preconditions``, ``mask_unreachable``, ``env``, ...); VALUE is parsed as JSON
when it can be (``true``, ``0.02``), else taken as a string. Seeds start at
2,000,000, apart from the evaluation seeds (1,000,000 onwards) that reported figures
use, so choosing levers here does not tune them to those. Prints success, mean
episode length, frames/s, and per interaction the failed attempts and the mean
low-level steps a failed one spent.
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np
import torch

from kix_cli.agent import KixAgent
from kix_cli.envs.catalog import resolve_env

VALIDATION_SEED = 2_000_000


def _value(text: str) -> object:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        sys.exit(__doc__.strip().splitlines()[2])
    path, episodes = argv[0], int(argv[1])
    overrides = {k: _value(v) for k, v in (a.split("=", 1) for a in argv[2:])}
    if "env" in overrides:
        overrides["env"] = resolve_env(str(overrides["env"]))
    torch.set_num_threads(1)
    agent = KixAgent.from_checkpoint(path, **overrides)
    seeds = iter(range(VALIDATION_SEED, VALIDATION_SEED + episodes))
    runner = agent.runner(agent.task_envs(16), VALIDATION_SEED, episode_seeds=seeds)
    played, frames, start = [], 0, time.perf_counter()
    while len(played) < episodes:
        out = runner.tick()
        frames += out.frames
        last = VALIDATION_SEED + episodes
        played += [e for e in out.episodes if e.seed is not None and e.seed < last]
    wins = sum(e.success for e in played)
    print(
        f"{path} {overrides or ''}: success {wins}/{episodes} = {wins / episodes:.1%}, "
        f"mean length {np.mean([e.length for e in played]):.0f}, "
        f"{frames / (time.perf_counter() - start):.0f} frames/s"
    )
    for name in sorted(runner.failed_attempts):
        count = runner.failed_attempts[name]
        steps = runner.failed_steps[name] / count
        print(f"  {name}: {count} failed, {steps:.1f} steps per failure")
    if runner.fast_failures:
        print(f"  failed fast: {runner.fast_failures}")


if __name__ == "__main__":
    main(sys.argv[1:])
