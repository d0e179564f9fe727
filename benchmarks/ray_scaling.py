"""The meta stage on 1Dlhb (bundled skills, a learning meta-policy) on each backend.

    .venv/bin/python benchmarks/ray_scaling.py [--seconds 60] [--envs 16] [--json]

Rows: the local backend with 1 and 2 rollout workers (this process plus forked
processes), then Ray with 2, 3 and 5 workers: this process's share plus 1, 2 and 4
actors. For each: the
stage's frames/s once running (frames after the first batch over the time after it),
the seconds until the first batch was in (start-up: Ray's start, the actors' imports
and environments, one batch), and the bytes of weights sent per update. Run it on a
quiet machine: every row shares the same cores.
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

ROWS = [("local", 1), ("local", 2), ("ray", 2), ("ray", 3), ("ray", 5)]


def measure(backend: str, workers: int, seconds: float, envs: int) -> dict[str, Any]:
    config = make_config(
        agent="kix-r",
        env=resolve_env("1dlhb"),
        frames=10**12,
        stage="meta",
        envs=envs,
        rollout_workers=workers,
    )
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
            backend=backend,
        )
        run.adopt_skills(bundled_skills_checkpoint("kix-r"), "bundled")
        if backend == "ray":
            from kix_cli.learning import ray_rollouts

            collect = ray_rollouts.RayRollouts.collect

            def counting(self: Any) -> list[Any]:
                shares = collect(self)
                sent.append(self.bytes_per_update)
                return shares

            ray_rollouts.RayRollouts.collect = counting  # type: ignore[method-assign]
            try:
                run.run()
            finally:
                ray_rollouts.RayRollouts.collect = collect  # type: ignore[method-assign]
                import ray

                ray.shutdown()  # each row starts Ray afresh: its start-up is in the row
        else:
            run.run()
    (t0, f0), (t1, f1) = stamps[0], stamps[-1]
    return {
        "backend": backend,
        "workers": workers,
        "actors": workers - 1 if backend == "ray" else 0,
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
    rows = [measure(b, w, args.seconds, args.envs) for b, w in ROWS]
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    base = {r["workers"]: r["fps"] for r in rows if r["backend"] == "local"}
    for r in rows:
        versus = r["fps"] / base[2] if 2 in base else float("nan")
        print(
            f"{r['backend']:5} x{r['workers']} ({r['actors']} actors)  {r['fps']:8,.0f} frames/s  "
            f"({versus:4.2f}x local x2)  first batch {r['first_batch_s']:5.1f} s  "
            f"{r['bytes_per_update']:,} B/update"
        )


if __name__ == "__main__":
    main()
