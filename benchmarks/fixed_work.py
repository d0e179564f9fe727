"""CPU and wall seconds of a fixed amount of meta-stage work: the same frames from the
same seed, so two commits can be compared on identical runs.

    .venv/bin/python benchmarks/fixed_work.py [meta_1dlhb|meta_task0] [FRAMES]

Runs one of ``kix bench``'s workloads (the bundled skills, a learning meta-policy) for
FRAMES meta frames (default 30,000) and prints one JSON line. On a noisy machine run
both commits several times, interleaved, and compare the best of each.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from kix_cli.bench import WORKLOADS
from kix_cli.envs.catalog import resolve_env
from kix_cli.learning.config import make_config
from kix_cli.training import TrainingRun, bundled_skills_checkpoint


def main() -> None:
    name = sys.argv[1] if len(sys.argv) > 1 else "meta_1dlhb"
    frames = int(sys.argv[2]) if len(sys.argv) > 2 else 30_000
    spec = dict(WORKLOADS[name])
    spec.pop("skills")
    env = spec.pop("env")
    config = make_config(
        env=resolve_env(env), frames=frames, pretrain_frames=10**9, envs=16, seed=0, **spec
    )
    with tempfile.TemporaryDirectory() as folder:
        run = TrainingRun(config, Path(folder) / "x.ckpt", save_every_s=float("inf"), threads=1)
        run.adopt_skills(bundled_skills_checkpoint(config.agent), "bundled")
        cpu, wall = time.process_time(), time.perf_counter()
        run.run()
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    print(json.dumps({"workload": name, "frames": frames, "cpu_s": round(cpu, 2),
                      "wall_s": round(wall, 2)}))  # fmt: skip


if __name__ == "__main__":
    main()
