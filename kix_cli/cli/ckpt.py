"""``kix ckpt``: what a checkpoint holds (``info``) and its model card (``card``).

``info`` reads the header alone: agent, environment, frames, episodes, wall time, the
training config, the skills and where their weights came from, the success the run
measured and the versions that wrote the file. ``card`` writes a Hugging Face-style
folder whose evaluation table comes from running the checkpoint, as ``kix eval``
does. The text and the folder are built by :mod:`kix_cli.modelcard`; this module
only parses options and prints. Both take a path or a bundled name (``kix-r-task0``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from kix_cli.cli.display import stderr
from kix_cli.cli.errors import fail, fail_from
from kix_cli.cli.options import command_group

if TYPE_CHECKING:
    from rich.console import Console

CkptArgument = Annotated[
    str,
    typer.Argument(
        help="Checkpoint file, or the name of a bundled one (kix-r-task0, kix-a-1dlhb, ...).",
        metavar="CKPT",
        show_default=False,
    ),
]


def _resolved(ckpt: str) -> Path:
    from kix_cli.checkpoint import CheckpointError
    from kix_cli.modelcard import resolve_checkpoint

    try:
        return resolve_checkpoint(ckpt)
    except CheckpointError as error:
        raise fail_from(error) from None


def _summary(path: Path) -> dict[str, Any]:
    from kix_cli.checkpoint import CheckpointError
    from kix_cli.modelcard import checkpoint_summary

    try:
        return checkpoint_summary(path)
    except CheckpointError as error:
        raise fail_from(error) from None


def _hours(seconds: Any) -> str:
    if seconds is None:
        return "not recorded"
    seconds = float(seconds)
    return f"{seconds / 3600:.2f} h ({seconds:,.0f} s)"


def _print_info(summary: dict[str, Any], console: Console) -> None:
    from rich.panel import Panel
    from rich.table import Table

    from kix_cli.envs.catalog import short_name
    from kix_cli.modelcard import frame_rows, version_rows

    frames = summary["frames"]
    head = Table.grid(padding=(0, 2))
    head.add_column(style="bold")
    head.add_column(overflow="fold")
    where = " (bundled)" if summary["bundled"] else ""
    head.add_row("file", summary["path"] + where)
    head.add_row("agent", summary["agent"])
    head.add_row("env", f"{summary['env']} ({short_name(summary['env'])})")
    for i, (what, count) in enumerate(frame_rows(summary["agent"], frames)):
        head.add_row("" if i else "frames", f"{count:,} {what}")
    head.add_row("episodes", f"{summary['episodes']:,} task episodes")
    head.add_row("updates", f"{summary['updates']:,}")
    head.add_row("wall time", _hours(summary["wall_s"]))
    head.add_row("written", summary["created"])
    if summary["extra"].get("init_from"):
        head.add_row("started from", str(summary["extra"]["init_from"]))
    elif summary["extra"].get("skills_from"):
        head.add_row("skills from", str(summary["extra"]["skills_from"]))
    head.add_row("sha256", summary["sha256"])
    console.print(Panel(head, title=summary["name"], title_align="left", expand=False))
    console.print(summary["description"], highlight=False)

    config = Table(title="training config (all of it: --json)", title_justify="left")
    config.add_column("setting")
    config.add_column("value", overflow="fold")
    for key, value in summary["config_highlights"].items():
        config.add_row(key, json.dumps(value))
    changed = summary["settings_beyond_preset"]
    if changed:
        config.add_row(
            "[dim]beyond the preset[/]",
            ", ".join(f"{k}={json.dumps(v)}" for k, v in changed.items()),
        )
    console.print(config)

    if summary["skills"]:
        skills = Table(title="skills", title_justify="left")
        for column in ("skill", "version", "variant", "weights from", "frames", "success"):
            skills.add_column(
                column, justify="right" if column in ("frames", "success") else "left"
            )
        for s in summary["skills"]:
            success = "not measured" if s["success"] is None else f"{s['success']:.1%}"
            skills.add_row(
                s["name"],
                str(s["version"]),
                str(s["variant"]),
                s["origin"],
                f"{s['frames']:,}",
                success,
            )
        console.print(skills)
        console.print(
            "success: each skill on fresh scenes after pretraining, as the run measured it; "
            "task success is not stored in a checkpoint (kix eval, kix ckpt card measure it)",
            style="dim",
            highlight=False,
        )

    versions = Table(title="written with", title_justify="left")
    versions.add_column("")
    versions.add_column("version", overflow="fold")
    for key, text in version_rows(summary["versions"]):
        versions.add_row(key, f"[dim]{text}[/]" if text == "not recorded" else text)
    console.print(versions)


def build_ckpt_app() -> typer.Typer:
    """The ``kix ckpt`` sub-app."""
    app = command_group("ckpt", "Inspect checkpoints and write their model cards.")

    @app.command()
    def info(
        ckpt: CkptArgument,
        as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    ) -> None:
        """Show what a checkpoint holds, from its header alone (no tensor is read)."""
        summary = _summary(_resolved(ckpt))
        if as_json:
            print(json.dumps(summary, indent=2, allow_nan=False))
            return
        from rich.console import Console

        _print_info(summary, Console())

    @app.command()
    def card(
        ckpt: CkptArgument,
        out: Annotated[Path, typer.Option("--out", help="Folder to write the model card into.")],
        episodes: Annotated[
            int,
            typer.Option(
                "--episodes", min=0, help="Evaluation episodes per environment (0: not evaluated)."
            ),
        ] = 100,
        seed: Annotated[
            int, typer.Option("--seed", help="Episode i is reset with seed SEED + i.")
        ] = 1_000_000,
        tasks: Annotated[
            str | None,
            typer.Option(
                "--tasks",
                help="Comma-separated tasks 0-3, 'all', or environment names to evaluate on "
                "(default: the checkpoint's env; Tasks 0-3 for an ObstructedMaze-Full one).",
            ),
        ] = None,
        gif: Annotated[
            bool, typer.Option("--gif/--no-gif", help="Replay one episode into replay.gif.")
        ] = True,
        max_steps: Annotated[
            int | None,
            typer.Option(
                "--max-steps",
                min=1,
                help="Stop the replay after N steps (default: at the end of its episode).",
            ),
        ] = None,
        workers: Annotated[
            int | None,
            typer.Option("--workers", min=1, help="Evaluation processes (default: all cores)."),
        ] = None,
        force: Annotated[
            bool, typer.Option("--force", help="Replace a non-empty --out folder.")
        ] = False,
    ) -> None:
        """Write a model card folder: model.safetensors, config.json, README.md, replay.gif.

        The README's evaluation table comes from running the checkpoint (as kix eval
        does); the folder appears whole or not at all.
        """
        import kix_cli.cli.guards as guards
        from kix_cli.agent import AgentError
        from kix_cli.checkpoint import CheckpointError
        from kix_cli.modelcard import ModelCardError, write_model_card

        guards.check_seed(seed)
        if episodes:
            guards.check_seed(seed + episodes - 1, "--seed + --episodes")
        path = _resolved(ckpt)
        console = stderr()
        if episodes or gif:
            _summary(path)  # a bad file is one line before plugins are loaded
            guards.load_registry(console)  # warns about broken plugins
        try:
            written = write_model_card(
                path,
                out,
                episodes=episodes,
                seed=seed,
                tasks=tasks,
                gif=gif,
                max_steps=max_steps,
                workers=workers or os.cpu_count() or 1,
                force=force,
                step=console.status,
            )
        except AgentError as error:
            raise fail(f"{error}; --episodes 0 --no-gif writes a card without running it") from None
        except (CheckpointError, ModelCardError) as error:
            raise fail_from(error) from None
        except OSError as error:
            raise fail(f"--out {out}: cannot write it ({error.strerror or error})") from None
        for row in written["evaluation"]:
            low, high = row["success_ci95"]
            console.print(
                f"{row['label']}: success {row['success_rate']:.1%} "
                f"(95% CI {low:.1%}–{high:.1%}), mean return {row['mean_return']:.3f}, "
                f"{row['episodes']} episode" + ("" if row["episodes"] == 1 else "s"),
                highlight=False,
            )
        console.print(f"wrote {out}: {', '.join(written['files'])}", highlight=False)

    return app
