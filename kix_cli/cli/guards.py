"""Checks that run before a command writes anything: each failure is one line.

``kix train``, ``kix transfer``, ``kix eval --plot`` and ``kix skills export`` call
these up front, so bad input is refused before minutes of work and before any file
appears: a seed out of range, an environment kix cannot train on, an output folder
that cannot be written, ``--resume`` flags that contradict the checkpoint.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kix_cli.cli.errors import fail
from kix_cli.learning.ranges import MAX_SEED

if TYPE_CHECKING:
    from kix_registry.manager import SkillRegistry

# Resets looked at before deciding that no skill can ever apply on an environment.
PROBE_RESETS = 5


def check_seed(seed: int, flag: str = "--seed") -> None:
    """Seeds must fit numpy's 32-bit generators."""
    if not 0 <= seed <= MAX_SEED:
        raise fail(f"{flag} must be between 0 and {MAX_SEED}, got {seed}", usage=True)


def check_folder(folder: Path, flag: str, shown: Path | None = None) -> None:
    """``folder`` exists or can be created, and a file can be written in it."""
    shown = shown or folder
    for above in (folder, *folder.parents):
        if above.exists():
            if not above.is_dir():
                raise fail(
                    f"{flag} {shown}: {above} is a file, not a folder; choose another path",
                    usage=True,
                )
            break
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise fail(
            f"{flag} {shown}: cannot create {folder} ({reason}); choose another path", usage=True
        ) from None
    try:  # the honest test: permissions, read-only mounts, /proc, full quotas
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise fail(
            f"{flag} {shown}: cannot write in {folder} ({reason}); choose another path", usage=True
        ) from None


def check_output(path: Path, flag: str = "--out") -> None:
    """``path`` can be written: its folder exists or can be created and is writable."""
    check_folder(path.parent, flag, shown=path)
    if path.is_dir():
        raise fail(f"{flag} {path} is a folder; give a file name", usage=True)


def check_minigrid(env_id: str, flag: str = "--env") -> Any:
    """The environment ``env_id`` made, refused in one line (exit 2) unless it is a
    MiniGrid one (:func:`kix_cli.envs.catalog.make_minigrid`)."""
    from kix_cli.envs.catalog import make_minigrid

    return make_minigrid(env_id, flag)


def object_types(env: Any, resets: int = PROBE_RESETS) -> set[str]:
    """The object types (door, key, ...) in the environment's grid over a few resets."""
    found: set[str] = set()
    for seed in range(resets):
        env.reset(seed=seed)
        found.update(cell.type for cell in env.unwrapped.grid.grid if cell is not None)
    return found


def check_env(env_id: str, agent: str, registry: SkillRegistry | None) -> None:
    """A MiniGrid environment, and for KIX agents one with an object some skill of the
    variant can target: otherwise the meta level would wait forever for a decision."""
    env = check_minigrid(env_id)
    if agent == "base" or registry is None:
        return
    from kix_cli.training import variant_skills

    targets = {
        kind
        for name in variant_skills(registry, agent)
        for kind in registry.get(name).skill.applies_to
    }
    present = object_types(env) - {"wall", "floor", "empty", "unseen"}
    if not present & targets:
        have = ", ".join(sorted(present)) or "none"
        raise fail(
            f"--env {env_id}: no {agent} skill can ever apply there (its objects: {have}; "
            f"the skills target {', '.join(sorted(targets))}); train --agent base on it",
            usage=True,
        )


# Options that may change when resuming; every other option given on the command line
# must agree with the checkpoint's config.
RESUME_MAY_CHANGE = frozenset(
    {"frames", "pretrain_frames", "out", "resume", "save_every", "threads", "as_json"}
)
# Option name -> config field, where they differ.
CONFIG_FIELDS = {"skill_eval_episodes": "pretrain_eval_episodes", "only_skills": "pretrain_only"}


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def resume_conflicts(
    given: Mapping[str, Any], config: Mapping[str, Any], resolve: Mapping[str, Any] | None = None
) -> list[str]:
    """``--flag X (checkpoint: Y)`` for each option given that contradicts the config.

    ``given`` holds the options typed on the command line; ``resolve`` maps an option
    to a function turning its value into the config's form (``--env 1dlhb`` into the
    gym ID). Options the config does not know (``--skills-from``) are not compared.
    """
    resolve = resolve or {}
    conflicts = []
    for name, value in given.items():
        field = CONFIG_FIELDS.get(name, name)
        if name in RESUME_MAY_CHANGE or field not in config or value is None:
            continue
        wanted = resolve[name](value) if name in resolve else value
        if wanted != config[field]:
            conflicts.append(f"{_flag(name)} {value} (checkpoint: {config[field]})")
    return conflicts


def given_on_command_line(context: Any) -> dict[str, Any]:
    """The options of the running command (its ``typer.Context``) that the user typed."""
    return {
        name: value
        for name, value in context.params.items()
        if getattr(context.get_parameter_source(name), "name", None) == "COMMANDLINE"
    }


def check_ray_collectors(config: Any, resumed: Path | None = None) -> None:
    """A run that collects in Ray actors (``--rollout-workers N`` > 1,
    ``--overlap-rollouts``) needs Ray: without it, one line saying how to install it,
    before anything is written. ``resumed``: the checkpoint the setting comes from."""
    from kix_cli.learning.rollouts import ray_collectors

    option = ray_collectors(config)
    if option is None:
        return
    from kix_cli.learning.ray_rollouts import INSTALL_HINT, RayUnavailableError, require_ray

    try:
        require_ray(option)
    except RayUnavailableError:
        asked = f"{resumed} runs with {option}, which" if resumed is not None else option
        raise fail(f"{asked} collects in Ray actors and needs Ray: {INSTALL_HINT}") from None


def check_resume_target(resume: Path, out: Path) -> None:
    """``--resume A --out B`` may write B only when B is A or does not exist yet."""
    if out.exists() and not (resume.exists() and os.path.samefile(resume, out)):
        raise fail(
            f"{out} exists; --resume {resume} writes to --out, so give a new file "
            f"or leave --out out to continue in {resume}",
            usage=True,
        )


def load_registry(console: Any | None = None) -> SkillRegistry:
    """Discover the skill plugins, warn about each broken one, and turn a conflict
    between plugins into one line."""
    from kix_registry.manager import PluginError, discover

    try:
        registry = discover()
    except PluginError as error:
        raise fail(str(error)) from None
    if console is not None:
        for problem in registry.problems:
            console.print(
                f"[yellow]warning:[/] skipped {problem}",
                markup=True,
                highlight=False,
                soft_wrap=True,
            )
    return registry


def check_skills_installed(names: list[str], registry: SkillRegistry, where: str) -> None:
    """Every skill a checkpoint needs comes from an installed plugin."""
    from kix_cli.agent import AgentError, require_skills

    try:
        require_skills(names, registry, where)
    except AgentError as error:
        raise fail(str(error)) from None


def lock_output(context: Any, out: Path, what: str, new: bool) -> None:
    """Take ``out``'s lock (:mod:`kix_cli.runlock`) until the running command (its
    ``typer.Context``) ends.

    With ``new``, ``out`` must not exist once the lock is held: a run that finished
    while this one waited for its checks is not overwritten.
    """
    from kix_cli.runlock import OutputLockedError, output_lock

    lock = output_lock(out, what)
    try:
        lock.__enter__()
    except OutputLockedError as error:
        raise fail(str(error)) from None
    except OSError as error:
        reason = error.strerror or type(error).__name__
        raise fail(
            f"--out {out}: cannot create its lock file ({reason}); choose another path", usage=True
        ) from None
    context.call_on_close(lambda: lock.__exit__(None, None, None))
    if new and out.exists():
        raise fail(
            f"{out} exists; pass --resume {out} to continue it or --out for a new file", usage=True
        )
