"""`kix plot`: a run's learning curves, and refusals of files that are not kix metrics."""

from __future__ import annotations

from tests.conftest import PNG_MAGIC, kix


def test_plot_draws_the_training_curves(kix_r_run, tmp_path) -> None:
    out, _ = kix_r_run
    png = tmp_path / "curves.png"
    result = kix("plot", str(out), "--out", str(png))
    assert result.returncode == 0, result.stderr
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_plot_refuses_a_file_that_is_not_kix_metrics(tmp_path) -> None:
    bad = tmp_path / "other.csv"
    bad.write_text("a,b\n1,2\n")
    result = kix("plot", str(bad))
    assert result.returncode == 1 and "not a kix metrics CSV" in result.stderr
    missing = kix("plot", str(tmp_path / "none.ckpt"))
    assert missing.returncode == 1 and "no such metrics file" in missing.stderr


def test_plot_takes_a_bundled_name_and_writes_here(tmp_path) -> None:
    """Every other command takes bundled names; the plot lands in the working folder,
    not inside the installed package."""
    import os
    import subprocess
    import sys

    result = subprocess.run(
        [sys.executable, "-m", "kix_cli", "plot", "kix-r-1dlhb"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env=os.environ,
    )
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "kix-r-1dlhb.png").read_bytes()[:8] == PNG_MAGIC
