"""Draw several runs' training success against frames, one line each.

Usage: .venv/bin/python scripts/plot_runs.py [--task-frames] OUT.png LABEL=RUN.csv[@F1,F2] [...]

Reads each metrics CSV's ``charts/success_rate`` (over the run's window of recent
episodes) and draws its running mean over 20 rows against the run's meta frames: how
far each lever has got at the same frame count. The window starts empty when a run
starts or resumes, and fills first with the short episodes, the successful ones: the
:data:`SETTLE` frames after the start and after each resume at F1, F2, ... (meta
frames) are left out. A curriculum's first environments are not drawn (only the
``meta`` stage, the task itself); ``--task-frames`` counts frames from where each run
reached the task instead of from its start, so runs with curricula of different
lengths line up.
"""

from __future__ import annotations

import csv
import sys

import numpy as np

#: Frames after a start or a resume before the episode window means anything.
SETTLE = 100_000


def success_curve(
    path: str, resumes: list[float], task_frames: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    frames, success = [], []
    with open(path, newline="") as handle:
        rows = [r for r in csv.DictReader(handle) if r["metric"] == "charts/success_rate"]
    starts = [float(rows[0]["frames"])] if rows else []
    for row in rows:
        at = float(row["frames"])
        if row["stage"] != "meta" or any(s <= at < s + SETTLE for s in [*starts, *resumes]):
            continue
        frames.append(at)
        success.append(float(row["value"]))
    frames_a, success_a = np.asarray(frames), np.asarray(success)
    if task_frames:
        first_task_row = next((float(r["frames"]) for r in rows if r["stage"] == "meta"), 0.0)
        frames_a = frames_a - first_task_row
    window = min(20, len(success_a)) or 1
    smooth = np.convolve(success_a, np.ones(window) / window, mode="valid")
    return frames_a[window - 1 :], smooth


def main(argv: list[str]) -> None:
    task_frames = bool(argv) and argv[0] == "--task-frames"
    argv = argv[1:] if task_frames else argv
    if len(argv) < 2:
        sys.exit(__doc__.strip().splitlines()[2])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for spec in argv[1:]:
        label, _, where = spec.partition("=")
        path, _, marks = where.partition("@")
        resumes = [float(m) for m in marks.split(",") if m]
        frames, success = success_curve(path, resumes, task_frames)
        ax.plot(frames / 1e6, success, label=label)
    ax.set_xlabel("meta frames on the task (millions)" if task_frames else "meta frames (millions)")
    ax.set_ylabel("training success (running mean of 20 updates)")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(argv[0], dpi=120)
    print(f"wrote {argv[0]}")


if __name__ == "__main__":
    main(sys.argv[1:])
