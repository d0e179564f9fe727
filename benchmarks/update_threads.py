"""The meta and skill updates in two threads against one after the other, on the
learned Task 0 meta stage with fine-tuned skills.

Usage: nice -n 10 .venv/bin/python benchmarks/update_threads.py [--pairs 5] [--frames 30000]

The workload is ``kix train --agent kix-r --env full --preset learned --skills-from
bundled --finetune-skills --stage meta`` with 16 environments and one torch thread,
in this process. Both settings train the same run bit for bit
(``tests/test_update_threads.py``), so every run does the same work; runs alternate
off, on, off, on, ... (``--on-first``: on, off, ...) after one warm-up run. Per run:
wall and CPU seconds (the process's, both threads) per iteration, the updates' wall
per iteration and frames/s; printed as medians over the runs of each setting, with
the on/off ratios (of the medians, and the median of the pairs' ratios), the CPU /
wall of the runs with the overlap (above 1 only where they got more than a core) and
the load average before and after.

From the updates' own durations in the runs without the overlap it also gives the
updates' total under perfect overlap for two ways of splitting them: the meta update
in one thread and every skill update in the other, and the trainer's (the skill
updates start in the worker and the caller takes those not yet started once the meta
update is done).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections import deque
from pathlib import Path
from typing import Any

import torch

from kix_cli.envs.catalog import resolve_env
from kix_cli.learning import kix
from kix_cli.learning.config import make_config
from kix_cli.training import TrainingRun, bundled_skills_checkpoint


class _Clock:
    """Wall and CPU time of train_iteration, of the updates, and of each update."""

    def __init__(self) -> None:
        self.iterations: list[tuple[float, float]] = []  # (wall, process CPU)
        self.updates: list[float] = []  # wall of _run_updates
        self.jobs: list[list[float]] = []  # per iteration: meta, then each skill's wall
        self._patches: list[tuple[Any, str, Any]] = []

    def _wrap(self, owner: Any, name: str, around: Any) -> None:
        original = getattr(owner, name)
        self._patches.append((owner, name, original))
        setattr(owner, name, around(original))

    def __enter__(self) -> _Clock:
        def iteration(original: Any) -> Any:
            def run(trainer: Any) -> Any:
                wall, cpu = time.perf_counter(), time.process_time()
                self.jobs.append([])
                logs = original(trainer)
                self.iterations.append((time.perf_counter() - wall, time.process_time() - cpu))
                return logs

            return run

        def updates(original: Any) -> Any:
            def run(trainer: Any, jobs: Any) -> Any:
                wall = time.perf_counter()
                out = original(trainer, jobs)
                self.updates.append(time.perf_counter() - wall)
                return out

            return run

        def job(original: Any) -> Any:
            def run(learner: Any, *args: Any) -> Any:
                wall = time.perf_counter()
                out = original(learner, *args)
                self.jobs[-1].append(time.perf_counter() - wall)
                return out

            return run

        self._wrap(kix.KixTrainer, "train_iteration", iteration)
        self._wrap(kix.KixTrainer, "_run_updates", updates)
        self._wrap(kix.MetaLearner, "optimize", job)
        self._wrap(kix.SkillLearner, "update", job)
        return self

    def __exit__(self, *exc: object) -> None:
        for owner, name, original in reversed(self._patches):
            setattr(owner, name, original)


def _run(frames: int, seed: int, overlap: bool) -> _Clock:
    config = make_config(
        "learned",
        agent="kix-r",
        env=resolve_env("full"),
        frames=frames,
        stage="meta",
        finetune_skills=True,
        envs=16,
        seed=seed,
    )
    original = kix.KixTrainer.overlap_updates
    kix.KixTrainer.overlap_updates = overlap
    try:
        with tempfile.TemporaryDirectory() as folder, _Clock() as clock:
            run = TrainingRun(config, Path(folder) / "bench.ckpt", save_every_s=float("inf"))
            run.adopt_skills(bundled_skills_checkpoint("kix-r"), "bundled")
            run.run()
    finally:
        kix.KixTrainer.overlap_updates = original
    return clock


def _split(jobs: list[float]) -> tuple[float, float, float]:
    """(one after the other, meta | all skills, the trainer's split) of one
    iteration's update durations under perfect overlap."""
    meta, skills = jobs[0], jobs[1:]
    alone = meta + sum(skills)
    two = max(meta, sum(skills))
    worker, caller = 0.0, meta
    queue = deque(skills)
    while queue:  # whichever thread is free first takes its end of the queue
        if worker <= caller:
            worker += queue.popleft()
        else:
            caller += queue.pop()
    return alone, two, max(worker, caller)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=int, default=5)
    parser.add_argument("--frames", type=int, default=30_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--on-first", action="store_true", help="on, off, on, off, ...")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cores = len(os.sched_getaffinity(0))
    print(f"cores: {cores}, enough for the overlap: {kix.cores_for_overlap()}")
    _run(4_000, args.seed, True)  # warm-up: imports, numba's cache, first allocations
    load_before = os.getloadavg()
    runs: dict[bool, list[_Clock]] = {False: [], True: []}
    for pair in range(args.pairs):
        for overlap in (True, False) if args.on_first else (False, True):
            clock = _run(args.frames, args.seed, overlap)
            runs[overlap].append(clock)
            n = len(clock.iterations)
            print(
                f"pair {pair} {'on ' if overlap else 'off'}: {n} iterations, "
                f"{sum(w for w, _ in clock.iterations) / n:.3f} s wall, "
                f"{sum(c for _, c in clock.iterations) / n:.3f} s CPU, "
                f"updates {sum(clock.updates) / n:.3f} s per iteration, "
                f"load {os.getloadavg()[0]:.2f}",
                flush=True,
            )
    load_after = os.getloadavg()

    def median(overlap: bool, measure: Any) -> float:
        return statistics.median(measure(clock) for clock in runs[overlap])

    measures = {
        "wall per iteration (s)": lambda c: sum(w for w, _ in c.iterations) / len(c.iterations),
        "CPU per iteration (s)": lambda c: sum(u for _, u in c.iterations) / len(c.iterations),
        "updates' wall per iteration (s)": lambda c: sum(c.updates) / len(c.updates),
        "frames/s": lambda c: args.frames / sum(w for w, _ in c.iterations),
    }
    print(f"\nmedians of {args.pairs} runs each, {args.frames:,} frames a run")
    print(f"{'':34s} {'off':>8s} {'on':>8s} {'on/off':>7s}")
    for name, measure in measures.items():
        off, on = median(False, measure), median(True, measure)
        print(f"{name:34s} {off:8.3f} {on:8.3f} {on / off:7.3f}")
    print("median of the pairs' on/off ratios:", end="")
    for name, measure in measures.items():
        ratios = [measure(on) / measure(off) for off, on in zip(runs[False], runs[True])]
        print(f" {name} {statistics.median(ratios):.3f}", end=";")
    # Above 1 only where the process got more than one core's worth of CPU time.
    usage = [sum(c for _, c in k.iterations) / sum(w for w, _ in k.iterations) for k in runs[True]]
    print(f"\nCPU / wall with the overlap: median {statistics.median(usage):.3f}")
    print(f"load average (1, 5, 15 min) before {load_before} after {load_after}")
    iterations = [jobs for clock in runs[False] for jobs in clock.jobs if jobs]
    alone, two, split = (sum(column) for column in zip(*(_split(j) for j in iterations)))
    several = sum(len(j) > 2 for j in iterations)
    print(
        f"\nperfect overlap from the off runs' update durations ({len(iterations)} iterations, "
        f"{several} with two or more skill updates): one after the other {alone:.2f} s, "
        f"meta | skills {two:.2f} s ({two / alone:.3f}), "
        f"the trainer's split {split:.2f} s ({split / alone:.3f})"
    )


if __name__ == "__main__":
    main()
