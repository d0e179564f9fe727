"""``kix plan``: the privileged planner (full-state upper bound) on tasks or an env."""

from __future__ import annotations

import json
from typing import Annotated

import typer

from kix_cli.cli.display import progress as make_progress
from kix_cli.cli.errors import fail
from kix_cli.cli.options import parse_tasks
from kix_cli.envs.catalog import short_name


def _plan_summary(env_id: str, runs: list[dict]) -> dict:
    steps = [r["steps"] for r in runs]
    return {
        "env": env_id,
        "episodes": len(runs),
        "solved": sum(r["success"] for r in runs),
        "mean_steps": sum(steps) / len(steps),
        "max_steps": max(steps),
        "mean_return": sum(r["episode_return"] for r in runs) / len(runs),
    }


def plan_command(
    task: Annotated[str, typer.Option("--task", help="Task 0, 1, 2, 3 or all.")] = "all",
    env: Annotated[
        str | None,
        typer.Option("--env", help="Instead of --task: full, 1dlhb or a gymnasium ID."),
    ] = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Per env.")] = 5,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the first episode.")] = 0,
    details: Annotated[bool, typer.Option("--details", help="Also list every episode.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON on stdout.")] = False,
) -> None:
    """Run the privileged planner (full-state upper bound): steps and returns per env."""
    from kix_cli.cli.guards import check_minigrid, check_seed
    from kix_cli.envs.catalog import make_env, resolve_env, task_spec
    from kix_cli.envs.planner import PlannerError, run_planner_episode

    check_seed(seed)
    check_seed(seed + episodes - 1, "--seed + --episodes")
    targets = [resolve_env(env)] if env else [task_spec(t).id for t in parse_tasks(task)]
    for env_id in targets:
        check_minigrid(env_id).close()
    rows: list[dict] = []
    summary: list[dict] = []
    progress = make_progress()
    with progress:
        for env_id in targets:
            environment = make_env(env_id)
            bar = progress.add_task(env_id, total=episodes)
            runs = []
            for s in range(seed, seed + episodes):
                try:
                    ep = run_planner_episode(environment, s)
                except PlannerError as err:
                    raise fail(f"planner failed on {env_id} seed {s}: {err}") from err
                runs.append({"env": env_id, **ep.__dict__})
                progress.advance(bar)
            rows.extend(runs)
            summary.append(_plan_summary(env_id, runs))
    if as_json:
        print(json.dumps({"summary": summary, "episodes": rows}, indent=2))
        return
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"privileged planner, seeds {seed}..{seed + episodes - 1}")
    for column in ("env", "episodes", "solved", "mean steps", "max steps", "mean return"):
        table.add_column(column, justify="left" if column == "env" else "right")
    for r in summary:
        table.add_row(
            short_name(r["env"]),
            str(r["episodes"]),
            f"{r['solved']}/{r['episodes']}",
            f"{r['mean_steps']:.1f}",
            str(r["max_steps"]),
            f"{r['mean_return']:.4f}",
        )
    console.print(table)
    if details:
        episodes_table = Table(title="episodes")
        for column in ("env", "seed", "solved", "steps", "return", "interactions"):
            episodes_table.add_column(column)
        for r in rows:
            episodes_table.add_row(
                short_name(r["env"]),
                str(r["seed"]),
                "yes" if r["success"] else "no",
                str(r["steps"]),
                f"{r['episode_return']:.4f}",
                " ".join(r["interactions"]),
            )
        console.print(episodes_table)
