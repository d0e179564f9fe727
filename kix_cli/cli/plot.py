"""``kix plot``: a run's learning curves as a PNG."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from kix_cli.cli.display import stderr
from kix_cli.cli.errors import fail, fail_from


def plot_command(
    run: Annotated[
        Path,
        typer.Argument(
            help="A run's checkpoint (.ckpt), its metrics CSV, or a bundled checkpoint's "
            "name (kix-r-1dlhb).",
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out", help="PNG to write (default: beside the run; NAME.png for a bundled one)."
        ),
    ] = None,
) -> None:
    """Plot a training run: meta-level (or BASE) return and success, and each skill."""
    import kix_cli.cli.guards as guards
    from kix_cli.checkpoints import BUNDLED_DIR, bundled_names
    from kix_cli.plots import MetricsError, plot_training_curves

    csv_path = run.with_suffix(".csv") if run.suffix == ".ckpt" else run
    default_out = csv_path.with_suffix(".png")
    name = run.stem if run.suffix in ("", ".ckpt") else None
    if not run.exists() and "/" not in str(run) and name in bundled_names():
        # A bundled checkpoint ships its metrics beside it; the plot goes here.
        csv_path, default_out = BUNDLED_DIR / f"{name}.csv", Path(f"{name}.png")
    target = out or default_out
    guards.check_output(target)
    try:
        written = plot_training_curves(csv_path, target)
    except MetricsError as error:
        raise fail_from(error) from None
    except OSError as error:
        raise fail(f"--out {target}: cannot write it ({error.strerror or error})") from None

    stderr().print(f"wrote {written}")
