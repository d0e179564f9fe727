"""``kix train``: its options, settings by name, resume checks and the JSON summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from kix_cli.cli.display import run_with_progress, stderr
from kix_cli.cli.errors import fail
from kix_cli.cli.options import (
    Backend,
    BackendOption,
    JsonSummaryOption,
    OverlapRolloutsOption,
    RayAddressOption,
    RolloutWorkersOption,
    SaveEveryOption,
    ThreadsOption,
    check_backend,
    choices,
)
from kix_cli.learning.choices import AGENTS, EXPLORE_MODES, META_DISCOUNTS, PRESETS, STAGES

Panel = "Run"
Learning = "Learning"


def train_command(
    ctx: typer.Context,
    agent: Annotated[
        str,
        typer.Option(
            "--agent",
            help="kix-r, kix-a or base.",
            rich_help_panel=Panel,
            **choices(*AGENTS),
        ),
    ] = "kix-r",
    env: Annotated[
        str,
        typer.Option(
            "--env", help="Task: full, task1-3, 1dlhb or a gym ID.", rich_help_panel=Panel
        ),
    ] = "1dlhb",
    frames: Annotated[
        int | None,
        typer.Option(
            "--frames",
            min=1,
            help="Environment frames of the meta stage (BASE: the whole run), what --json's "
            "frames counts. Default 1,000,000.",
            rich_help_panel=Panel,
        ),
    ] = None,
    pretrain_frames: Annotated[
        int | None,
        typer.Option(
            "--pretrain-frames",
            min=0,
            help="Most pretraining frames per skill (stops at 97% success). Default 1,000,000.",
            rich_help_panel=Learning,
        ),
    ] = None,
    skill_eval_episodes: Annotated[
        int,
        typer.Option(
            "--skill-eval-episodes",
            min=0,
            help="Scene episodes measuring each skill after pretraining.",
            rich_help_panel=Learning,
        ),
    ] = 200,
    stage: Annotated[
        str,
        typer.Option(
            "--stage",
            help="all, skills (pretraining only) or meta.",
            rich_help_panel=Learning,
            **choices(*STAGES),
        ),
    ] = "all",
    only_skills: Annotated[
        list[str] | None,
        typer.Option(
            "--skill",
            help="Pretrain only this skill (repeatable); the others keep the weights they "
            "start with. With --stage skills, a plugin's skill alone.",
            rich_help_panel=Learning,
        ),
    ] = None,
    skills_from: Annotated[
        Path | None,
        typer.Option(
            "--skills-from",
            help="Start from the skills of this checkpoint (a path or a bundled name, same "
            "agent), or 'bundled' for the installed skills' weights, and skip their "
            "pretraining.",
            rich_help_panel=Learning,
        ),
    ] = None,
    init_from: Annotated[
        Path | None,
        typer.Option(
            "--init-from",
            help="Start from every network of this checkpoint (a path or a bundled name, "
            "same agent): its meta-policy and skills go on training under this run's "
            "settings; optimisers and counters start afresh.",
            rich_help_panel=Learning,
        ),
    ] = None,
    meta_discount: Annotated[
        str | None,
        typer.Option(
            "--meta-discount",
            **choices(*META_DISCOUNTS),
            help="steps (gamma per low-level step, the default preset) or decision "
            "(gamma per recommendation, the paper's).",
            rich_help_panel=Learning,
        ),
    ] = None,
    mask_preconditions: Annotated[
        bool | None,
        typer.Option(
            "--mask-preconditions/--no-mask-preconditions",
            help="Mask interactions whose declared preconditions visibly fail.",
            rich_help_panel=Learning,
        ),
    ] = None,
    explore_option: Annotated[
        bool | None,
        typer.Option(
            "--explore-option/--no-explore-option",
            help="Let the meta level choose an exploration step while objects are visible.",
            rich_help_panel=Learning,
        ),
    ] = None,
    explore_mode: Annotated[
        str | None,
        typer.Option(
            "--explore-mode",
            **choices(*EXPLORE_MODES),
            help="How exploring moves: step (one random step, the paper-era default), "
            "frontier (walk to the nearest cell never seen, on the agent's own map) or "
            "revisit (frontier, then, with nothing left unseen, walk back to the cell "
            "seen longest ago).",
            rich_help_panel=Learning,
        ),
    ] = None,
    fail_fast: Annotated[
        bool | None,
        typer.Option(
            "--fail-fast/--no-fail-fast",
            help="End an interaction whose preconditions visibly fail after one step.",
            rich_help_panel=Learning,
        ),
    ] = None,
    mask_unreachable: Annotated[
        bool | None,
        typer.Option(
            "--mask-unreachable/--no-mask-unreachable",
            help="Do not offer targets the agent's own map knows no way to.",
            rich_help_panel=Learning,
        ),
    ] = None,
    relation_features: Annotated[
        bool | None,
        typer.Option(
            "--relation-features/--no-relation-features",
            help="Give the meta-policy's nodes counts of their relations by type.",
            rich_help_panel=Learning,
        ),
    ] = None,
    history_features: Annotated[
        bool | None,
        typer.Option(
            "--history-features/--no-history-features",
            help="Give the meta-policy each object's failed and successful interactions "
            "so far in the episode (its own decisions).",
            rich_help_panel=Learning,
        ),
    ] = None,
    interaction_reward: Annotated[
        float | None,
        typer.Option(
            "--interaction-reward",
            min=0.0,
            help="Meta reward of a successful interaction (the paper's 0.1).",
            rich_help_panel=Learning,
        ),
    ] = None,
    interaction_cost: Annotated[
        float | None,
        typer.Option(
            "--interaction-cost",
            min=0.0,
            help="Meta reward subtracted per recommendation (default 0).",
            rich_help_panel=Learning,
        ),
    ] = None,
    finetune_skills: Annotated[
        bool,
        typer.Option(
            "--finetune-skills/--freeze-skills",
            help="Keep training the skills in the meta stage.",
            rich_help_panel=Learning,
        ),
    ] = False,
    envs: Annotated[
        int, typer.Option("--envs", min=1, help="Parallel environments.", rich_help_panel=Panel)
    ] = 16,
    seed: Annotated[int, typer.Option("--seed", help="Run seed.", rich_help_panel=Panel)] = 0,
    preset: Annotated[
        str,
        typer.Option(
            "--preset",
            help="default (declared preconditions and directed walks), paper (Table 2) or "
            "learned (no knowledge of what works on what is written in).",
            rich_help_panel=Learning,
            **choices(*PRESETS),
        ),
    ] = "default",
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Checkpoint to write (default runs/<agent>-<env>.ckpt)."),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option("--resume", help="Continue the run saved in this checkpoint."),
    ] = None,
    reference_obs: Annotated[
        bool,
        typer.Option("--reference-obs", help="Use minigrid's own observations (slow)."),
    ] = False,
    save_every: SaveEveryOption = 120.0,
    threads: ThreadsOption = 1,
    rollout_workers: RolloutWorkersOption = None,
    overlap_rollouts: OverlapRolloutsOption = None,
    backend: BackendOption = Backend.local,
    ray_address: RayAddressOption = None,
    config_file: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="TOML file of settings (as --print-config writes); flags typed win.",
            rich_help_panel=Learning,
        ),
    ] = None,
    assignments: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Any setting, KEY=VALUE (meta_ppo.lr=1e-4, exp_size=64; repeatable; "
            "names: kix train --print-config).",
            rich_help_panel=Learning,
        ),
    ] = None,
    print_config: Annotated[
        bool,
        typer.Option(
            "--print-config",
            help="Print the effective settings as TOML (with --resume: the run's) and exit.",
            rich_help_panel=Learning,
        ),
    ] = False,
    tensorboard: Annotated[
        Path | None,
        typer.Option(
            "--tensorboard",
            metavar="DIR",
            help="Also write the metrics as TensorBoard events under DIR, one run per "
            "stage (needs the tensorboard package; keep DIR when resuming).",
        ),
    ] = None,
    as_json: JsonSummaryOption = False,
) -> None:
    """Train a KIX-R, KIX-A or BASE agent: skill pretraining, then the meta stage."""
    from dataclasses import replace

    from kix_cli.envs.catalog import resolve_env, short_name
    from kix_cli.learning.config import make_config
    from kix_cli.learning.settings import CHOICES

    check_backend(backend, ray_address)
    if tensorboard is not None:
        from kix_cli.training.metrics import MetricsError, require_tensorboard

        try:
            require_tensorboard()  # before anything is read or written
        except MetricsError as error:
            raise fail(f"--tensorboard: {error}") from None
    named = {"agent": agent, "stage": stage, "preset": preset}
    for name, value in {
        **named,
        "meta_discount": meta_discount,
        "explore_mode": explore_mode,
    }.items():
        if value is not None and value not in CHOICES[name]:
            flag = "--" + name.replace("_", "-")
            raise fail(f"{flag} must be one of {', '.join(CHOICES[name])}, got {value!r}", True)

    import kix_cli.cli.guards as guards
    from kix_cli.learning import settings as run_settings
    from kix_cli.training.start import RunRequest, default_output, read_resumed, resumed_config

    guards.check_seed(seed)
    from_file = run_settings.read_config_file(config_file) if config_file is not None else {}
    assigned = dict(run_settings.parse_assignment(text) for text in assignments or [])
    chosen = {**from_file, **assigned}
    typed = guards.given_on_command_line(ctx)
    if resume is not None:
        _, config = read_resumed(resume)
        # Every option typed must agree with the run being continued.
        conflicts = guards.resume_conflicts(typed, config.to_dict(), {"env": resolve_env})
        if conflicts:
            raise fail(
                f"--resume {resume} keeps its run's settings; these contradict it: "
                + "; ".join(conflicts)
                + " (only --frames and --pretrain-frames may change)",
                usage=True,
            )
        # Only the length of the run may change when resuming.
        if rollout_workers is not None and rollout_workers != config.rollout_workers:
            raise fail(
                f"{resume} runs with --rollout-workers {config.rollout_workers}; "
                "a resumed run keeps it",
                usage=True,
            )
        if overlap_rollouts is not None and overlap_rollouts != config.overlap_rollouts:
            flag = "--overlap-rollouts" if config.overlap_rollouts else "--no-overlap-rollouts"
            raise fail(f"{resume} runs with {flag}; a resumed run keeps it", usage=True)
        # The same rule as for flags, for --set and --config; flags typed win.
        length = {"frames": frames, "pretrain_frames": pretrain_frames}
        asked = {**chosen, **{k: v for k, v in length.items() if v is not None}}
        config = resumed_config(config, asked, resume)
        if print_config:
            print(run_settings.to_toml(config), end="")
            return
        out = out or resume
    else:
        flags = {
            "agent": agent,
            "env": resolve_env(env),
            "frames": frames,
            "pretrain_frames": pretrain_frames,
            "pretrain_eval_episodes": skill_eval_episodes,
            "envs": envs,
            "seed": seed,
            "stage": stage,
            "pretrain_only": list(only_skills) if only_skills else None,
            "finetune_skills": finetune_skills,
            "reference_obs": reference_obs,
            "meta_discount": meta_discount,
            "mask_preconditions": mask_preconditions,
            "explore_mode": explore_mode,
            "fail_fast": fail_fast,
            "mask_unreachable": mask_unreachable,
            "interaction_reward": interaction_reward,
            "interaction_cost": interaction_cost,
            "relation_features": relation_features,
            "history_features": history_features,
            "explore_option": explore_option,
            "rollout_workers": rollout_workers,
            "overlap_rollouts": overlap_rollouts,
        }
        if config_file is not None:
            # The file decides what no typed flag does (flags' defaults do not count).
            option_of = {field: option for option, field in guards.CONFIG_FIELDS.items()}
            flags = {f: v for f, v in flags.items() if option_of.get(f, f) in typed}
            if "preset" not in typed:
                preset = from_file.get("preset", preset)
        # preset < --config < flags typed < --set
        config = run_settings.apply_settings(make_config(preset), from_file)
        config = replace(config, **{k: v for k, v in flags.items() if v is not None})
        config = run_settings.apply_settings(config, assigned)
        config = replace(config, env=resolve_env(config.env))
        run_settings.check_config(config)  # flags, --set and --config alike
        if print_config:
            print(run_settings.to_toml(config), end="")
            return
        if out is None:
            shown_env = env if config_file is None or "env" in typed else short_name(config.env)
            out = default_output(config, shown_env)
    if tensorboard is not None:
        guards.check_folder(tensorboard, "--tensorboard")

    from kix_registry.errors import UserError

    from kix_cli.training.start import start_run

    console = stderr()
    request = RunRequest(
        config,
        out,
        resume=resume,
        skills_from=skills_from,
        init_from=init_from,
        # Broken plugins are warnings on the console; a conflict between two is one line.
        load_registry=lambda: guards.load_registry(console),
        holder="kix train",
        frames_typed="frames" in typed,
        save_every_s=save_every,
        threads=threads,
        backend=backend.value,
        ray_address=ray_address,
    )
    try:
        # The output stays locked until the command ends.
        run = ctx.with_resource(start_run(request))
        if tensorboard is not None:
            run.metrics.add_tensorboard(tensorboard)
    except UserError:
        raise
    except OSError as error:  # the metrics file carried over, a full disk
        from kix_cli.cli.display import write_failure

        raise write_failure(error, out) from None
    if skills_from is not None:
        console.print(f"skills from {skills_from}: {', '.join(run.adopted_skills) or 'none'}")
    if init_from is not None:
        adopted = ", ".join(run.adopted_skills)
        console.print(f"meta-policy and skills ({adopted}) from {init_from}")

    summary = run_with_progress(run, out, console)
    if not run.saved:  # never "saved" for a file that is not there
        raise fail(f"nothing was left to train, so {out} was not written")
    rates = {k: v for k, v in summary["skill_success"].items() if v == v}  # drop NaN
    if rates:
        console.print(
            "skill success on fresh scenes: "
            + ", ".join(f"{k} {v:.0%}" for k, v in sorted(rates.items()))
        )
    console.print(
        f"saved {out} · {summary['frames_in_run']:,} frames · {summary['episodes']:,} episodes · "
        f"metrics in {out.with_suffix('.csv')}" + (f" and {tensorboard}" if tensorboard else "")
    )
    if as_json:
        keys = (
            "ckpt",
            "agent",
            "env",
            "frames",
            "pretrain_frames",
            "episodes",
            "success_rate",
            "mean_return",
        )
        print(json.dumps({**{k: summary[k] for k in keys}, "wall_s": summary["wall_s"]}))
