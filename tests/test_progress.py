"""Progress and metrics sinks: plain progress lines off a terminal (train, eval), the
evaluation's per-episode callback (results unchanged), and ``kix train --tensorboard``
(the CSV's rows as TensorBoard scalars, resume, the missing-package error)."""

from __future__ import annotations

import csv
import io
import json
import re
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest

from tests.conftest import TINY, kix_in_process, one_line

BUNDLED = Path(__file__).resolve().parent.parent / "kix_cli" / "checkpoints"


# ----------------------------------------------------------------- display
def plain_bars(interval: float, times: list[float], unit: str = "episodes"):
    from rich.console import Console

    from kix_cli.cli.display import ProgressBars

    out = io.StringIO()
    clock = iter(times)
    bars = ProgressBars(Console(file=out), unit, interval=interval, now=lambda: next(clock))
    return bars, out


def test_plain_lines_come_every_interval_and_when_a_bar_completes() -> None:
    # add at t=0; updates at 1, 5, 11, 12, 25 and the last one (complete) at 26
    bars, out = plain_bars(10.0, [0, 1, 5, 11, 12, 25, 26])
    assert not bars.live  # a StringIO is not a terminal
    with bars:
        task = bars.add_task("r.ckpt", total=6, info="success -")
        for _ in range(6):
            bars.advance(task)
    lines = out.getvalue().splitlines()
    assert len(lines) == 3, lines
    assert lines[0].startswith("r.ckpt: 3/6 episodes (50%) · 0:00:11 elapsed · 0:00:11 left")
    assert lines[1].startswith("r.ckpt: 5/6 episodes (83%) · 0:00:25 elapsed · 0:00:05 left")
    assert lines[2] == "r.ckpt: 6/6 episodes (100%) · 0:00:26 elapsed · success -"


def test_interval_zero_prints_at_every_update_with_success_so_far() -> None:
    bars, out = plain_bars(0.0, [0, 2, 4, 6])
    on_episode = bars.episodes("planner on task 1", 3)
    for success in (True, False, True):
        on_episode(SimpleNamespace(success=success))
    lines = out.getvalue().splitlines()
    assert (
        lines[0]
        == "planner on task 1: 0/3 episodes (0%) · 0:00:00 elapsed · -:--:-- left · success -"
    )
    assert lines[1].endswith("0:00:04 left · success 1/1 (100%)")
    assert lines[2].endswith("success 1/2 (50%)")
    assert lines[3].endswith("success 2/3 (67%)") and "left" not in lines[3]


def test_the_interval_comes_from_the_environment(monkeypatch) -> None:
    from kix_cli.cli.display import progress_interval
    from kix_cli.cli.errors import KixError

    monkeypatch.delenv("KIX_PROGRESS_INTERVAL", raising=False)
    assert progress_interval() == 30.0
    monkeypatch.setenv("KIX_PROGRESS_INTERVAL", "2.5")
    assert progress_interval() == 2.5
    for bad in ("soon", "-1", "nan"):
        monkeypatch.setenv("KIX_PROGRESS_INTERVAL", bad)
        with pytest.raises(KixError, match="KIX_PROGRESS_INTERVAL"):
            progress_interval()


# -------------------------------------------------------------- evaluation
def test_eval_off_a_terminal_prints_plain_progress_and_clean_json() -> None:
    result = kix_in_process(
        "eval", "--ckpt", str(BUNDLED / "base-1dlhb.ckpt"), "--ckpt", "planner", "--env", "1dlhb",
        "--episodes", "3", "--envs", "2", "--workers", "1", "--json",
        env={"KIX_PROGRESS_INTERVAL": "0"},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)  # progress stays on stderr
    assert [a["episodes"] for a in report["agents"]] == [3, 3]
    lines = result.stderr.splitlines()
    assert "\x1b" not in result.stderr  # no live bar's control codes
    for name in ("base-1dlhb.ckpt", "planner"):
        mine = [line for line in lines if line.startswith(f"{name}: ")]
        assert [line.split(": ")[1].split(" ")[0] for line in mine] == ["0/3", "1/3", "2/3", "3/3"]
        assert re.search(r"success \d/3 \(\d+%\)$", mine[-1]), mine
    planner = report["agents"][1]
    last = [line for line in lines if line.startswith("planner: 3/3")][0]
    assert last.endswith(f"success {round(planner['success_rate'] * 3)}/3 (100%)")


def test_evaluation_with_the_callback_equals_evaluation_without() -> None:
    from kix_cli.evaluate import evaluate_checkpoint, evaluate_planner

    def check(plain, watched, seen) -> None:
        assert watched.summary() == plain.summary()
        assert watched.seeds == plain.seeds and watched.returns == plain.returns
        assert watched.lengths == plain.lengths and watched.successes == plain.successes
        by_seed = {e.seed: e for e in seen}
        assert sorted(by_seed) == plain.seeds and len(seen) == len(plain.seeds)
        assert [by_seed[s].success for s in plain.seeds] == plain.successes
        assert [by_seed[s].episode_return for s in plain.seeds] == plain.returns
        assert [by_seed[s].length for s in plain.seeds] == plain.lengths

    # From worker processes too: tests/test_eval.py::test_parallel_evaluation_equals_serial.
    kix_r = BUNDLED / "kix-r-1dlhb.ckpt"
    plain = evaluate_checkpoint(kix_r, episodes=4, seed=40, envs=3, workers=1)
    seen: list = []
    watched = evaluate_checkpoint(
        kix_r, episodes=4, seed=40, envs=2, workers=1, on_episode=seen.append
    )
    check(plain, watched, seen)
    base = BUNDLED / "base-1dlhb.ckpt"
    seen = []
    watched = evaluate_checkpoint(base, episodes=3, seed=5, envs=2, on_episode=seen.append)
    check(evaluate_checkpoint(base, episodes=3, seed=5, envs=2), watched, seen)
    seen = []
    watched = evaluate_planner("1dlhb", 2, 9, on_episode=seen.append)
    check(evaluate_planner("1dlhb", 2, 9), watched, seen)


# ------------------------------------------------------------- tensorboard
def csv_rows(path: Path) -> dict[tuple[str, str], list[tuple[int, float, float]]]:
    """{(stage, metric): [(frames, value, wall_s)]} of a metrics CSV."""
    out: dict[tuple[str, str], list[tuple[int, float, float]]] = {}
    with path.open() as handle:
        for row in csv.DictReader(handle):
            key = (row["stage"], row["metric"])
            out.setdefault(key, []).append(
                (int(row["frames"]), float(row["value"]), float(row["wall_s"]))
            )
    return out


def events(directory: Path) -> dict[str, list]:
    """{tag: [ScalarEvent]} of the TensorBoard run in ``directory`` (purges applied)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(directory), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: accumulator.Scalars(tag) for tag in accumulator.Tags()["scalars"]}


def assert_same(tensorboard: Path, csv_path: Path, stage: str) -> dict:
    rows = {metric: values for (s, metric), values in csv_rows(csv_path).items() if s == stage}
    scalars = events(tensorboard / stage)
    assert set(scalars) == set(rows) and "charts/SPS" in rows and "losses/value_loss" in rows
    for metric, values in rows.items():
        got = [(e.step, e.value) for e in scalars[metric]]
        assert [step for step, _ in got] == [frames for frames, _, _ in values], metric
        for (_, value), (_, expected, _) in zip(got, values):
            assert value == pytest.approx(expected, rel=1e-6, abs=1e-30), metric
    return {"rows": rows, "scalars": scalars}


def test_tensorboard_events_hold_the_csv_rows_and_continue_on_resume(tmp_path) -> None:
    out, board = tmp_path / "b.ckpt", tmp_path / "tb"
    args = ("train", "--agent", "base", "--env", "1dlhb", "--tensorboard", str(board), *TINY)
    quick = {"KIX_PROGRESS_INTERVAL": "0"}
    first = kix_in_process(*args, "--frames", "256", "--out", str(out), "--json", env=quick)
    assert first.returncode == 0, first.stderr
    json.loads(first.stdout)
    assert re.search(
        r"^base: 256/256 frames \(100%\) · \S+ elapsed · [\d,]+ fps", first.stderr, re.M
    )
    seen = assert_same(board, out.with_suffix(".csv"), "base")
    # The events' wall times are the rows' wall_s from one origin.
    fps_rows, fps_events = seen["rows"]["charts/SPS"], seen["scalars"]["charts/SPS"]
    origin = fps_events[0].wall_time - fps_rows[0][2]
    assert all(abs(e.wall_time - origin - r[2]) < 1e-3 for e, r in zip(fps_events, fps_rows))

    resumed = kix_in_process(*args, "--frames", "512", "--resume", str(out), env=quick)
    assert resumed.returncode == 0, resumed.stderr
    seen = assert_same(board, out.with_suffix(".csv"), "base")
    steps = [e.step for e in seen["scalars"]["charts/SPS"]]
    assert steps == sorted(set(steps)) and steps[-1] >= 512 and steps[0] <= 256
    assert len(list((board / "base").glob("events.out.tfevents.*"))) == 2


def test_a_resumed_run_hides_the_events_past_its_checkpoint(tmp_path) -> None:
    from kix_cli.training.metrics import MetricsFile

    board, first_csv = tmp_path / "tb", tmp_path / "a.csv"
    crashed = MetricsFile(first_csv)
    crashed.add_tensorboard(board)
    for frames in (100, 200, 300):  # saved at 200, then killed
        crashed.log(frames / 100, "meta", frames, {"charts/fps": frames, "losses/x": float("nan")})
    crashed.close()
    resumed = MetricsFile(tmp_path / "b.csv")
    resumed.carry(first_csv, 200)
    resumed.add_tensorboard(board)
    for frames in (300, 400):
        resumed.log(frames / 100, "meta", frames, {"charts/fps": frames + 1})
    resumed.close()
    assert [(e.step, e.value) for e in events(board / "meta")["charts/fps"]] == [
        (100, 100.0), (200, 200.0), (300, 301.0), (400, 401.0)
    ]  # fmt: skip
    assert set(events(board / "meta")) == {"charts/fps"}  # NaN is left out, as in the CSV
    assert [row[:2] for row in csv_rows(tmp_path / "b.csv")[("meta", "charts/fps")]] == [
        (100, 100.0), (200, 200.0), (300, 301.0), (400, 401.0)
    ]  # fmt: skip
    fresh = MetricsFile(tmp_path / "c.csv")  # a new run in the same directory starts afresh
    fresh.add_tensorboard(board)
    fresh.log(0.5, "meta", 50, {"charts/fps": 7.0})
    fresh.close()
    assert [(e.step, e.value) for e in events(board / "meta")["charts/fps"]] == [(50, 7.0)]


def test_tensorboard_without_the_package_is_one_line_and_writes_nothing(
    tmp_path, monkeypatch
) -> None:
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # import tensorboard fails
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)
    out, board = tmp_path / "b.ckpt", tmp_path / "tb"
    result = kix_in_process("train", "--agent", "base", "--frames", "256", "--out", str(out),
                            "--tensorboard", str(board), *TINY)  # fmt: skip
    assert result.returncode != 0
    line = one_line(result)
    assert 'pip install -e ".[tensorboard]"' in line and "--tensorboard" in line
    assert result.stdout == ""
    assert not out.exists() and not out.with_suffix(".csv").exists() and not board.exists()
