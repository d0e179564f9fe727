"""Pictures: return profiles (the paper's evaluation figure) and training curves.

matplotlib is imported inside each function with the non-interactive Agg backend, so
plotting works on machines without a display and costs nothing until it is used.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from kix_registry.errors import UserError

from kix_cli.metric_names import current_name


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig: Any, path: Path) -> Path:
    """Write the figure atomically (:func:`~kix_registry.weights.atomic_write`)."""
    from kix_registry.weights import atomic_write

    fmt = Path(path).suffix.lstrip(".") or "png"
    return atomic_write(
        path, lambda handle: fig.savefig(handle, format=fmt, dpi=120, bbox_inches="tight")
    )


# What a return profile shows, printed under every figure that has one.
PROFILE_NOTE = (
    "A top-k return profile: an agent's k best episode returns, sorted from the best "
    "(rank 1) down; a curve that stays high for more ranks means more good episodes."
)


def _integer_ranks(ax: Any) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True, min_n_ticks=1))


def plot_return_profiles(summaries: Sequence[dict[str, Any]], path: Path, title: str) -> Path:
    """One curve per agent: its top-k episode returns, best first."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.4))
    for s in summaries:
        returns = s["topk_returns"]
        ax.plot(range(1, len(returns) + 1), returns, label=_agent_label(s), linewidth=1.8)
    _integer_ranks(ax)
    fig.text(0.5, 0.01, PROFILE_NOTE, ha="center", va="bottom", fontsize=6.5, wrap=True)
    fig.subplots_adjust(bottom=0.2)
    ax.set_xlabel("rank of episode (by return)")
    ax.set_ylabel("environment return")
    ax.set_ylim(bottom=0)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def _agent_label(summary: dict[str, Any]) -> str:
    if summary["agent"] == "planner":
        return "planner"
    return f"{summary['agent']} ({Path(str(summary['ckpt'])).stem})"


def plot_task_comparison(
    reports: Sequence[dict[str, Any]], path: Path, episodes: int, top_k: int
) -> Path:
    """Several tasks at once: each task's top-k return profiles in a row of panels,
    and below them a bar chart of every agent's success rate on every task, with its
    95% interval as the error bar."""
    plt = _pyplot()
    import numpy as np

    count = len(reports)
    fig = plt.figure(figsize=(3.4 * count, 7.2))
    grid = fig.add_gridspec(2, count, height_ratios=[1, 1.1], hspace=0.45)
    labels: list[str] = []
    for report in reports:
        for s in report["agents"]:
            if _agent_label(s) not in labels:
                labels.append(_agent_label(s))
    colours = {label: f"C{i}" for i, label in enumerate(labels)}
    for column, report in enumerate(reports):
        ax = fig.add_subplot(grid[0, column])
        for s in report["agents"]:
            returns = s["topk_returns"]
            label = _agent_label(s)
            ax.plot(range(1, len(returns) + 1), returns, color=colours[label], linewidth=1.6)
        ax.set_title(f"Task {report['task']}: top-{min(top_k, episodes)} returns", fontsize=9)
        ax.set_xlabel("rank of episode", fontsize=8)
        _integer_ranks(ax)
        if column == 0:
            ax.set_ylabel("environment return", fontsize=8)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    bars = fig.add_subplot(grid[1, :])
    width = 0.8 / max(1, len(labels))
    for i, label in enumerate(labels):
        xs, rates, low, high = [], [], [], []
        for t, report in enumerate(reports):
            for s in report["agents"]:
                if _agent_label(s) == label:
                    xs.append(t + (i - (len(labels) - 1) / 2) * width)
                    rates.append(s["success_rate"])
                    lo, hi = s["success_ci95"]
                    low.append(max(0.0, s["success_rate"] - lo))  # rounding can cross
                    high.append(max(0.0, hi - s["success_rate"]))
        bars.bar(
            xs, rates, width, yerr=np.array([low, high]), capsize=3, label=label,
            color=colours[label],
        )  # fmt: skip
    bars.set_xticks(range(count), [f"Task {r['task']}" for r in reports])
    bars.set_ylabel(f"success rate ({episodes} episodes, 95% CI)")
    bars.set_ylim(0, 1.05)
    bars.grid(axis="y", alpha=0.3)
    bars.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=len(labels))
    fig.text(0.5, 0.005, PROFILE_NOTE, ha="center", va="bottom", fontsize=7)
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


class MetricsError(UserError, ValueError):
    """A metrics CSV that is missing or not kix's format."""


def read_metrics(path: Path) -> dict[tuple[str, str], list[tuple[int, float]]]:
    """(stage, metric) -> [(frames, value), ...] from a run's CSV."""
    path = Path(path)
    if not path.is_file():
        error = MetricsError(f"{path}: no such metrics file (kix train writes <checkpoint>.csv)")
        error.exit_code = 2  # a bad path
        raise error
    series: dict[tuple[str, str], list[tuple[int, float]]] = defaultdict(list)
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        if reader.fieldnames != ["wall_s", "stage", "frames", "metric", "value"]:
            raise MetricsError(f"{path}: not a kix metrics CSV (columns {reader.fieldnames})")
        for row in reader:
            metric = current_name(row["metric"])  # older runs' names too
            series[(row["stage"], metric)].append((int(row["frames"]), float(row["value"])))
    if not series:
        raise MetricsError(f"{path}: no metrics recorded yet")
    return series


_META_PANELS: tuple[tuple[str, str], ...] = (
    ("charts/skill_success/", "skills in the task's episodes: success"),
    ("charts/interaction_failed/", "meta decisions: share that failed"),
    ("charts/failed_steps/", "low-level steps per failed decision"),
)


def plot_training_curves(csv_path: Path, path: Path) -> Path:
    """Learning curves like the paper's training figure: one panel per level.

    Panels: the meta level's return and success rate over frames (or BASE's), each
    skill's success rate during its pretraining, and, for the meta stage, each
    skill's success in the task's episodes, how often each interaction failed and
    how many low-level steps its failures cost.
    """
    series = read_metrics(csv_path)
    plt = _pyplot()
    skills = sorted({stage.split("/", 1)[1] for stage, _ in series if stage.startswith("skills/")})
    task_stage = "meta" if any(stage == "meta" for stage, _ in series) else "base"
    # One quantity per panel, so each has one y-axis: the task's returns, its success.
    panels = [("returns", task_stage), ("success", task_stage)]
    panels += [("skill", name) for name in skills]
    # Meta-stage panels, one line per skill or interaction: in-situ skill success,
    # the share of failed interactions, and the low-level steps a failure cost.
    in_episode = [
        (prefix, title)
        for prefix, title in _META_PANELS
        if any(stage == "meta" and m.startswith(prefix) for stage, m in series)
    ]
    panels += [("meta", prefix) for prefix, _ in in_episode]
    titles = dict(in_episode)
    columns = min(3, len(panels))
    rows = (len(panels) + columns - 1) // columns
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.2 * rows), squeeze=False)
    for ax, (kind, name) in zip(axes.flat, panels):
        if kind == "returns":
            for metric, label in (
                ("charts/meta_return", "meta return (interaction rewards included)"),
                ("charts/episodic_return", "environment return"),
            ):
                points = series.get((name, metric))
                if points:
                    ax.plot(*zip(*points), label=label)
            ax.set_title(f"{name} stage: return per episode", fontsize=9)
            ax.set_ylabel("return")
            ax.set_xlabel("frames (whole run)")
        elif kind == "success":
            points = series.get((name, "charts/success_rate"), [])
            if points:
                ax.plot(*zip(*points), label="success rate", color="tab:green")
            ax.set_title(f"{name} stage: episodes that reached the goal", fontsize=9)
            ax.set_ylabel("success rate")
            ax.set_ylim(0, 1.02)
            ax.set_xlabel("frames (whole run)")
        elif kind == "meta":
            for stage, metric in sorted(series):
                if stage == "meta" and metric.startswith(name):
                    ax.plot(*zip(*series[(stage, metric)]), label=metric[len(name) :])
            ax.set_title(titles[name], fontsize=9)
            ax.set_xlabel("frames (whole run)")
            if name.startswith("charts/failed_steps/"):
                ax.set_ylabel("steps")
            else:
                ax.set_ylabel("success rate" if "success" in name else "share failed")
                ax.set_ylim(0, 1.02)
        else:
            points = series.get((f"skills/{name}", "charts/success_rate"), [])
            if points:
                start = points[0][0]  # skills train one after another: frames of this skill
                ax.plot(
                    [f - start for f, _ in points],
                    [v for _, v in points],
                    color="tab:green",
                    label="success rate, last 200 scenes",
                )
            ax.set_title(f"skill {name}: success on its scenes", fontsize=9)
            ax.set_ylabel("success rate")
            ax.set_ylim(0, 1.02)
            ax.set_xlabel("pretraining frames")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
        ax.ticklabel_format(axis="x", style="sci", scilimits=(0, 3))
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle(Path(csv_path).stem)
    fig.tight_layout()
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)
