"""Where a `kix bench`-style training run spends its time: collecting, waiting for
rollout actors, and updating.

    .venv/bin/python scripts/profile_training.py [AGENT] [SECONDS] [--workers N] [--threads N]

Runs ``kix_cli.bench.train_fps`` (ObstructedMaze-Full, 16 environments) with the
trainers' collection and update methods timed, and prints frames/s with the seconds
spent in each part. AGENT is base (default) or kix-r.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

from kix_cli.bench import train_fps
from kix_cli.learning import flat, kix, ray_rollouts

SPENT = {"collect": 0.0, "wait for actors": 0.0, "update": 0.0}


def _timed(owner: Any, name: str, part: str) -> None:
    original: Callable[..., Any] = getattr(owner, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            SPENT[part] += time.perf_counter() - start

    setattr(owner, name, wrapper)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("agent", nargs="?", default="base", choices=["base", "kix-r"])
    parser.add_argument("seconds", nargs="?", type=float, default=25.0)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    _timed(flat.FlatCollector, "collect_share", "collect")
    _timed(flat.FlatPPO, "update", "update")
    _timed(kix.KixTrainer, "collect_share", "collect")
    _timed(kix.MetaLearner, "optimize", "update")
    _timed(ray_rollouts.RayRollouts, "_gather", "wait for actors")
    start = time.perf_counter()
    fps = train_fps(args.agent, args.seconds, workers=args.workers, threads=args.threads)
    total = time.perf_counter() - start
    print(f"{args.agent}: {fps:,.0f} frames/s over {total:.1f} s")
    for part, seconds in SPENT.items():
        print(f"  {part:17} {seconds:6.1f} s  ({seconds / total:.0%})")


if __name__ == "__main__":
    main()
