"""A run's metrics: one row per value (wall_s, stage, frames, metric, value), with
CleanRL's metric names, in a CSV beside the checkpoint as ``<stem>.csv`` and, when
asked (``kix train --tensorboard DIR``), as TensorBoard scalars too.

:meth:`MetricsFile.log` is the one place a row is written: it goes to the CSV and,
with :meth:`MetricsFile.add_tensorboard`, to ``DIR/<stage>`` (``DIR/meta``,
``DIR/base``, ``DIR/skills/<name>``: one TensorBoard run per stage, so each stage's
curves are told apart while the tags stay the CSV's metric names). Every scalar has
the CSV row's metric name, its value (the number the CSV holds), its frame count as
the global step and its ``wall_s`` as wall time (``wall_s`` after a clock origin
fixed when the session's first row is written, so the differences between two
events' wall times are those of their ``wall_s``).

TensorBoard sees what the CSV keeps: the first events of a new run hide what an
earlier run left in ``DIR``, and those of a resumed run hide the events past the
checkpoint's frames (a crash after the last save left them behind, and the CSV
drops them too), through TensorBoard's own ``purge_step``. Events are written in the
background and flushed every 30 s and by :meth:`MetricsFile.close`.

A TensorBoard writer that fails (a full disk, a folder removed) does not end the run:
one warning names the error, TensorBoard logging stops, and the CSV and checkpoints
go on. The writer thread's own traceback is not printed. A CSV row that cannot be
written raises ``OSError`` naming the CSV.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

from kix_registry.errors import UserError

HEADER = ["wall_s", "stage", "frames", "metric", "value"]
TENSORBOARD_INSTALL = 'pip install -e ".[tensorboard]" (or pip install tensorboard)'


class MetricsError(UserError):
    """Metrics that cannot be written where asked (reported as one line)."""


def require_tensorboard() -> None:
    """Raise :class:`MetricsError` unless TensorBoard's writer can be imported."""
    try:
        import tensorboard  # noqa: F401
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        raise MetricsError(
            f"TensorBoard logging needs the tensorboard package: {TENSORBOARD_INSTALL}"
        ) from None


class MetricsFile:
    """Appends a run's rows; a new run's first row starts the file afresh."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        # Started by a new run's first row, or by carry() when resuming.
        self.started = False
        self.tensorboard: Path | None = None
        # The frames up to which carry() kept the resumed run's rows.
        self._carried_frames: int | None = None
        self._writers: dict[str, Any] = {}
        self._purged: set[str] = set()  # stages whose older events were hidden
        self._clock: float | None = None
        # Why TensorBoard logging stopped (warned once), or None.
        self.tensorboard_failed: str | None = None

    def add_tensorboard(self, directory: Path) -> None:
        """Also write every row to TensorBoard event files under ``directory``
        (created now; a writer per stage is opened with that stage's first row)."""
        require_tensorboard()
        directory = Path(directory)
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            reason = error.strerror or type(error).__name__
            message = f"cannot create the TensorBoard directory {directory}: {reason}"
            raise MetricsError(message) from None
        if not os.access(directory, os.W_OK | os.X_OK):
            raise MetricsError(f"cannot write TensorBoard events in {directory}: not writable")
        self.tensorboard = directory
        _quiet_tensorboard_threads()

    def log(self, wall_s: float, stage: str, frames: int, metrics: dict[str, float]) -> None:
        """One row per metric (NaN values are left out), to every sink."""
        rows = []
        for key, value in sorted(metrics.items()):
            if isinstance(value, float) and math.isnan(value):
                continue
            rows.append((key, f"{value:.6g}"))
        new = not self.started
        try:
            with self.path.open("w" if new else "a", newline="") as handle:
                writer = csv.writer(handle)
                if new:
                    writer.writerow(HEADER)
                for key, text in rows:
                    writer.writerow([wall_s, stage, frames, key, text])
        except OSError as error:
            error.filename = error.filename or str(self.path)
            raise
        self.started = True
        if self.tensorboard is not None and rows:
            try:
                self._write_events(wall_s, stage, frames, rows)
            except OSError as error:
                self._stop_tensorboard(error)

    def _stop_tensorboard(self, error: OSError) -> None:
        """Warn once and stop writing events; the CSV and checkpoints go on."""
        reason = error.strerror or str(error) or type(error).__name__
        self.tensorboard_failed = f"{reason} ({error.filename or self.tensorboard})"
        print(
            f"warning: TensorBoard events stopped: {self.tensorboard_failed}; "
            f"the metrics go on in {self.path}",
            file=sys.stderr,
            flush=True,
        )
        self.tensorboard = None
        writers, self._writers = self._writers, {}
        for writer in writers.values():
            with contextlib.suppress(OSError):
                writer.close()

    def _write_events(self, wall_s: float, stage: str, frames: int, rows: list) -> None:
        if self._clock is None:
            self._clock = time.time() - wall_s
        writer = self._writers.get(stage)
        if writer is None:
            from torch.utils.tensorboard import SummaryWriter

            assert self.tensorboard is not None
            # Hide what the CSV does not hold: a new run's older events, a resumed
            # run's events past its checkpoint.
            kept = self._carried_frames
            purge = None if stage in self._purged else 0 if kept is None else kept + 1
            self._purged.add(stage)
            writer = SummaryWriter(str(self.tensorboard / stage), purge_step=purge, flush_secs=30)
            self._writers[stage] = writer
        walltime = self._clock + wall_s
        for key, text in rows:
            writer.add_scalar(key, float(text), global_step=frames, walltime=walltime)

    def flush(self) -> None:
        """Write out the TensorBoard events still queued."""
        try:
            for writer in self._writers.values():
                writer.flush()
        except OSError as error:
            self._stop_tensorboard(error)

    def close(self) -> None:
        """Flush and close the TensorBoard writers (the CSV is closed after every row);
        a later row opens them again."""
        writers, self._writers = self._writers, {}
        for writer in writers.values():
            try:
                writer.close()
            except OSError as error:
                if self.tensorboard is not None:
                    self._writers = {}
                    self._stop_tensorboard(error)

    def carry(self, source: Path, frames: int) -> None:
        """Start from ``source``'s rows (the resumed run's), dropping those past
        ``frames`` (the checkpoint's count: a crash after the last save left them
        behind, and the resumed run logs them again) and any cut-off last row. The
        file is replaced atomically."""
        from kix_registry.weights import atomic_write

        self._carried_frames = int(frames)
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


_QUIET = threading.Event()


def _quiet_tensorboard_threads() -> None:
    """Keep TensorBoard's writer threads from printing a traceback when a write fails:
    the failure reaches :class:`MetricsFile` at its next write, which warns once."""
    if _QUIET.is_set():
        return
    _QUIET.set()
    previous = threading.excepthook

    def hook(args: Any) -> None:
        name = type(args.thread).__name__ if args.thread is not None else ""
        if name == "_AsyncWriterThread" and issubclass(args.exc_type, OSError):
            return
        previous(args)

    threading.excepthook = hook
