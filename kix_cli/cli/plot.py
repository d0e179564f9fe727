"""``kix plot``: a run's learning curves as a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from kix_cli.cli.display import stderr
from kix_cli.cli.errors import fail, fail_from


def plot_command(
    run: Annotated[Path, typer.Argument(help="A run's checkpoint (.ckpt) or its metrics CSV.")],
    out: Annotated[
        Path | None, typer.Option("--out", help="PNG to write (default: beside the run).")
    ] = None,
) -> None:
    """Plot a training run: meta-level (or BASE) return and success, and each skill."""
    import kix_cli.cli.guards as guards
    from kix_cli.plots import MetricsError, plot_training_curves

    csv_path = run.with_suffix(".csv") if run.suffix == ".ckpt" else run
    target = out or csv_path.with_suffix(".png")
    guards.check_output(target)
    try:
        written = plot_training_curves(csv_path, target)
    except MetricsError as error:
        raise fail_from(error) from None
    except OSError as error:
        raise fail(f"--out {target}: cannot write it ({error.strerror or error})") from None

    stderr().print(f"wrote {written}")
