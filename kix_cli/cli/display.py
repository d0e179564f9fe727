"""What commands show on stderr: consoles, progress bars, a training run's display.

stdout carries only results (tables, ``--json``), so output can be piped.
"""

from __future__ import annotations

import signal
from pathlib import Path
from typing import Any

from kix_cli.cli.errors import fail


def stderr() -> Any:
    """A rich console on stderr (progress, notes and errors; stdout carries --json)."""
    from rich.console import Console

    return Console(stderr=True)


def progress() -> Any:
    """A transient progress bar on stderr: description, bar, done/total, elapsed."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    return Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=stderr(),
        transient=True,
    )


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


def run_with_progress(run: Any, out: Path, console: Any) -> dict[str, Any]:
    """Run a :class:`~kix_cli.training.TrainingRun` under a rich progress display;
    Ctrl-C and SIGTERM save the checkpoint and say how to resume."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from kix_cli.learning.workers import CollectorError
    from kix_cli.training import StageProgress, TrainingError

    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:,.0f}/{task.total:,.0f} frames"),
        TextColumn("{task.fields[fps]:,.0f} fps"),
        TimeElapsedColumn(),
        TextColumn("{task.fields[stats]}"),
        console=console,
    )
    tasks: dict[str, Any] = {}

    def on_progress(p: StageProgress) -> None:
        if p.stage not in tasks:
            tasks[p.stage] = progress.add_task(p.stage, total=p.total, fps=0.0, stats="")
        progress.update(
            tasks[p.stage],
            completed=p.frames,
            fps=p.fps,
            stats=_stats_line(p.stats, int(run.counters.episodes)),
        )

    run.on_progress = on_progress
    # SIGTERM saves like Ctrl-C does: the run is killed between two updates at worst.
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        with progress:
            summary = run.run()
    except KeyboardInterrupt:
        if run.counters.updates or out.exists():
            console.print(f"interrupted: checkpoint saved to {out}; continue with --resume {out}")
        else:
            console.print("interrupted before the first update: nothing was saved")
        raise
    except TrainingError as error:
        raise fail(str(error)) from None
    except CollectorError as error:
        if not out.exists():
            raise fail(f"{error}; nothing was saved") from None
        raise fail(f"{error}; checkpoint saved to {out}, continue with --resume {out}") from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    return summary
