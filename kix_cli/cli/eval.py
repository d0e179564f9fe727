"""``kix eval``: evaluate checkpoints on a task or environment, as a table or JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated

import typer

from kix_cli.checkpoints import bundled_checkpoints, resolve_checkpoint
from kix_cli.cli.display import progress, stderr
from kix_cli.cli.errors import fail, fail_from
from kix_cli.cli.options import (
    Backend,
    BackendOption,
    RayAddressOption,
    check_backend,
    parse_tasks,
    task_env,
)
from kix_cli.envs.catalog import resolve_env, short_name
from kix_cli.learning.choices import EVAL_ENVS, META_POLICIES


def eval_command(
    ckpt: Annotated[
        list[Path] | None,
        typer.Option(
            "--ckpt",
            help="Checkpoint to evaluate (a path or a bundled name such as kix-r-task0), "
            "or 'planner' for the privileged planner (repeatable: one row each). "
            "Default: the bundled checkpoints trained on the task's environment, and the "
            "planner.",
        ),
    ] = None,
    task: Annotated[
        str | None,
        typer.Option(
            "--task",
            help="Task 0-3, or 'all' for each of them in turn (default: the checkpoint's env).",
        ),
    ] = None,
    env: Annotated[
        str | None, typer.Option("--env", help="Environment name or gym ID instead of --task.")
    ] = None,
    episodes: Annotated[int, typer.Option("--episodes", min=1, help="Episodes per agent.")] = 200,
    seed: Annotated[
        int, typer.Option("--seed", help="Episode i is reset with seed SEED + i.")
    ] = 1_000_000,
    envs: Annotated[
        int,
        typer.Option(
            "--envs",
            min=1,
            help="Environments in lockstep per worker (more amortise each batched "
            "forward pass; over thousands of episodes another value can round a "
            "near-tie the other way).",
        ),
    ] = EVAL_ENVS,
    workers: Annotated[
        int | None,
        typer.Option("--workers", min=1, help="Processes (default: all cores)."),
    ] = None,
    reference_obs: Annotated[
        bool,
        typer.Option("--reference-obs", help="Use minigrid's observations and Φ/Ψ (slow)."),
    ] = False,
    top_k: Annotated[
        int, typer.Option("--top-k", min=1, help="Returns kept in the top-k return profile.")
    ] = 100,
    plot: Annotated[
        Path | None, typer.Option("--plot", help="Draw the top-k return profiles to this PNG.")
    ] = None,
    deterministic: Annotated[
        bool,
        typer.Option(
            "--deterministic",
            help="Take the most likely object, interaction and action (greedy) instead of "
            "sampling them as in training.",
        ),
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON on stdout.")] = False,
    meta_policy: Annotated[
        str,
        typer.Option(
            "--meta-policy",
            help="trained: the checkpoint's meta-policy decides; uniform: every decision "
            "is drawn uniformly among the (object, interaction) pairs the agent's masks "
            "allow, with the same skills and settings (the control that shows what the "
            f"meta-policy learnt). One of: {', '.join(META_POLICIES)}.",
        ),
    ] = "trained",
    backend: BackendOption = Backend.local,
    ray_address: RayAddressOption = None,
) -> None:
    """Evaluate trained agents: success rate (95% Wilson interval), returns, steps.

    Progress (episodes done, success so far, time left) goes to stderr: a live bar on
    a terminal, else a plain line every $KIX_PROGRESS_INTERVAL seconds (default 30)."""
    from kix_cli.agent import AgentError
    from kix_cli.checkpoint import CheckpointError
    from kix_cli.evaluate import PLANNER, evaluate_checkpoint, evaluate_planner

    if task is not None and env is not None:
        raise fail("give --task or --env, not both", usage=True)
    if meta_policy not in META_POLICIES:
        known = ", ".join(META_POLICIES)
        raise fail(f"--meta-policy {meta_policy!r}: use one of {known}", usage=True)
    tasks = parse_tasks(task)
    targets: list[str | None] = [task_env(t) for t in tasks] if tasks else [env]
    if not ckpt and targets == [None]:
        raise fail("give --ckpt, or --task/--env to use the bundled checkpoints", True)

    import kix_cli.cli.guards as guards

    guards.check_seed(seed)
    guards.check_seed(seed + episodes - 1, "--seed + --episodes")
    check_backend(backend, ray_address)
    for target in targets:
        if target is not None:
            guards.check_minigrid(resolve_env(target)).close()
    if plot is not None:
        guards.check_output(plot, "--plot")  # before minutes of evaluation, not after
    console = stderr()
    guards.load_registry(console)  # warns about broken plugins; a conflict is one line
    import os

    cores = workers or os.cpu_count() or 1
    if backend is Backend.ray and any(str(p) == PLANNER for p in ckpt or [Path(PLANNER)]):
        console.print(
            "note: the planner plays its episodes in this process; --backend ray runs "
            "only the checkpoints",
            highlight=False,
            soft_wrap=True,
        )
    reports = []
    bars = progress(console, unit="episodes")
    with bars:
        for number, target in zip(tasks or [None], targets):
            paths = ckpt or [*bundled_checkpoints(str(target)), Path(PLANNER)]
            results = []
            for path in paths:
                if str(path) == PLANNER and target is None:
                    raise fail("the planner needs --task or --env", usage=True)
                if str(path) == PLANNER and meta_policy != "trained":
                    continue  # the planner has no meta-policy to replace
                where = f" on task {number}" if number is not None else ""
                on_episode = bars.episodes(f"{path.name}{where}", episodes)
                try:
                    if str(path) == PLANNER:
                        assert target is not None
                        results.append(evaluate_planner(target, episodes, seed, on_episode))
                    else:
                        results.append(
                            evaluate_checkpoint(
                                resolve_checkpoint(path),
                                target,
                                episodes,
                                seed,
                                envs,
                                reference_obs,
                                cores,
                                on_episode,
                                backend=backend.value,
                                ray_address=ray_address,
                                meta_policy=meta_policy,
                                deterministic=deterministic,
                            )
                        )
                except (CheckpointError, AgentError) as error:
                    raise fail_from(error) from None
            summaries = [r.summary(top_k) for r in results]
            reports.append({"task": number, "env": summaries[0]["env"], "agents": summaries})
    if plot is not None:
        from kix_cli.plots import plot_return_profiles, plot_task_comparison

        try:
            if len(reports) == 1:
                title = f"top-{min(top_k, episodes)} returns of {episodes} episodes on "
                title += short_name(reports[0]["env"])
                written = plot_return_profiles(reports[0]["agents"], plot, title)
            else:
                written = plot_task_comparison(reports, plot, episodes, top_k)
        except OSError as error:
            reason = error.strerror or type(error).__name__
            raise fail(f"--plot {plot}: cannot write it ({reason})") from None
        console.print(f"wrote {written}")
    if as_json:
        out = reports[0] if len(reports) == 1 else {"tasks": reports}
        print(json.dumps(out, indent=2, allow_nan=False, default=_nan))
        return
    for report in reports:
        _print_table(report, episodes, seed)


def _print_table(report: dict, episodes: int, seed: int) -> None:
    from rich.console import Console
    from rich.table import Table

    title = f"{episodes} episodes each, seeds {seed}..{seed + episodes - 1}"
    if report["task"] is not None:
        title = f"Task {report['task']}: {title}"
    table = Table(title=title)
    for column in (
        "checkpoint",
        "agent",
        "meta-policy",
        "env",
        "success",
        "95% CI",
        "mean return",
        "steps",
    ):
        left = column in ("checkpoint", "env")
        table.add_column(column, justify="left" if left else "right", overflow="fold")
    for s in report["agents"]:
        low, high = s["success_ci95"]
        table.add_row(
            Path(str(s["ckpt"])).name,
            s["agent"],
            s.get("meta_policy") or "-",
            short_name(s["env"]),
            f"{s['success_rate']:.1%}",
            f"{low:.1%}–{high:.1%}",
            f"{s['mean_return']:.3f}",
            f"{s['mean_steps']:.1f}",
        )
    Console().print(table)


def _nan(value: object) -> object:
    if isinstance(value, float) and math.isnan(value):
        return None
    raise TypeError(type(value).__name__)
