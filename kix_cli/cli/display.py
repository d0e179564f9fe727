"""What commands show on stderr: consoles, progress bars, a training run's display.

stdout carries only results (tables, ``--json``), so output can be piped.

Every long command (``kix train``, ``eval``, ``transfer``, ``plan``) shows its
progress through :func:`progress`. On a terminal that is rich's live display: per
bar a description, the bar, done/total, the time elapsed, the time remaining and a
line of numbers (fps and success for training, success so far for evaluation). When
stderr is not a terminal (a cluster job's log, a pipe, a file), the same bars print
plain lines instead, one per bar every ``KIX_PROGRESS_INTERVAL`` seconds (default
30; ``0`` prints one at every update), and one more when a bar completes::

    meta: 40,960/1,000,000 frames (4%) · 0:00:12 elapsed · 0:04:41 left · 3,412 fps · ...
    r.ckpt on task 1: 120/200 episodes (60%) · 0:00:40 elapsed · 0:00:27 left · success 54/120 (45%)

A line is printed at the first update after the interval has passed, so a bar whose
updates are further apart prints at every update.
"""

from __future__ import annotations

import math
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from kix_cli.cli.errors import fail

PROGRESS_INTERVAL_ENV = "KIX_PROGRESS_INTERVAL"
# Set once a command has said what an interrupt (Ctrl-C, SIGTERM) left behind.
INTERRUPT_REPORTED: list[bool] = []
DEFAULT_PROGRESS_INTERVAL_S = 30.0


def stderr() -> Any:
    """A rich console on stderr (progress, notes and errors; stdout carries --json)."""
    from rich.console import Console

    return Console(stderr=True)


def progress_interval() -> float:
    """Seconds between two plain progress lines: ``$KIX_PROGRESS_INTERVAL``, or 30."""
    raw = os.environ.get(PROGRESS_INTERVAL_ENV, "").strip()
    if not raw:
        return DEFAULT_PROGRESS_INTERVAL_S
    try:
        value = float(raw)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value >= 0):
        raise fail(f"{PROGRESS_INTERVAL_ENV} must be a number of seconds >= 0, got {raw!r}", True)
    return value


def is_terminal(console: Any) -> bool:
    """Whether ``console`` writes to a terminal (live bars) or not (plain lines)."""
    isatty = getattr(console.file, "isatty", None)
    try:
        return bool(isatty is not None and isatty())
    except (OSError, ValueError):
        return False


def clock(seconds: float | None) -> str:
    """``H:MM:SS``, or ``-:--:--`` when unknown."""
    if seconds is None or not math.isfinite(seconds):
        return "-:--:--"
    whole = max(0, int(seconds))
    return f"{whole // 3600}:{whole % 3600 // 60:02d}:{whole % 60:02d}"


@dataclass
class _PlainBar:
    description: str
    total: float | None
    completed: float
    info: str
    started: float
    start_completed: float
    last_line: float
    finished_shown: bool = False

    @property
    def finished(self) -> bool:
        return self.total is not None and self.completed >= self.total


class ProgressBars:
    """Progress bars on stderr: rich's live bars on a terminal, plain lines elsewhere
    (see the module's docstring). The calls are rich's: ``with bars:``,
    ``add_task(description, total, completed, info=...)``, ``update(task, completed=,
    advance=, info=)``, ``advance(task)``; ``info`` is the text after the times."""

    def __init__(
        self,
        console: Any,
        unit: str = "",
        transient: bool = True,
        live: bool | None = None,
        interval: float | None = None,
        now: Callable[[], float] = time.monotonic,
    ) -> None:
        self.console = console
        self.unit = unit
        self.live = is_terminal(console) if live is None else live
        self.interval = progress_interval() if interval is None else interval
        self._now = now
        self._plain: dict[int, _PlainBar] = {}
        self._rich: Any = None
        if self.live:
            self._rich = _rich_progress(console, unit, transient)

    def __enter__(self) -> ProgressBars:
        if self._rich is not None:
            self._rich.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._rich is not None:
            self._rich.stop()

    def add_task(
        self, description: str, total: float | None = None, completed: float = 0, info: str = ""
    ) -> int:
        if self._rich is not None:
            return self._rich.add_task(description, total=total, completed=completed, info=info)
        now = self._now()
        task = len(self._plain)
        bar = _PlainBar(description, total, completed, info, now, completed, now)
        self._plain[task] = bar
        if self.interval <= 0 or bar.finished:
            self._print(bar, now)
        return task

    def update(
        self,
        task: int,
        completed: float | None = None,
        advance: float | None = None,
        info: str | None = None,
    ) -> None:
        if self._rich is not None:
            fields = {"info": info} if info is not None else {}
            self._rich.update(task, completed=completed, advance=advance, **fields)
            return
        bar = self._plain[task]
        if completed is not None:
            bar.completed = completed
        if advance is not None:
            bar.completed += advance
        if info is not None:
            bar.info = info
        now = self._now()
        if bar.finished:
            if not bar.finished_shown:
                self._print(bar, now)
        elif now - bar.last_line >= self.interval:
            self._print(bar, now)

    def advance(self, task: int, advance: float = 1) -> None:
        self.update(task, advance=advance)

    def episodes(self, description: str, total: int) -> Callable[[Any], None]:
        """A bar of ``total`` episodes and the callback that advances it by one
        finished episode (anything with ``.success``: an evaluation's ``on_episode``),
        showing the success so far."""
        task = self.add_task(description, total=total, info="success -")
        done = [0, 0]

        def on_episode(episode: Any) -> None:
            done[0] += 1
            done[1] += bool(episode.success)
            rate = done[1] / done[0]
            self.update(task, advance=1, info=f"success {done[1]}/{done[0]} ({rate:.0%})")

        return on_episode

    def _print(self, bar: _PlainBar, now: float) -> None:
        bar.last_line = now
        bar.finished_shown = bar.finished
        count = f"{bar.completed:,.0f}"
        if bar.total is not None:
            count += f"/{bar.total:,.0f}"
        if self.unit:
            count += f" {self.unit}"
        if bar.total:
            count += f" ({min(bar.completed / bar.total, 1.0):.0%})"
        parts = [f"{bar.description}: {count}", f"{clock(now - bar.started)} elapsed"]
        if bar.total is not None and not bar.finished:
            parts.append(f"{clock(_remaining(bar, now))} left")
        if bar.info:
            parts.append(bar.info)
        self.console.out(" · ".join(parts), highlight=False)


def _remaining(bar: _PlainBar, now: float) -> float | None:
    """Seconds left at the bar's mean rate since it started (None before any progress)."""
    done = bar.completed - bar.start_completed
    if bar.total is None or done <= 0:
        return None
    return (bar.total - bar.completed) * (now - bar.started) / done


def _rich_progress(console: Any, unit: str, transient: bool) -> Any:
    from rich.progress import BarColumn, Progress, ProgressColumn, TextColumn, TimeElapsedColumn
    from rich.text import Text

    class Remaining(ProgressColumn):
        """The time left at the recent rate (rich's estimate), as ``0:04:41 left``."""

        def render(self, task: Any) -> Text:
            if task.finished:
                return Text("")
            return Text(f"{clock(task.time_remaining)} left", style="progress.remaining")

    count = "{task.completed:,.0f}/{task.total:,.0f}" + (f" {unit}" if unit else "")
    return Progress(
        TextColumn("{task.description}", style="bold", markup=False),
        BarColumn(),
        TextColumn(count, markup=False),
        TimeElapsedColumn(),
        Remaining(),
        TextColumn("{task.fields[info]}", markup=False),
        console=console,
        transient=transient,
    )


def progress(console: Any | None = None, unit: str = "", transient: bool = True) -> ProgressBars:
    """Progress bars on stderr (``console``, default :func:`stderr`): live and
    transient on a terminal, plain lines otherwise."""
    return ProgressBars(console if console is not None else stderr(), unit, transient)


def _stats_line(stats: dict[str, float], episodes: int) -> str:
    def pct(key: str) -> str:
        value = stats.get(key)
        return "-" if value is None or value != value else f"{value:.0%}"

    parts = [f"{episodes:,} episodes", f"success {pct('success_rate')}"]
    if stats.get("mean_return") == stats.get("mean_return") and "mean_return" in stats:
        parts.append(f"return {stats['mean_return']:.3f}")
    if "meta_return" in stats and stats["meta_return"] == stats["meta_return"]:
        parts.append(f"meta {stats['meta_return']:.2f}")
    skills = [
        f"{key.split('/', 1)[1]} {pct(key)}" for key in sorted(stats) if key.startswith("skill_")
    ]
    if skills:
        parts.append("skills: " + ", ".join(skills))
    return " · ".join(parts)


def mount_point(path: Path) -> Path:
    """The mount point (the device's folder) holding ``path``."""
    current = Path(os.path.abspath(path))
    while not current.exists() and current != current.parent:
        current = current.parent
    while not os.path.ismount(current) and current != current.parent:
        current = current.parent
    return current


def write_failure(error: OSError, out: Path) -> Exception:
    """The one line for a training run's write that failed: what could not be
    written, why, and what is still on disk (checkpoints are written atomically)."""
    import errno

    target = Path(error.filename) if error.filename else out
    kept = (
        f"the last checkpoint ({out}) is intact; continue with --resume {out} once there is room"
        if out.exists()
        else "no checkpoint was saved"
    )
    if error.errno in (errno.ENOSPC, errno.EDQUOT):
        what = "no space left" if error.errno == errno.ENOSPC else "disk quota exceeded"
        return fail(f"{what} on {mount_point(target)} writing {target}; {kept}")
    reason = error.strerror or str(error) or type(error).__name__
    return fail(f"cannot write {target} ({reason}); {kept}")


def run_with_progress(run: Any, out: Path, console: Any) -> dict[str, Any]:
    """Run a :class:`~kix_cli.training.TrainingRun` under the progress display (a bar
    per stage: frames, fps, time left, the recent episodes' success); Ctrl-C and
    SIGTERM save the checkpoint and say how to resume. However the run ends, its
    metrics' writers (TensorBoard) are flushed and closed."""
    from kix_cli.learning.rollouts import CollectorError
    from kix_cli.training import StageProgress, TrainingError

    bars = progress(console, unit="frames", transient=False)
    tasks: dict[str, int] = {}

    def on_progress(p: StageProgress) -> None:
        info = f"{p.fps:,.0f} fps · {_stats_line(p.stats, int(run.counters.episodes))}"
        if p.stage not in tasks:
            # Added at the stage's current count: a resumed stage's frames are not
            # taken for this session's speed.
            tasks[p.stage] = bars.add_task(p.stage, total=p.total, completed=p.frames, info=info)
        else:
            bars.update(tasks[p.stage], completed=p.frames, info=info)

    run.on_progress = on_progress
    # SIGTERM saves like Ctrl-C does: the run is killed between two updates at worst.
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        with bars:
            summary = run.run()
    except KeyboardInterrupt:
        INTERRUPT_REPORTED.append(True)
        if run.counters.updates or out.exists():
            console.print(
                f"interrupted: checkpoint saved to {out}; continue with --resume {out}",
                soft_wrap=True,
            )
        else:
            console.print("interrupted before the first update: nothing was saved")
        raise
    except TrainingError as error:
        raise fail(str(error)) from None
    except CollectorError as error:
        if not out.exists():
            raise fail(f"{error}; nothing was saved") from None
        raise fail(f"{error}; checkpoint saved to {out}, continue with --resume {out}") from None
    except OSError as error:  # a full disk, a folder removed: writes are atomic
        raise write_failure(error, out) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
        metrics = getattr(run, "metrics", None)
        if metrics is not None and hasattr(metrics, "close"):
            metrics.close()
    return summary
