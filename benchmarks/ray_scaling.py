"""The meta stage on 1Dlhb (bundled skills, a learning meta-policy) with more collectors.

    .venv/bin/python benchmarks/ray_scaling.py [--seconds 60] [--envs 16] [--json]

Rows: one collector (this process alone), then 2, 3 and 5 rollout workers (this
process's share plus 1, 2 and 4 Ray actors), then overlapped rollouts (one actor
collecting while this process updates). For each: the stage's frames/s once running
(frames after the first batch over the time after it), the seconds until the first
batch was in (start-up: Ray's start, the actors' imports and environments, one
batch), and the bytes of weights sent per update. Run it on a quiet machine: every
row shares the same cores.

The forked rollout processes that ran beside Ray until they were retired measured
1,455 / 1,632 frames/s with 2 workers, against Ray's 1,586 / 1,571 (docs/cluster.md).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

from kix_cli.envs.catalog import resolve_env
from kix_cli.learning.config import make_config
from kix_cli.training import StageProgress, TrainingRun, bundled_skills_checkpoint

# (rollout workers, overlapped)
ROWS = [(1, False), (2, False), (3, False), (5, False), (1, True)]


def measure(workers: int, overlap: bool, seconds: float, envs: int) -> dict[str, Any]:
    config = make_config(
        agent="kix-r",
        env=resolve_env("1dlhb"),
        frames=10**12,
        stage="meta",
        envs=envs,
        rollout_workers=workers,
        overlap_rollouts=overlap,
    )
    on_ray = overlap or workers > 1
    stamps: list[tuple[float, int]] = []
    sent: list[int] = []

    def on_progress(progress: StageProgress) -> None:
        stamps.append((time.monotonic(), progress.frames))

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as folder:
        started = time.monotonic()
        run = TrainingRun(
            config,
            Path(folder) / "bench.ckpt",
            on_progress=on_progress,
            save_every_s=float("inf"),
            time_limit_s=seconds,
        )
        run.adopt_skills(bundled_skills_checkpoint("kix-r"), "bundled")
        if on_ray:
            from kix_cli.learning import ray_rollouts

            start = ray_rollouts.RayRollouts._start

            def counting(self: Any) -> dict[int, Any]:
                pending = start(self)
                sent.append(self.bytes_per_update)
                return pending

            ray_rollouts.RayRollouts._start = counting  # type: ignore[method-assign]
            try:
                run.run()
            finally:
                ray_rollouts.RayRollouts._start = start  # type: ignore[method-assign]
                import ray

                ray.shutdown()  # each row starts Ray afresh: its start-up is in the row
        else:
            run.run()
    (t0, f0), (t1, f1) = stamps[0], stamps[-1]
    return {
        "workers": workers,
        "overlap": overlap,
        "actors": workers if overlap else workers - 1,
        "fps": (f1 - f0) / (t1 - t0) if t1 > t0 else float("nan"),
        "first_batch_s": t0 - started,
        "frames": f1,
        "bytes_per_update": sent[-1] if sent else 0,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = [measure(w, o, args.seconds, args.envs) for w, o in ROWS]
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    alone = next(r["fps"] for r in rows if r["workers"] == 1 and not r["overlap"])
    for r in rows:
        name = f"{'overlap' if r['overlap'] else 'workers'} x{r['workers']}"
        print(
            f"{name:11} ({r['actors']} actors)  {r['fps']:8,.0f} frames/s  "
            f"({r['fps'] / alone:4.2f}x one process)  first batch {r['first_batch_s']:5.1f} s  "
            f"{r['bytes_per_update']:,} B/update"
        )


if __name__ == "__main__":
    main()
