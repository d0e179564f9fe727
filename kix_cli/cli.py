"""The ``kix`` command line.

The app is built by :func:`build_app`; nothing heavy (torch, minigrid) is imported
until a command runs, so ``kix --help`` stays fast. Errors a user can cause end with
one line on stderr and a non-zero exit code; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import json
import sys
from typing import Annotated

import typer

from kix_cli.envs.catalog import short_name as _short_name
from kix_cli.errors import EXIT_USAGE, KixError


def _stderr():
    from rich.console import Console

    return Console(stderr=True)


def _parse_tasks(task: str) -> list[int]:
    if task.strip().lower() == "all":
        return [0, 1, 2, 3]
    try:
        value = int(task)
    except ValueError:
        raise KixError(f"--task must be 0, 1, 2, 3 or all, got {task!r}", EXIT_USAGE) from None
    if value not in (0, 1, 2, 3):
        raise KixError(f"--task must be 0, 1, 2, 3 or all, got {value}", EXIT_USAGE)
    return [value]


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    return Progress(
        "[progress.description]{task.description}",
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=_stderr(),
        transient=True,
    )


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


def build_app() -> typer.Typer:
    app = typer.Typer(
        name="kix",
        help="KIX: knowledge-centric metacognitive agents for MiniGrid ObstructedMaze.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
    )

    @app.callback()
    def main_options(
        debug: Annotated[
            bool, typer.Option("--debug", help="Show full tracebacks on errors.")
        ] = False,
    ) -> None:
        _State.debug = debug

    @app.command()
    def envs(
        as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
    ) -> None:
        """List the environments: tasks 0-3 and the transfer env."""
        from kix_cli.envs.catalog import ENVS

        if as_json:
            print(json.dumps([spec.as_dict() for spec in ENVS], indent=2))
            return
        from rich.console import Console
        from rich.table import Table

        table = Table(title="kix environments")
        for column in ("name", "task", "gymnasium id", "description"):
            table.add_column(column)
        for spec in ENVS:
            task = "-" if spec.task is None else str(spec.task)
            table.add_row(spec.name, task, spec.id, spec.description)
        Console().print(table)

    @app.command()
    def plan(
        task: Annotated[str, typer.Option("--task", help="Task 0, 1, 2, 3 or all.")] = "all",
        env: Annotated[
            str | None,
            typer.Option("--env", help="Instead of --task: full, 1dlhb or a gymnasium ID."),
        ] = None,
        episodes: Annotated[int, typer.Option("--episodes", min=1, help="Per env.")] = 5,
        seed: Annotated[int, typer.Option("--seed", help="Seed of the first episode.")] = 0,
        details: Annotated[
            bool, typer.Option("--details", help="Also list every episode.")
        ] = False,
        as_json: Annotated[bool, typer.Option("--json", help="Print JSON on stdout.")] = False,
    ) -> None:
        """Run the privileged planner (full-state upper bound): steps and returns per env."""
        from kix_cli.envs.catalog import make_env, resolve_env, task_spec
        from kix_cli.envs.planner import PlannerError, run_planner_episode

        targets = [resolve_env(env)] if env else [task_spec(t).id for t in _parse_tasks(task)]
        rows: list[dict] = []
        summary: list[dict] = []
        progress = _progress()
        with progress:
            for env_id in targets:
                environment = make_env(env_id)
                bar = progress.add_task(env_id, total=episodes)
                runs = []
                for s in range(seed, seed + episodes):
                    try:
                        ep = run_planner_episode(environment, s)
                    except PlannerError as err:
                        raise KixError(f"planner failed on {env_id} seed {s}: {err}") from err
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
                _short_name(r["env"]),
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
                    _short_name(r["env"]),
                    str(r["seed"]),
                    "yes" if r["success"] else "no",
                    str(r["steps"]),
                    f"{r['episode_return']:.4f}",
                    " ".join(r["interactions"]),
                )
            console.print(episodes_table)

    from kix_cli.train_cli import train_command

    app.command(name="train")(train_command)

    from kix_cli.eval_cli import eval_command

    app.command(name="eval")(eval_command)

    from kix_cli.plot_cli import plot_command

    app.command(name="plot")(plot_command)

    from kix_cli.render_cli import render_command

    app.command(name="render")(render_command)

    from kix_cli.transfer_cli import transfer_command

    app.command(name="transfer")(transfer_command)

    from kix_cli.skills_cli import build_skills_app

    app.add_typer(build_skills_app(), name="skills")

    @app.command()
    def bench(
        seconds: Annotated[
            float, typer.Option("--seconds", min=1.0, help="Total measuring time, split evenly.")
        ] = 20.0,
        as_json: Annotated[bool, typer.Option("--json", help="Print JSON on stdout.")] = False,
    ) -> None:
        """Measure environment and training throughput against raw minigrid, in one run."""
        from kix_cli.bench import run_bench

        with _stderr().status(f"measuring for about {seconds:.0f} s"):
            result = run_bench(seconds)
        if as_json:
            print(json.dumps(result, indent=2))
            return
        from rich.console import Console
        from rich.table import Table

        raw = result["raw_minigrid_sps"]
        table = Table(title=f"kix bench on {result['env_id']}, one process")
        for column in ("path", "steps/s", "vs raw minigrid"):
            table.add_column(column, justify="left" if column == "path" else "right")
        rows = [
            ("raw minigrid step (reference)", raw),
            ("kix env path: fast obs + cached Φ/Ψ", result["kix_env_sps"]),
            ("kix env path: fast obs + uncached Φ/Ψ", result["kix_env_uncached_sps"]),
            ("minigrid obs + ObjectViewWrapper + Φ/Ψ", result["reference_env_sps"]),
            ("kix train --agent base (frames/s)", result["train_fps"]["base"]),
            ("kix train --agent kix-r (frames/s)", result["train_fps"]["kix-r"]),
            ("kix train --agent base --rollout-workers 2", result["train_fps_two_workers"]["base"]),
            (
                "kix train --agent kix-r --rollout-workers 2",
                result["train_fps_two_workers"]["kix-r"],
            ),
            ("kix train --agent base --overlap-rollouts", result["train_fps_overlap"]["base"]),
            ("kix train --agent kix-r --overlap-rollouts", result["train_fps_overlap"]["kix-r"]),
            ("kix train --agent base --threads 2", result["train_fps_two_threads"]["base"]),
            ("kix train --agent kix-r --threads 2", result["train_fps_two_threads"]["kix-r"]),
            (
                "meta stage, bundled skills: 1dlhb",
                result["workload_fps"]["meta_1dlhb"],
            ),
            (
                "meta stage, bundled skills: full, --meta-discount decision",
                result["workload_fps"]["meta_task0"],
            ),
            ("skill pretraining (kix-r, first skill)", result["workload_fps"]["skill_pretraining"]),
        ]
        for name, sps in rows:
            table.add_row(name, f"{sps:,.0f}", f"{sps / raw:.2f}x")
        Console().print(table)
        _stderr().print(f"graph cache hit rate {result['graph_cache_hit_rate']:.0%}")

    return app


class _State:
    debug = False


def main(argv: list[str] | None = None) -> None:
    """Console entry point: run the app, turning user errors into one line."""
    from kix_cli.envs.catalog import UnknownEnvError

    app = build_app()
    try:
        # Standalone mode: typer reports its own usage errors (exit code 2).
        app(args=argv)
    except KixError as err:
        _report(err, err.exit_code)
    except UnknownEnvError as err:
        _report(err, EXIT_USAGE)
    except KeyboardInterrupt:
        _stderr().print("interrupted", style="yellow")
        sys.exit(130)
    except Exception as err:
        _report(err, 1, unexpected=True)


def _report(err: Exception, code: int, unexpected: bool = False) -> None:
    if _State.debug:
        import traceback

        traceback.print_exception(err)
    prefix = "internal error" if unexpected else "error"
    hint = " (run with --debug for the traceback)" if unexpected and not _State.debug else ""
    from rich.text import Text

    # soft_wrap: the message stays one line however narrow the terminal.
    _stderr().print(
        Text.assemble((f"{prefix}: ", "bold red"), f"{err}{hint}"), highlight=False, soft_wrap=True
    )
    sys.exit(code)


if __name__ == "__main__":
    main()
