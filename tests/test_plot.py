"""`kix plot`: a run's learning curves, and refusals of files that are not kix metrics."""

from __future__ import annotations

from tests.conftest import PNG_MAGIC, kix_in_process


def test_plot_draws_the_training_curves(kix_r_run, tmp_path) -> None:
    out, _ = kix_r_run
    png = tmp_path / "curves.png"
    result = kix_in_process("plot", str(out), "--out", str(png))
    assert result.returncode == 0, result.stderr
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_plot_refuses_a_file_that_is_not_kix_metrics(tmp_path) -> None:
    bad = tmp_path / "other.csv"
    bad.write_text("a,b\n1,2\n")
    result = kix_in_process("plot", str(bad))
    assert result.returncode == 1 and "not a kix metrics CSV" in result.stderr
    missing = kix_in_process("plot", str(tmp_path / "none.ckpt"))
    assert missing.returncode == 2 and "no such metrics file" in missing.stderr


def test_plot_takes_a_bundled_name_and_writes_here(tmp_path, monkeypatch) -> None:
    """Every other command takes bundled names; the plot lands in the working folder,
    not inside the installed package."""
    monkeypatch.chdir(tmp_path)
    result = kix_in_process("plot", "kix-r-1dlhb")
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "kix-r-1dlhb.png").read_bytes()[:8] == PNG_MAGIC


def _captured(monkeypatch):
    """Keep the figures the plot functions save (and still write them)."""
    import kix_cli.plots as plots

    figures = []
    real = plots._save

    def keep(fig, path):
        figures.append(fig)
        return real(fig, path)

    monkeypatch.setattr(plots, "_save", keep)
    return figures


def test_every_curve_panel_has_one_quantity_a_label_and_a_legend(tmp_path, monkeypatch):
    from kix_cli.checkpoints import BUNDLED_DIR
    from kix_cli.plots import plot_training_curves

    figures = _captured(monkeypatch)
    plot_training_curves(BUNDLED_DIR / "kix-r-1dlhb.csv", tmp_path / "c.png")
    (fig,) = figures
    panels = [ax for ax in fig.axes if ax.axison]
    assert len(panels) >= 3
    labels = [ax.get_ylabel() for ax in panels]
    assert all(labels) and "return" in labels and "success rate" in labels
    assert all(ax.get_legend() is not None for ax in panels)
    # Returns and success rates are never drawn against one y-axis.
    for ax in panels:
        names = {line.get_label() for line in ax.get_lines()}
        assert not ({"success rate"} & names and any("return" in n for n in names))


def test_return_profiles_have_integer_ranks_and_say_what_they_are(tmp_path, monkeypatch):
    from matplotlib.ticker import MaxNLocator

    from kix_cli.plots import PROFILE_NOTE, plot_return_profiles

    figures = _captured(monkeypatch)
    summary = {"agent": "planner", "ckpt": "planner", "topk_returns": [0.9, 0.8, 0.5]}
    plot_return_profiles([summary], tmp_path / "p.png", "profiles")
    (fig,) = figures
    (ax,) = fig.axes
    assert isinstance(ax.xaxis.get_major_locator(), MaxNLocator)
    ticks = [t for t in ax.get_xticks() if 1 <= t <= 3]
    assert ticks and all(float(t).is_integer() for t in ticks)
    assert PROFILE_NOTE in [text.get_text() for text in fig.texts]
