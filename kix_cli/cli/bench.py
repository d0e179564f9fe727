"""``kix bench``: environment and training throughput against raw minigrid, one run.

The rows with rollout workers and overlapped rollouts collect in Ray actors (Ray is
started once, before them); without the ray extra they say so instead of a number.
"""

from __future__ import annotations

import json
import statistics
from typing import Annotated, Any

import typer

from kix_cli.cli.display import stderr


def bench_command(
    seconds: Annotated[
        float, typer.Option("--seconds", min=1.0, help="Total measuring time, split evenly.")
    ] = 20.0,
    envs: Annotated[
        int,
        typer.Option("--envs", min=1, help="Environments of each training measurement."),
    ] = 16,
    rounds: Annotated[
        int,
        typer.Option(
            "--rounds",
            min=1,
            help="Run the whole bench this many times and report each row's median"
            " (and range) against raw minigrid around it; --seconds is per round.",
        ),
    ] = 1,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON on stdout.")] = False,
    only: Annotated[
        list[str] | None,
        typer.Option(
            "--only",
            metavar="ROW",
            help="Measure only this row (repeatable), --seconds each, between two"
            " measurements of raw minigrid: a workload (skill_pretraining, meta_1dlhb_wide,"
            " ...), base, eval or eval_workers.",
        ),
    ] = None,
) -> None:
    """Measure environment and training throughput against raw minigrid, in one run."""
    from kix_cli.bench import MEASUREMENTS, combine_rounds, run_bench
    from kix_cli.cli.display import progress

    if only:
        _bench_only(only, seconds, envs, rounds, as_json)
        return

    reports: list[dict[str, Any]] = []
    # Progress like every long command: a live bar on a terminal, plain lines otherwise.
    with progress(stderr(), unit="measurements") as bars:
        total = MEASUREMENTS * rounds
        about = f"about {seconds:.0f} s" + (f" x {rounds} rounds" if rounds > 1 else "")
        task = bars.add_task(f"kix bench, {about}", total=total)
        started = [False]

        def on_measure(name: str) -> None:
            round_name = f"round {len(reports) + 1}/{rounds}: " if rounds > 1 else ""
            bars.update(task, advance=1 if started[0] else 0, info=round_name + name)
            started[0] = True

        for _ in range(rounds):
            reports.append(run_bench(seconds, train_envs=envs, on_measure=on_measure))
        bars.update(task, completed=total, info="done")
    result = reports[0] if rounds == 1 else combine_rounds(reports)
    if as_json:
        print(json.dumps(result, indent=2))
    elif rounds == 1:
        _print_one(result, envs)
    else:
        _print_rounds(result, envs)


def _bench_only(names: list[str], seconds: float, envs: int, rounds: int, as_json: bool) -> None:
    """``kix bench --only``: the named rows, each ``seconds``, ``rounds`` times."""
    from rich.console import Console
    from rich.table import Table

    from kix_cli.bench import NAMED_ROWS, measure_rows
    from kix_cli.cli.display import progress
    from kix_cli.cli.errors import fail

    unknown = [name for name in names if name not in NAMED_ROWS]
    if unknown:
        raise fail(f"unknown bench row {unknown[0]!r} (known: {', '.join(NAMED_ROWS)})", usage=True)
    with progress(stderr(), unit="rows") as bars:
        total = len(names) * rounds
        task = bars.add_task(
            f"kix bench --only, {total} rows of about {seconds:.0f} s", total=total
        )
        started = [False]

        def on_measure(name: str) -> None:
            bars.update(task, advance=1 if started[0] else 0, info=name)
            started[0] = True

        result = measure_rows(names, seconds, envs, rounds, on_measure)
        bars.update(task, completed=total, info="done")
    if as_json:
        print(json.dumps(result, indent=2))
        return
    table = Table(title=f"kix bench on {result['env_id']}, {rounds} round(s) of the named rows")
    for column in ("row", "rate, median", "vs raw around it, median", "least - most"):
        table.add_column(column, justify="left" if column == "row" else "right")
    for name, row in result["rows"].items():
        if row["ratio_median"] is None:
            table.add_row(name, "needs the ray extra", "", "")
            continue
        spread = f"{row['ratio_min']:.2f}x - {row['ratio_max']:.2f}x"
        rate = statistics.median(row["rates"])
        table.add_row(name, f"{rate:,.0f}", f"{row['ratio_median']:.2f}x", spread)
    Console().print(table)


def _rows(result: dict[str, Any], envs: int) -> list[tuple[str, float | None, str | None]]:
    """The table's rows of one bench: (what was measured, its rate, its ratio key)."""
    from kix_cli.bench import WIDE, WIDE_META_EXP_SIZE

    raw = result["raw_minigrid_sps"]
    # Four times the environments, a quarter of the decisions each: updates as large.
    wide = f", --envs {WIDE * envs} --set meta_exp_size={WIDE_META_EXP_SIZE}"
    return [
        ("raw minigrid step (reference)", raw, None),
        ("kix env path: fast obs + cached Φ/Ψ", result["kix_env_sps"], "kix_env_vs_raw"),
        (
            "kix env path: fast obs + uncached Φ/Ψ",
            result["kix_env_uncached_sps"],
            "kix_env_uncached_vs_raw",
        ),
        (
            "minigrid obs + ObjectViewWrapper + Φ/Ψ",
            result["reference_env_sps"],
            "reference_env_vs_raw",
        ),
        *(
            (
                f"kix train --agent {agent}{flags}",
                result[key][agent],
                f"train_{agent}{suffix}_vs_raw",
            )
            for key, suffix, flags in (
                ("train_fps", "", " (frames/s)"),
                ("train_fps_two_workers", "_two_workers", " --rollout-workers 2 (+1 Ray actor)"),
                ("train_fps_overlap", "_overlap", " --overlap-rollouts (1 Ray actor)"),
                ("train_fps_two_threads", "_two_threads", " --threads 2"),
            )
            for agent in ("base", "kix-r")
        ),
        *(
            (
                f"meta stage, bundled skills: {label}{how}",
                result["workload_fps"][name + suffix],
                f"workload_{name}{suffix}_vs_raw",
            )
            for suffix, how in (
                ("", ""),
                ("_wide", wide),
                ("_wide_overlap", f"{wide}, --overlap-rollouts (1 Ray actor)"),
            )
            for name, label in (
                ("meta_1dlhb", "1dlhb"),
                ("meta_task0", "full, --meta-discount decision"),
            )
        ),
        (
            "skill pretraining (kix-r, first skill)",
            result["workload_fps"]["skill_pretraining"],
            "workload_skill_pretraining_vs_raw",
        ),
        (
            "skill pretraining (kix-r, first skill), --overlap-rollouts (1 Ray actor)",
            result["workload_fps"]["skill_pretraining_overlap"],
            "workload_skill_pretraining_overlap_vs_raw",
        ),
        (
            "kix eval --ckpt kix-r-task0 --task 0 --workers 1 (steps/s)",
            result["eval_sps"],
            "eval_kix-r_task0_vs_raw",
        ),
        (
            "kix eval --ckpt kix-r-task0 --task 0, a worker per core (steps/s)",
            result["eval_sps_workers"],
            "eval_kix-r_task0_workers_vs_raw",
        ),
    ]


def _print_one(result: dict[str, Any], envs: int) -> None:
    from rich.console import Console
    from rich.table import Table

    from kix_cli.bench import RAW_DRIFT_WARNING

    raw = result["raw_minigrid_sps"]
    table = Table(title=f"kix bench on {result['env_id']}, one process unless a row says")
    for column in ("path", "steps/s", "vs raw minigrid", "vs raw around it"):
        table.add_column(column, justify="left" if column == "path" else "right")
    around = result["ratios_around"]
    for name, sps, key in _rows(result, envs):
        if sps is None:  # a Ray row without the ray extra
            table.add_row(name, "needs the ray extra", "", "")
        else:
            beside = "" if key is None else f"{around[key]:.2f}x"
            table.add_row(name, f"{sps:,.0f}", f"{sps / raw:.2f}x", beside)
    Console().print(table)
    stderr().print(f"graph cache hit rate {result['graph_cache_hit_rate']:.0%}")
    end = result["raw_minigrid_sps_end"]
    drift = end / raw
    line = f"raw minigrid {raw:,.0f} steps/s at the start, {end:,.0f} at the end ({drift:.2f}x)"
    if abs(drift - 1) > RAW_DRIFT_WARNING:
        line += (
            ": the machine's speed moved during the run, and the ratios with it;"
            " compare rows measured side by side, or run again"
        )
    stderr().print(line)
    trace = result["raw_minigrid_trace"]
    stderr().print(
        f"raw minigrid between the rows: {min(trace):,.0f} to {max(trace):,.0f} steps/s;"
        " 'vs raw around it' divides each row by the raw rate just before and after it"
    )


def _print_rounds(result: dict[str, Any], envs: int) -> None:
    """Each row's median over the rounds, against raw minigrid around it, and its range."""
    from rich.console import Console
    from rich.table import Table

    reports = result["rounds"]
    count = result["round_count"]
    title = f"kix bench on {result['env_id']}, {count} rounds, one process unless a row says"
    table = Table(title=title)
    columns = ("path", "steps/s, median", "vs raw around it, median", "least - most")
    for column in columns:
        table.add_column(column, justify="left" if column == "path" else "right")
    median, least, most = (
        result["ratios_around_median"],
        result["ratios_around_min"],
        result["ratios_around_max"],
    )
    per_round = [_rows(report, envs) for report in reports]
    for rows in zip(*per_round):
        name, _, key = rows[0]
        rates = [sps for _, sps, _ in rows]
        if any(sps is None for sps in rates):  # a Ray row without the ray extra
            table.add_row(name, "needs the ray extra", "", "")
        elif key is None:  # raw minigrid itself
            table.add_row(name, f"{statistics.median(rates):,.0f}", "", "")
        else:
            spread = f"{least[key]:.2f}x - {most[key]:.2f}x"
            table.add_row(name, f"{statistics.median(rates):,.0f}", f"{median[key]:.2f}x", spread)
    Console().print(table)
    stderr().print(
        f"{count} rounds of about {result['seconds']:.0f} s; raw minigrid between the rows:"
        f" {result['raw_minigrid_min']:,.0f} to {result['raw_minigrid_max']:,.0f} steps/s;"
        " each round divides a row by the raw rate just before and after it"
    )
