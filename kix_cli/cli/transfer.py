"""``kix transfer``: reuse trained skills on another environment.

The interaction policies come from a checkpoint (or the installed skills'
``bundled`` weights), frozen; single skills can be swapped for exported weights
files with ``--skill NAME=PATH``. An installed skill the source lacks (a plugin
added since) comes on top: from ``--skill NAME=PATH`` if given, else pretrained on
kix scenes first, in this run. Then a new meta-policy is trained on the target
environment, the checkpoint records where the skills came from, and the result is
evaluated at once.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer

from kix_cli.cli.errors import fail, fail_from
from kix_cli.cli.options import (
    JsonSummaryOption,
    SaveEveryOption,
    ThreadsOption,
    check_choices,
    setting_flags,
    typed_settings,
)
from kix_cli.learning.flags import CONFIG_DEFAULT, row

KIX_AGENTS = ("kix-r", "kix-a")

# The everyday settings transfer takes as kix train does (kix_cli/learning/flags.py),
# some worded for transfer, none in a panel. --agent, --env, --skill and
# --pretrain-frames mean other things here, so they are transfer's own.
TRANSFER_FLAGS = (
    replace(
        row("frames"),
        help="Environment frames of the meta stage (what --json's frames counts).",
        panel=None,
        default=CONFIG_DEFAULT,  # a new run's length: the field's, shown
    ),
    replace(
        row("pretrain_eval_episodes"),
        help="Scene episodes measuring each skill pretrained here.",
        panel=None,
    ),
    replace(row("envs"), panel=None),
    replace(row("seed"), panel=None),
    replace(row("preset"), help="learned, declared or paper (see kix train --help).", panel=None),
    row("rollout_workers"),
    row("overlap_rollouts"),
)

# Settings transfer decides itself, and what to type instead of --set (its flags' too).
TRANSFER_OWN = {
    "agent": "use --agent",
    "env": "use --env",
    "stage": "it pretrains only the skills the source lacks, then trains the meta stage",
    "pretrain_frames": "use --pretrain-frames",
    "preset": "use --preset",
}


@setting_flags(TRANSFER_FLAGS, after="skill")
def transfer_command(
    ctx: typer.Context,
    skills_from: Annotated[
        str,
        typer.Option(
            "--skills-from",
            help="Checkpoint whose skills to reuse (a path or a bundled name such as "
            "kix-r-task0), or 'bundled' for the installed skills.",
        ),
    ],
    env: Annotated[str, typer.Option("--env", help="Target environment.")] = "1dlhb",
    agent: Annotated[
        str | None,
        typer.Option("--agent", help="kix-r or kix-a (default: the checkpoint's; kix-r)."),
    ] = None,
    skill: Annotated[
        list[str] | None,
        typer.Option(
            "--skill",
            help="Use these weights for one skill: NAME=PATH.safetensors (repeatable); "
            "a skill the source lacks is added.",
        ),
    ] = None,
    pretrain_frames: Annotated[
        int | None,
        typer.Option(
            "--pretrain-frames",
            min=1,
            help="Most pretraining frames for each installed skill the source lacks and "
            "no --skill gives (default: the preset's, 1,000,000).",
        ),
    ] = None,
    episodes: Annotated[
        int, typer.Option("--episodes", min=0, help="Evaluation episodes afterwards.")
    ] = 200,
    out: Annotated[Path | None, typer.Option("--out", help="Checkpoint to write.")] = None,
    assignments: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Any other setting of the new meta-policy's run, KEY=VALUE (repeatable; "
            "names: kix train --print-config); not the ones transfer sets itself.",
        ),
    ] = None,
    save_every: SaveEveryOption = 120.0,
    threads: ThreadsOption = 1,
    as_json: JsonSummaryOption = False,
    **settings: Any,
) -> None:
    """Train a new meta-policy on ENV over frozen skills from another run."""
    from kix_registry.weights import WeightsError, load_weights

    import kix_cli.cli.guards as guards
    from kix_cli.checkpoint import (
        CheckpointError,
        checkpoint_with_skill,
        load_checkpoint,
        skill_metadata,
    )
    from kix_cli.checkpoints import resolve_checkpoint
    from kix_cli.cli.display import progress, run_with_progress, stderr
    from kix_cli.envs.catalog import resolve_env
    from kix_cli.learning.config import make_config
    from kix_cli.training import BUNDLED, bundled_skills_checkpoint
    from kix_cli.training.run import variant_skills
    from kix_cli.training.start import check_skills_installed

    values = typed_settings(TRANSFER_FLAGS, settings)
    check_choices(values, TRANSFER_FLAGS)
    if agent is not None and agent not in KIX_AGENTS:
        raise fail(
            f"--agent must be one of {', '.join(KIX_AGENTS)} (transfer reuses KIX skills), "
            f"got {agent!r}",
            usage=True,
        )
    guards.check_seed(values["seed"])
    console = stderr()
    registry = guards.load_registry(console)
    try:
        if skills_from == BUNDLED:
            source = bundled_skills_checkpoint(agent or "kix-r", registry)
        else:
            source = load_checkpoint(resolve_checkpoint(skills_from), map_optimizers=False)
    except (CheckpointError, WeightsError) as error:
        raise fail_from(error, f"cannot read --skills-from: {error}") from None
    agent = agent or source.agent
    if agent not in KIX_AGENTS:
        raise fail(f"transfer needs KIX skills; {skills_from} holds a {agent} agent", True)
    # A skill whose plugin is missing or broken would silently drop out of the run.
    check_skills_installed(source.skill_names(), registry, str(skills_from))
    installed = set(variant_skills(registry, agent))
    given = []
    for entry in skill or []:
        name, sep, path = entry.partition("=")
        if not sep or not name or not path:
            raise fail(f"--skill must be NAME=PATH, got {entry!r}", usage=True)
        if name not in installed:
            raise fail(
                f"--skill {name}: no installed {agent} skill is called {name!r} "
                "(kix skills list shows them)",
                usage=True,
            )
        try:
            loaded = load_weights(path, skill=name, variant=agent)
            source = checkpoint_with_skill(
                source,
                name,
                loaded.module.state_dict(),
                skill_metadata(loaded.metadata),
                add=True,
                source_only=True,
            )
            given.append(name)
        except (WeightsError, CheckpointError) as error:
            raise fail_from(error, f"--skill {name}: {error}") from None
    new_skills = sorted(installed - set(source.skill_names()))
    from kix_cli.learning import settings as run_settings

    assigned = dict(run_settings.parse_assignment(text) for text in assignments or [])
    own = {row.setting: f"use {row.option}" for row in TRANSFER_FLAGS} | TRANSFER_OWN
    clashes = sorted(set(assigned) & set(own))
    if clashes:
        key = clashes[0]
        raise fail(f"--set {key}: kix transfer sets it itself; {own[key]}", usage=True)
    env_id = resolve_env(env)
    if out is None:
        out = Path("runs") / f"transfer-{agent}-{env.lower().replace('/', '-')}.ckpt"
    if out.exists():
        raise fail(f"{out} exists; choose another --out", usage=True)
    config = make_config(
        values["preset"],
        **values,
        agent=agent,
        env=env_id,
        # Skills the source lacks are pretrained first; adopted ones are skipped.
        stage="all" if new_skills else "meta",
        pretrain_frames=pretrain_frames,
    )
    from kix_cli.training.start import RunRequest, start_run

    config = run_settings.check_config(run_settings.apply_settings(config, assigned))
    request = RunRequest(
        config,
        out,
        skills_from=str(skills_from),
        skills=source,
        load_registry=lambda: registry,
        holder="kix transfer",
        save_every_s=save_every,
        threads=threads,
    )
    # The output stays locked until the command ends.
    run = ctx.with_resource(start_run(request))
    adopted = run.adopted_skills
    kept = [name for name in adopted if name not in given]
    console.print(f"skills from {skills_from} (frozen): {', '.join(kept) or 'none'}")
    if given:
        console.print(f"skills from --skill (frozen): {', '.join(given)}")
    if new_skills:
        console.print(
            f"not in {skills_from}, pretrained here first (or give --skill NAME=PATH): "
            f"{', '.join(new_skills)}"
        )
    summary = run_with_progress(run, out, console)
    result = {
        "ckpt": str(out),
        "skills_from": str(skills_from),
        "agent": agent,
        "env": env_id,
        "frames": summary["frames"],
        "pretrain_frames": summary["pretrain_frames"],
    }
    if episodes:
        from kix_cli.evaluate import evaluate_checkpoint

        with progress(console, unit="episodes") as bars:
            on_episode = bars.episodes(f"evaluating {out.name} on {env}", episodes)
            evaluation = evaluate_checkpoint(
                out, episodes=episodes, envs=values["envs"], on_episode=on_episode
            )
        result["eval"] = evaluation.summary()
        rate = result["eval"]["success_rate"]
        console.print(f"{out}: {rate:.1%} success over {episodes} episodes on {env}")
    if as_json:
        print(json.dumps(result))
