"""``kix render``: replay one episode as an annotated GIF or PNG strip."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from kix_cli.cli.display import stderr
from kix_cli.cli.errors import fail, fail_from
from kix_cli.cli.options import parse_tasks, task_env


def render_command(
    out: Annotated[Path, typer.Option("--out", help="episode.gif, or a .png strip of frames.")],
    task: Annotated[str | None, typer.Option("--task", help="Task 0, 1, 2 or 3.")] = None,
    env: Annotated[str | None, typer.Option("--env", help="Environment instead of --task.")] = None,
    ckpt: Annotated[
        str | None,
        typer.Option(
            "--ckpt",
            help="KIX checkpoint (a path or a bundled name) or 'planner' "
            "(default: bundled, else planner).",
        ),
    ] = None,
    seed: Annotated[int, typer.Option("--seed", help="Reset seed of the episode.")] = 1_000_000,
    max_steps: Annotated[
        int | None, typer.Option("--max-steps", min=1, help="Stop the replay after N steps.")
    ] = None,
) -> None:
    """Replay an episode with the meta level's recommendations drawn on every frame."""

    import kix_cli.cli.guards as guards
    from kix_cli.agent import AgentError
    from kix_cli.checkpoint import CheckpointError, read_checkpoint_info
    from kix_cli.checkpoints import bundled_checkpoints, resolve_checkpoint
    from kix_cli.envs.catalog import resolve_env
    from kix_cli.evaluate import PLANNER
    from kix_cli.render import replay_kix, replay_planner, write_gif, write_strip

    if (task is None) == (env is None):
        raise fail("give exactly one of --task or --env", usage=True)
    tasks = parse_tasks(task, allow_all=False)
    if out.suffix.lower() not in (".gif", ".png"):
        raise fail(f"--out must end in .gif or .png, got {out}", usage=True)
    guards.check_output(out)
    guards.check_seed(seed)
    target = resolve_env(task_env(tasks[0]) if tasks else env)
    guards.check_minigrid(target).close()
    if ckpt is None:
        bundled = [p for p in bundled_checkpoints(target) if _is_kix(p)]
        ckpt = str(bundled[0]) if bundled else PLANNER
    try:
        if ckpt == PLANNER:
            replay = replay_planner(target, seed)
        else:
            ckpt = str(resolve_checkpoint(ckpt))
            if read_checkpoint_info(ckpt)["agent"] == "base":
                raise fail("kix render shows KIX agents and the planner, not BASE", usage=True)
            replay = replay_kix(ckpt, target, seed, max_steps)
    except (CheckpointError, AgentError) as error:
        raise fail_from(error) from None
    writer = write_gif if out.suffix.lower() == ".gif" else write_strip
    try:
        written = writer(replay, out)
    except OSError as error:
        raise fail(f"--out {out}: cannot write it ({error.strerror or error})") from None
    outcome = "reached the goal" if replay.success else "did not reach the goal"
    stderr().print(
        f"wrote {written}: {ckpt} {outcome} in {replay.steps} steps ({len(replay.frames)} frames)"
    )


def _is_kix(path: Path) -> bool:
    from kix_cli.checkpoint import read_checkpoint_info

    return read_checkpoint_info(path)["agent"] in ("kix-r", "kix-a")
