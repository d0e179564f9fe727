"""A run's metrics CSV: one row per value (wall_s, stage, frames, metric, value), with
CleanRL's metric names, beside the checkpoint as ``<stem>.csv``."""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path
from typing import Any

HEADER = ["wall_s", "stage", "frames", "metric", "value"]


class MetricsFile:
    """Appends a run's rows; a new run's first row starts the file afresh."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        # Started by a new run's first row, or by carry() when resuming.
        self.started = False

    def log(self, wall_s: float, stage: str, frames: int, metrics: dict[str, float]) -> None:
        """One row per metric (NaN values are left out)."""
        new = not self.started
        self.started = True
        with self.path.open("w" if new else "a", newline="") as handle:
            writer = csv.writer(handle)
            if new:
                writer.writerow(HEADER)
            for key, value in sorted(metrics.items()):
                if isinstance(value, float) and math.isnan(value):
                    continue
                writer.writerow([wall_s, stage, frames, key, f"{value:.6g}"])

    def carry(self, source: Path, frames: int) -> None:
        """Start from ``source``'s rows (the resumed run's), dropping those past
        ``frames`` (the checkpoint's count: a crash after the last save left them
        behind, and the resumed run logs them again) and any cut-off last row. The
        file is replaced atomically."""
        from kix_registry.weights import atomic_write

        if not source.exists():
            return
        kept = []
        with source.open(newline="") as handle:
            for row in csv.reader(handle):
                if len(row) != 5 or row[0] == HEADER[0]:
                    continue
                try:
                    if int(row[2]) <= frames:
                        kept.append(row)
                except ValueError:
                    continue

        def write(handle: Any) -> None:
            text = io.StringIO()
            writer = csv.writer(text)
            writer.writerow(HEADER)
            writer.writerows(kept)
            handle.write(text.getvalue().encode())

        atomic_write(self.path, write)
        self.started = True
