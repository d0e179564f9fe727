"""``kix train``: its options, settings by name, resume checks and the JSON summary."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from kix_cli.cli.display import run_with_progress, stderr
from kix_cli.cli.errors import fail
from kix_cli.cli.options import (
    Backend,
    BackendOption,
    JsonSummaryOption,
    RayAddressOption,
    SaveEveryOption,
    ThreadsOption,
    check_backend,
    check_choices,
    setting_flags,
    typed_settings,
)
from kix_cli.learning.flags import FLAGS, LEARNING


# The everyday settings' flags (--agent, --seed, --explore-mode, ...) are the table's
# in kix_cli/learning/flags.py, listed after --resume; they arrive in **settings.
@setting_flags(FLAGS, after="resume")
def train_command(
    ctx: typer.Context,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Checkpoint to write (default runs/<agent>-<env>.ckpt)."),
    ] = None,
    resume: Annotated[
        Path | None,
        typer.Option("--resume", help="Continue the run saved in this checkpoint."),
    ] = None,
    skills_from: Annotated[
        Path | None,
        typer.Option(
            "--skills-from",
            help="Start from the skills of this checkpoint (a path or a bundled name, same "
            "agent), or 'bundled' for the installed skills' weights, and skip their "
            "pretraining.",
            rich_help_panel=LEARNING,
        ),
    ] = None,
    init_from: Annotated[
        Path | None,
        typer.Option(
            "--init-from",
            help="Start from every network of this checkpoint (a path or a bundled name, "
            "same agent): its meta-policy and skills go on training under this run's "
            "settings; optimisers and counters start afresh.",
            rich_help_panel=LEARNING,
        ),
    ] = None,
    save_every: SaveEveryOption = 120.0,
    threads: ThreadsOption = 1,
    backend: BackendOption = Backend.local,
    ray_address: RayAddressOption = None,
    config_file: Annotated[
        Path | None,
        typer.Option(
            "--config",
            help="TOML file of settings (as --print-config writes); flags typed win.",
            rich_help_panel=LEARNING,
        ),
    ] = None,
    assignments: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Any setting, KEY=VALUE (meta_ppo.lr=1e-4, exp_size=64; repeatable; "
            "names: kix train --print-config).",
            rich_help_panel=LEARNING,
        ),
    ] = None,
    print_config: Annotated[
        bool,
        typer.Option(
            "--print-config",
            help="Print the effective settings as TOML (with --resume: the run's) and exit.",
            rich_help_panel=LEARNING,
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
    **settings: Any,
) -> None:
    """Train a KIX-R, KIX-A or BASE agent: skill pretraining, then the meta stage."""
    from dataclasses import replace

    from kix_cli.envs.catalog import resolve_env, short_name
    from kix_cli.learning.config import make_config

    flags = typed_settings(FLAGS, settings)
    env, preset, seed = flags["env"], flags["preset"], flags["seed"]
    check_backend(backend, ray_address)
    if tensorboard is not None:
        from kix_cli.training.metrics import MetricsError, require_tensorboard

        try:
            require_tensorboard()  # before anything is read or written
        except MetricsError as error:
            raise fail(f"--tensorboard: {error}") from None
    check_choices(flags, FLAGS)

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
        rollout_workers, overlap_rollouts = flags["rollout_workers"], flags["overlap_rollouts"]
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
        length = {"frames": flags["frames"], "pretrain_frames": flags["pretrain_frames"]}
        asked = {**chosen, **{k: v for k, v in length.items() if v is not None}}
        config = resumed_config(config, asked, resume)
        if print_config:
            print(run_settings.to_toml(config), end="")
            return
        out = out or resume
    else:
        flags["env"] = resolve_env(env)
        if config_file is not None:
            # The file decides what no typed flag does (flags' defaults do not count).
            flags = {row.setting: flags[row.setting] for row in FLAGS if row.param in typed}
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
