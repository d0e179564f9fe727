"""One bench at the smallest budget, through ``kix bench --json``: every measurement is
present and positive (no speed asserts) and the JSON is what ``run_bench`` returned;
the Ray rows without the ray extra."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest

import kix_cli.bench as bench
from kix_cli.bench import ENV_ID, MEASUREMENTS, measure_sps, run_bench
from tests.conftest import kix_in_process


@pytest.fixture(scope="module")
def bench_run() -> tuple[dict[str, Any], list[str], Any]:
    """(what run_bench returned, the measurements it announced, kix bench --json's
    result): a bench costs a minute of training runs at any budget (each
    measurement runs at least one update), so both tests read one."""
    returned: list[dict[str, Any]] = []
    started: list[str] = []

    def recorded(seconds: float, train_envs: int, on_measure) -> dict[str, Any]:
        def both(name: str) -> None:
            started.append(name)
            on_measure(name)

        returned.append(run_bench(seconds, train_envs=train_envs, on_measure=both))
        return returned[-1]

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(bench, "run_bench", recorded)
        shown = kix_in_process("bench", "--seconds", "1", "--envs", "2", "--json")
    assert shown.returncode == 0, shown.stderr
    (result,) = returned
    return result, started, shown


@pytest.mark.slow  # the bench: a minute of training runs
def test_run_bench_reports_every_measurement(bench_run):
    result, started, _ = bench_run
    # kix bench's progress: one call as each measurement starts, each with its own name
    assert len(started) == MEASUREMENTS == len(set(started))
    assert result["env_id"] == ENV_ID
    for key in (
        "raw_minigrid_sps",
        "raw_minigrid_sps_end",
        "raw_minigrid_sps_before_eval",
        "kix_env_sps",
        "kix_env_uncached_sps",
        "reference_env_sps",
    ):
        assert math.isfinite(result[key]) and result[key] > 0, key
    assert 0 <= result["graph_cache_hit_rate"] <= 1
    ratios = result["ratios"]
    assert set(ratios) == {
        "kix_env_vs_raw",
        "kix_env_uncached_vs_raw",
        "reference_env_vs_raw",
        "train_base_vs_raw",
        "train_kix-r_vs_raw",
        "train_base_two_workers_vs_raw",
        "train_kix-r_two_workers_vs_raw",
        "train_base_overlap_vs_raw",
        "train_kix-r_overlap_vs_raw",
        "train_base_two_threads_vs_raw",
        "train_kix-r_two_threads_vs_raw",
        *(f"workload_{name}_vs_raw" for name in bench.WORKLOADS),
        "workload_base_vs_raw",
        "eval_kix-r_task0_vs_raw",
        "eval_kix-r_task0_workers_vs_raw",
        "raw_minigrid_end_vs_start",
    }
    assert ratios["raw_minigrid_end_vs_start"] == pytest.approx(
        result["raw_minigrid_sps_end"] / result["raw_minigrid_sps"]
    )
    assert result["eval_sps"] > 0 and result["eval_sps_workers"] > 0
    # raw minigrid at the start and after each row: 3 env paths, 8 training rows, the
    # workloads but BASE (the BASE training row), the two evaluations
    trace = result["raw_minigrid_trace"]
    assert len(trace) == 1 + 3 + 8 + len(bench.WORKLOADS) + 2
    assert all(math.isfinite(rate) and rate > 0 for rate in trace)
    assert trace[0] == result["raw_minigrid_sps"] and trace[-1] == result["raw_minigrid_sps_end"]
    assert trace[-3] == result["raw_minigrid_sps_before_eval"]
    around = result["ratios_around"]
    assert set(around) == set(ratios) - {"raw_minigrid_end_vs_start"}
    assert around["kix_env_vs_raw"] == pytest.approx(
        result["kix_env_sps"] / (trace[0] + trace[1]) * 2
    )
    assert around["eval_kix-r_task0_vs_raw"] == pytest.approx(
        result["eval_sps"] / (trace[-3] + trace[-2]) * 2
    )
    assert around["eval_kix-r_task0_workers_vs_raw"] == pytest.approx(
        result["eval_sps_workers"] / (trace[-2] + trace[-1]) * 2
    )
    assert around["workload_base_vs_raw"] == around["train_base_vs_raw"]
    assert all(ratio > 0 for ratio in around.values())
    workloads = result["workload_fps"]
    assert set(workloads) == {
        "meta_1dlhb",
        "meta_task0",
        "skill_pretraining",
        "meta_1dlhb_wide",
        "meta_task0_wide",
        "meta_1dlhb_wide_overlap",
        "meta_task0_wide_overlap",
        "skill_pretraining_overlap",
        "base",
    }
    assert all(fps > 0 for fps in workloads.values())
    # BASE is one measurement under two names.
    assert workloads["base"] == result["train_fps"]["base"]
    # The two-worker and overlapped rows ran on Ray actors (the ray extra is installed).
    for key in ("train_fps", "train_fps_two_workers", "train_fps_overlap", "train_fps_two_threads"):
        assert set(result[key]) == {"base", "kix-r"}
        assert all(fps > 0 for fps in result[key].values())
    assert math.isclose(
        ratios["kix_env_vs_raw"], result["kix_env_sps"] / result["raw_minigrid_sps"]
    )


@pytest.mark.slow  # the same bench as the test above
def test_bench_json_has_the_measurements_and_their_ratios(bench_run):
    result, _, shown = bench_run
    report = json.loads(shown.stdout)
    assert report == result  # the JSON is run_bench's report, every value as measured
    assert report["raw_minigrid_sps"] > 0 and report["kix_env_sps"] > 0
    assert report["ratios"]["kix_env_vs_raw"] == pytest.approx(
        report["kix_env_sps"] / report["raw_minigrid_sps"], rel=1e-6
    )
    assert report["train_fps"]["base"] > 0 and report["train_fps"]["kix-r"] > 0
    assert report["ratios"]["train_kix-r_vs_raw"] == pytest.approx(
        report["train_fps"]["kix-r"] / report["raw_minigrid_sps"], rel=1e-6
    )


def test_measure_sps_applies_the_callback_to_every_observation():
    from kix_cli.bench import _make_raw

    seen = []
    sps = measure_sps(_make_raw(), 0.05, seen.append)
    assert sps > 0 and len(seen) > 64  # the first reset plus at least one batch of steps
    assert all("image" in obs for obs in seen)


def test_run_bench_rejects_a_non_positive_budget():
    with pytest.raises(ValueError):
        run_bench(0)


def test_a_timed_pretraining_stops_without_evaluating_or_moving_on(tmp_path):
    """A time limit ends pretraining inside the loop: the skill is not evaluated (200
    scene episodes), and neither the next skill nor the meta stage starts."""
    from kix_cli.learning.config import make_config
    from kix_cli.training import TrainingRun

    config = make_config(
        agent="kix-r", stage="all", envs=2, pretrain_frames=10**9, pretrain_target=2.0
    )
    run = TrainingRun(config, tmp_path / "t.ckpt", save_every_s=float("inf"), time_limit_s=0.1)
    run.run()
    trained = run.counters.stage_frames["skills"]
    assert len(trained) == 1 and next(iter(trained.values())) > 0
    assert run.counters.skill_success == {}
    assert run.counters.stage_frames["meta"] == 0


def _table_result() -> dict[str, Any]:
    """A bench's report without the ray extra, for the table's tests."""
    result: dict[str, Any] = {
        "env_id": ENV_ID,
        "seconds": 1.0,
        "raw_minigrid_sps": 100.0,
        "raw_minigrid_sps_end": 80.0,
        "raw_minigrid_sps_before_eval": 120.0,
        "kix_env_sps": 50.0,
        "kix_env_uncached_sps": 40.0,
        "reference_env_sps": 10.0,
        "graph_cache_hit_rate": 0.5,
        "train_fps": {"base": 80.0, "kix-r": 60.0},
        "train_fps_two_workers": {"base": None, "kix-r": None},
        "train_fps_overlap": {"base": None, "kix-r": None},
        "train_fps_two_threads": {"base": 70.0, "kix-r": 50.0},
        "workload_fps": {
            "meta_1dlhb": 1.0,
            "meta_task0": 1.0,
            "skill_pretraining": 1.0,
            "meta_1dlhb_wide": 2.0,
            "meta_task0_wide": 2.0,
            "meta_1dlhb_wide_overlap": None,
            "meta_task0_wide_overlap": None,
            "skill_pretraining_overlap": None,
        },
        "eval_sps": 20.0,
        "eval_sps_workers": 38.0,
        "raw_minigrid_trace": [100.0, 90.0, 120.0, 60.0, 80.0],
    }
    result["ratios_around"] = {
        "kix_env_vs_raw": 0.5,
        "kix_env_uncached_vs_raw": 0.4,
        "reference_env_vs_raw": 0.1,
        "train_base_vs_raw": 0.8,
        "train_kix-r_vs_raw": 0.6,
        "train_base_two_workers_vs_raw": None,
        "train_kix-r_two_workers_vs_raw": None,
        "train_base_overlap_vs_raw": None,
        "train_kix-r_overlap_vs_raw": None,
        "train_base_two_threads_vs_raw": 0.7,
        "train_kix-r_two_threads_vs_raw": 0.5,
        **{f"workload_{name}_vs_raw": 0.01 for name in bench.WORKLOADS},
        "workload_base_vs_raw": 0.8,
        "eval_kix-r_task0_vs_raw": 0.25,
        "eval_kix-r_task0_workers_vs_raw": 0.45,
    }
    return result


def test_without_ray_the_actor_rows_are_not_measured(monkeypatch):
    """The two Ray rows need the ray extra: without it they are None in the JSON and
    say so in the table, and everything else is measured as usual."""
    import sys

    from typer.testing import CliRunner

    from kix_cli.cli import build_app

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    assert bench._start_ray() is None
    result = _table_result()

    def fake_bench(seconds, train_envs, on_measure):
        for number in range(bench.MEASUREMENTS):
            on_measure(f"measurement {number}")
        return result

    monkeypatch.setattr(bench, "run_bench", fake_bench)
    shown = CliRunner().invoke(
        build_app(),
        ["bench", "--seconds", "1"],
        env={"COLUMNS": "200", "KIX_PROGRESS_INTERVAL": "0"},
    )
    assert shown.exit_code == 0, shown.output
    # off a terminal the progress is plain lines on stderr, ending at every measurement
    assert f"{bench.MEASUREMENTS}/{bench.MEASUREMENTS} measurements" in shown.stderr
    # raw minigrid fell by a fifth between the start and the end: said, with a warning
    assert "raw minigrid 100 steps/s at the start, 80 at the end (0.80x)" in shown.stderr
    assert "the machine's speed moved during the run" in shown.stderr
    rows = [line for line in shown.stdout.splitlines() if "Ray actor" in line]
    assert len(rows) == 7 and all("needs the ray extra" in row for row in rows)
    wide = [line for line in shown.stdout.splitlines() if "--envs 64 --set meta_exp_size=2" in line]
    assert len(wide) == 4 and sum("0.02x" in line for line in wide) == 2
    evaluation = [line for line in shown.stdout.splitlines() if "kix eval" in line]
    assert len(evaluation) == 2 and "0.20x" in evaluation[0] and "0.38x" in evaluation[1]
    # and beside it, against raw minigrid measured around each row
    assert "0.25x" in evaluation[0] and "0.45x" in evaluation[1]
    assert "raw minigrid between the rows: 60 to 120 steps/s" in shown.stderr


def _scaled(result: dict[str, Any], by: float, trace: list[float]) -> dict[str, Any]:
    """``result`` with every rate and every ratio around a row times ``by``."""
    scaled = json.loads(json.dumps(result))
    for key in ("kix_env_sps", "kix_env_uncached_sps", "reference_env_sps", "eval_sps"):
        scaled[key] *= by
    scaled["ratios_around"] = {
        key: None if v is None else v * by for key, v in result["ratios_around"].items()
    }
    scaled["raw_minigrid_trace"] = trace
    return scaled


def test_combine_rounds_takes_each_rows_median_and_range():
    reports = [
        _scaled(_table_result(), by, trace)
        for by, trace in ((1.0, [100.0, 90.0]), (3.0, [70.0, 130.0]), (2.0, [95.0]))
    ]
    reports[1]["ratios_around"]["kix_env_vs_raw"] = None  # one round did not measure it
    combined = bench.combine_rounds(reports)
    assert combined["round_count"] == 3 and combined["rounds"] == reports
    assert combined["ratios_around_median"]["eval_kix-r_task0_vs_raw"] == pytest.approx(0.5)
    assert combined["ratios_around_min"]["eval_kix-r_task0_vs_raw"] == pytest.approx(0.25)
    assert combined["ratios_around_max"]["eval_kix-r_task0_vs_raw"] == pytest.approx(0.75)
    for spread in ("median", "min", "max"):
        assert combined[f"ratios_around_{spread}"]["kix_env_vs_raw"] is None
        assert combined[f"ratios_around_{spread}"]["train_base_overlap_vs_raw"] is None
    assert (combined["raw_minigrid_min"], combined["raw_minigrid_max"]) == (70.0, 130.0)
    with pytest.raises(ValueError, match="at least one round"):
        bench.combine_rounds([])


def test_bench_rounds_show_each_rows_median_and_range(monkeypatch):
    """``kix bench --rounds 3`` runs three benches and shows each row's median ratio
    around it and the least and most of the rounds; ``--json`` prints them combined."""
    import sys

    from typer.testing import CliRunner

    from kix_cli.cli import build_app

    monkeypatch.setitem(sys.modules, "ray", None)
    reports = [
        _scaled(_table_result(), by, [100.0 * by, 90.0]) for by in (1.0, 3.0, 2.0, 1.0, 3.0, 2.0)
    ]
    calls: list[float] = []

    def fake_bench(seconds, train_envs, on_measure):
        for number in range(bench.MEASUREMENTS):
            on_measure(f"measurement {number}")
        calls.append(seconds)
        return reports[len(calls) - 1]

    monkeypatch.setattr(bench, "run_bench", fake_bench)
    env = {"COLUMNS": "220", "KIX_PROGRESS_INTERVAL": "0"}
    shown = CliRunner().invoke(build_app(), ["bench", "--seconds", "5", "--rounds", "3"], env=env)
    assert shown.exit_code == 0, shown.output
    assert calls == [5.0, 5.0, 5.0]  # --seconds is each round's
    total = 3 * bench.MEASUREMENTS
    assert f"{total}/{total} measurements" in shown.stderr
    assert "round 3/3: measurement 0" in shown.stderr
    (evaluation, _) = [line for line in shown.stdout.splitlines() if "kix eval" in line]
    # rates 20, 60, 40 and ratios 0.25, 0.75, 0.5: the medians, and the range
    assert "40" in evaluation and "0.50x" in evaluation and "0.25x - 0.75x" in evaluation
    rows = [line for line in shown.stdout.splitlines() if "Ray actor" in line]
    assert len(rows) == 7 and all("needs the ray extra" in row for row in rows)
    assert "raw minigrid between the rows: 90 to 300 steps/s" in shown.stderr
    shown = CliRunner().invoke(
        build_app(), ["bench", "--seconds", "5", "--rounds", "3", "--json"], env=env
    )
    assert shown.exit_code == 0, shown.output
    assert json.loads(shown.stdout) == bench.combine_rounds(reports[3:])


def test_the_evaluation_row_plays_the_bundled_agent():
    from kix_cli.bench import eval_sps

    assert eval_sps(0.0, envs=2) > 0  # at least one step, even past the budget


def test_the_evaluation_row_with_workers_adds_their_rates():
    """Two spawned workers, each on its own seeds, timed together after loading."""
    from kix_cli.bench import eval_sps_workers

    assert eval_sps_workers(0.0, workers=2, envs=2) > 0


def test_a_failing_evaluation_worker_ends_the_measurement():
    """Worker 0 cannot reset its first episode (a negative seed): the other one stops
    waiting for it at the barrier, and the row fails instead of hanging."""
    from kix_cli.bench import EVAL_WORKER_SEEDS, eval_sps_workers

    with pytest.raises(RuntimeError, match="evaluation worker"):
        eval_sps_workers(0.0, workers=2, envs=1, seed=-EVAL_WORKER_SEEDS)


def test_the_wide_workloads_gather_as_many_decisions_per_update(monkeypatch):
    """A wide row runs WIDE times the environments with as many decisions an update
    as the row it widens (the declared preset's, which every bench row trains with)."""
    from kix_cli.learning.config import make_config

    calls: list[dict[str, Any]] = []
    monkeypatch.setattr(bench, "train_fps", lambda **kwargs: calls.append(kwargs) or 1.0)
    for name in ("meta_1dlhb", "meta_1dlhb_wide", "meta_task0_wide_overlap"):
        bench.workload_fps(name, 1.0, envs=16)
    plain, wide, overlapped = calls
    per_env = make_config("declared", agent="kix-r").meta_exp_size
    assert plain["envs"] == 16 and "meta_exp_size" not in plain
    assert wide["envs"] == 16 * bench.WIDE and not wide.get("overlap")
    assert wide["envs"] * wide["meta_exp_size"] == 16 * per_env
    assert overlapped["overlap"] and overlapped["env"] == "full"
    assert overlapped["envs"] * overlapped["meta_exp_size"] == 16 * per_env


def test_only_the_named_rows_each_between_two_raw_measurements(monkeypatch):
    """``kix bench --only``: each named row in turn, every round, with raw minigrid
    measured before the first and after every row; each ratio divides by the mean of
    the two around it; an overlapped row without the ray extra reports None."""
    calls: list[tuple[str, float]] = []
    raw_rates = iter([100.0, 300.0, 200.0, 100.0, 100.0])

    def raw(seconds: float) -> float:
        calls.append(("raw", seconds))
        return next(raw_rates)

    def workload(name: str, seconds: float, envs: int) -> float:
        calls.append((name, seconds))
        return 200.0

    monkeypatch.setattr(bench, "raw_minigrid_sps", raw)
    monkeypatch.setattr(bench, "workload_fps", workload)
    monkeypatch.setattr(bench, "eval_sps", lambda seconds: calls.append(("eval", seconds)) or 50.0)
    monkeypatch.setattr(bench, "_start_ray", lambda: None)
    announced: list[str] = []
    names = ["skill_pretraining", "eval"]
    result = bench.measure_rows(names, 4.0, rounds=2, on_measure=announced.append)
    assert [name for name, _ in calls] == [
        "raw", "skill_pretraining", "raw", "eval", "raw", "skill_pretraining", "raw",
        "eval", "raw",
    ]  # fmt: skip
    assert all(seconds == 2.0 for name, seconds in calls if name == "raw")
    assert announced == [
        "round 1/2: skill_pretraining", "round 1/2: eval",
        "round 2/2: skill_pretraining", "round 2/2: eval",
    ]  # fmt: skip
    pretraining, evaluation = result["rows"]["skill_pretraining"], result["rows"]["eval"]
    assert pretraining["raw_around"] == [200.0, 150.0]
    assert pretraining["ratios"] == [1.0, pytest.approx(200 / 150)]
    assert evaluation["ratios"] == [0.2, 0.5]
    assert (evaluation["ratio_median"], evaluation["ratio_min"]) == (0.35, 0.2)
    assert evaluation["ratio_max"] == 0.5
    raw_rates = iter([100.0, 100.0])
    overlapped = bench.measure_rows(["skill_pretraining_overlap"], 1.0)
    assert overlapped["rows"]["skill_pretraining_overlap"]["ratio_median"] is None
    with pytest.raises(ValueError, match="unknown bench row 'nope'"):
        bench.measure_rows(["nope"], 1.0)


def test_bench_only_refuses_an_unknown_row_and_prints_the_named_ones(monkeypatch):
    from typer.testing import CliRunner

    from kix_cli.cli import build_app

    refused = kix_in_process("bench", "--only", "nope")
    assert refused.returncode == 2
    (line,) = refused.stderr.strip().splitlines()  # one line, no traceback
    assert "unknown bench row 'nope'" in line and "skill_pretraining" in line
    result = {
        "env_id": ENV_ID,
        "seconds": 3.0,
        "round_count": 1,
        "rows": {
            "base": {
                "rates": [1500.0],
                "raw_around": [1000.0],
                "ratios": [1.5],
                "ratio_median": 1.5,
                "ratio_min": 1.5,
                "ratio_max": 1.5,
            }
        },
    }
    asked: list[tuple[Any, ...]] = []

    def fake(names, seconds, train_envs, rounds, on_measure):
        asked.append((list(names), seconds, train_envs, rounds))
        on_measure("round 1/1: base")
        return result

    monkeypatch.setattr(bench, "measure_rows", fake)
    env = {"COLUMNS": "200", "KIX_PROGRESS_INTERVAL": "0"}
    shown = CliRunner().invoke(build_app(), ["bench", "--only", "base", "--seconds", "3"], env=env)
    assert shown.exit_code == 0, shown.output
    assert asked == [(["base"], 3.0, 16, 1)]
    (row,) = [line for line in shown.stdout.splitlines() if "base" in line and "1,500" in line]
    assert "1.50x" in row
    shown = CliRunner().invoke(build_app(), ["bench", "--only", "base", "--json"], env=env)
    assert json.loads(shown.stdout) == result
