"""Starting a run: one request, one set of rules, for every way a run begins.

``kix train``, ``kix transfer`` and :func:`kix_cli.api.train` each describe the run
they want as a :class:`RunRequest` and hand it to :func:`start_run`, which applies
the rules of starting a run once, before anything is written:

* the output: a ``.ckpt`` file that can be written, held under its lock
  (:mod:`kix_cli.runlock`) for as long as the run lasts; a new run's output must not
  exist yet, a resumed run's must be the checkpoint it continues or a new file;
* the config: every setting inside its range (the seed included:
  :data:`kix_cli.learning.ranges.MAX_SEED`); a resumed run keeps its checkpoint's
  settings and may change only its length (:data:`RESUMABLE_SETTINGS`);
* how the run begins: new, resumed (``resume``), from another run's skills
  (``skills_from``) or from all its networks (``init_from``), one of them;
* where the run trains: a MiniGrid environment on which some skill of the agent can
  apply, with every skill a checkpoint needs installed;
* collectors in Ray actors need Ray.

A refusal is one line: a :class:`~kix_registry.errors.UserError` whose ``exit_code``
says whether the request was bad (2) or could not be carried out (1).
"""

from __future__ import annotations

import contextlib
import copy
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from kix_registry.errors import UserError

from kix_cli.checkpoint import Checkpoint, CheckpointError
from kix_cli.learning.config import TrainConfig
from kix_cli.runlock import check_output
from kix_cli.training.run import (
    BUNDLED,
    TrainingError,
    TrainingRun,
    bundled_skills_checkpoint,
    load_for_resume,
    variant_skills,
)

if TYPE_CHECKING:
    from kix_registry.manager import SkillRegistry

# The settings a resumed run may change: its length. Every other one is the run's.
RESUMABLE_SETTINGS = ("frames", "pretrain_frames")
# Resets looked at before deciding that no skill can ever apply on an environment.
PROBE_RESETS = 5


class RunRequestError(TrainingError, ValueError):
    """A request that contradicts itself, its checkpoint or its output (exit code 2)."""

    def __init__(self, message: str) -> None:
        super().__init__(message, exit_code=2)


class OutputExistsError(RunRequestError, FileExistsError):
    """A new run's output exists already: runs are continued, never overwritten."""


@dataclass(frozen=True)
class RunRequest:
    """What a run is asked to be: its config, its output, how it begins.

    At most one of ``resume``, ``skills_from`` and ``init_from`` is given; none is a
    new run from freshly initialised networks."""

    config: TrainConfig
    """The run's settings; resumed, its checkpoint's with the length asked for
    (:func:`resumed_config`)."""
    out: Path
    """The checkpoint to write (its metrics go beside it, ``<out>.csv``)."""
    resume: Path | None = None
    """Continue the run saved in this checkpoint."""
    skills_from: str | Path | None = None
    """Start from this checkpoint's skills (a path, a bundled checkpoint's name or
    ``"bundled"``) and skip their pretraining; the name the new checkpoint records."""
    skills: Checkpoint | None = None
    """The skills ``skills_from`` names, already read (``kix transfer`` swaps single
    skills in); read from ``skills_from`` when left out."""
    init_from: str | Path | None = None
    """Start from every network of this checkpoint (same agent)."""
    load_registry: Callable[[], SkillRegistry] | None = None
    """Gives the installed skill plugins (the caller reports broken ones its way);
    plain discovery when left out. Not called for BASE."""
    holder: str = "kix train"
    """Names this run in the refusal another writer of ``out`` gets."""
    frames_typed: bool = False
    """The resumed run's length was typed as ``--frames`` (a refusal names the flag)."""
    save_every_s: float = 120.0
    threads: int = 1
    backend: str = "local"
    ray_address: str | None = None

    def __post_init__(self) -> None:
        agent = self.config.agent
        if self.skills is not None and self.skills_from is None:
            raise RunRequestError("skills need skills_from, the name the run records")
        if self.skills_from is not None and self.resume is not None:
            raise RunRequestError(
                "--skills-from starts a new run; it cannot be combined with --resume"
            )
        if self.skills_from is not None and agent == "base":
            raise RunRequestError("--skills-from needs a KIX agent (kix-r or kix-a)")
        if self.init_from is not None and self.resume is not None:
            raise RunRequestError(
                "--init-from starts a new run; it cannot be combined with --resume"
            )
        if self.init_from is not None and self.skills_from is not None:
            raise RunRequestError("--init-from already brings the skills; drop --skills-from")
        if self.init_from is not None and agent == "base":
            raise RunRequestError("--init-from needs a KIX agent (kix-r or kix-a)")


def default_output(config: TrainConfig, shown_env: str | None = None) -> Path:
    """``runs/<agent>-<env>.ckpt``, ``env`` as the user named it (``shown_env``) or
    the config's short name."""
    from kix_cli.envs.catalog import short_name

    env = shown_env if shown_env is not None else short_name(config.env)
    return Path("runs") / f"{config.agent}-{env.lower().replace('/', '-')}.ckpt"


# ------------------------------------------------------------------- resuming
def read_resumed(resume: Path) -> tuple[Checkpoint, TrainConfig]:
    """The checkpoint a resumed run continues and its config, refused in one line
    unless ``kix train`` (or :func:`start_run`) wrote it."""
    from kix_cli.learning.choices import AGENTS

    try:
        ckpt = load_for_resume(resume)
    except CheckpointError as error:
        raise _reworded(error, f"cannot resume: {error}") from None
    try:
        config = TrainConfig.from_dict(ckpt.config)
    except (TypeError, ValueError) as error:
        raise TrainingError(f"cannot resume {resume}: its config is not valid ({error})") from None
    if ckpt.agent not in AGENTS or config.agent != ckpt.agent:
        raise TrainingError(
            f"cannot resume {resume}: its agent is {ckpt.agent!r}, not one of "
            f"{', '.join(AGENTS)}; it was not written by kix train"
        )
    return ckpt, config


def resumed_config(config: TrainConfig, settings: Mapping[str, Any], resume: Path) -> TrainConfig:
    """The config a resumed run continues with: its checkpoint's ``config`` with the
    length ``settings`` asks for. Any other setting given must agree with the run's
    (dotted names, as ``--set`` takes them)."""
    from kix_cli.learning import settings as run_settings

    changing = {k: v for k, v in settings.items() if k in RESUMABLE_SETTINGS}
    kept = {k: v for k, v in settings.items() if k not in changing}
    contradicting = run_settings.differences(config, kept)
    if contradicting:
        raise RunRequestError(
            f"--resume {resume} keeps its run's settings; these contradict it: "
            + "; ".join(contradicting)
            + " (only frames and pretrain_frames may change)"
        )
    return run_settings.check_config(run_settings.apply_settings(config, changing))


def _check_resumed_config(asked: TrainConfig, stored: TrainConfig, resume: Path) -> None:
    """A resumed run's config is its checkpoint's but for its length."""
    mine, theirs = asked.to_dict(), stored.to_dict()
    contradicting = []
    for key, current in theirs.items():
        value = mine.get(key)
        if key in RESUMABLE_SETTINGS or value == current:
            continue
        if isinstance(current, dict) and isinstance(value, dict):
            contradicting += [
                f"{key}.{sub}={value.get(sub)!r} (checkpoint: {old!r})"
                for sub, old in current.items()
                if value.get(sub) != old
            ]
        else:
            contradicting.append(f"{key}={value!r} (checkpoint: {current!r})")
    if contradicting:
        raise RunRequestError(
            f"--resume {resume} keeps its run's settings; these contradict it: "
            + "; ".join(contradicting)
            + " (only frames and pretrain_frames may change)"
        )


def check_resume_target(resume: Path, out: Path) -> None:
    """``--resume A --out B`` may write B only when B is A or does not exist yet."""
    if out.exists() and not (resume.exists() and os.path.samefile(resume, out)):
        raise OutputExistsError(
            f"{out} exists; --resume {resume} writes to --out, so give a new file "
            f"or leave --out out to continue in {resume}"
        )


def _check_work_left(run: TrainingRun, resume: Path, frames_typed: bool) -> None:
    """Refuse a resume that asks for no more frames than its checkpoint has: it would
    train nothing and write nothing."""
    finished = run.finished_stages()
    if finished is None:
        return
    stage = "meta" if "meta" in finished else "base" if "base" in finished else None
    if stage is None:
        raise RunRequestError(
            f"{resume} has finished its skill pretraining (--stage skills): nothing is "
            "left to train"
        )
    done = finished[stage]
    frames = run.config.frames
    asked = f"--frames {frames:,}" if frames_typed else f"frames {frames:,}"
    what = "frames" if stage == "base" else "meta-stage frames"
    raise RunRequestError(
        f"{resume} already has {done:,} {what}; {asked} asks for no more, so there is "
        f"nothing to train (give --frames above {done:,})"
    )


# ----------------------------------------------------------------- the checks
def check_ray_collectors(config: TrainConfig, resumed: Path | None = None) -> None:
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
        raise RayUnavailableError(
            f"{asked} collects in Ray actors and needs Ray: {INSTALL_HINT}"
        ) from None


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
    from kix_cli.envs.catalog import make_minigrid

    env = make_minigrid(env_id, "--env")
    if agent == "base" or registry is None:
        return
    targets = {
        kind
        for name in variant_skills(registry, agent)
        for kind in registry.get(name).skill.applies_to
    }
    present = object_types(env) - {"wall", "floor", "empty", "unseen"}
    if not present & targets:
        have = ", ".join(sorted(present)) or "none"
        raise RunRequestError(
            f"--env {env_id}: no {agent} skill can ever apply there (its objects: {have}; "
            f"the skills target {', '.join(sorted(targets))}); train --agent base on it"
        )


def check_skills_installed(names: list[str], registry: SkillRegistry, where: str) -> None:
    """Every skill a checkpoint needs comes from an installed plugin
    (:class:`~kix_cli.agent.AgentError` otherwise)."""
    from kix_cli.agent import require_skills

    require_skills(names, registry, where)


def _reworded(error: UserError, message: str) -> UserError:
    """``error`` (its class and exit code kept) saying ``message``."""
    reworded = copy.copy(error)
    reworded.args = (message,)
    return reworded


def _lock_output(held: contextlib.ExitStack, out: Path, holder: str, new: bool) -> None:
    """Take ``out``'s lock until ``held`` closes. A new run's ``out`` must still not
    exist once the lock is held: a run that finished meanwhile is not overwritten."""
    from kix_cli.runlock import output_lock

    try:
        held.enter_context(output_lock(out, holder))
    except OSError as error:  # OutputLockedError is no OSError: it passes as it is
        reason = error.strerror or type(error).__name__
        raise RunRequestError(
            f"--out {out}: cannot create its lock file ({reason}); choose another path"
        ) from None
    if new and out.exists():
        raise _exists(out)


def _exists(out: Path) -> OutputExistsError:
    return OutputExistsError(
        f"{out} exists; pass --resume {out} to continue it or --out for a new file"
    )


def _read_source(name: str | Path, flag: str, registry: SkillRegistry | None, agent: str) -> Any:
    """The checkpoint ``--skills-from`` or ``--init-from`` names (a path, a bundled
    checkpoint's name, or for skills ``bundled``)."""
    from kix_registry.weights import WeightsError

    from kix_cli.checkpoints import resolve_checkpoint

    try:
        if flag == "--skills-from" and str(name) == BUNDLED:
            return bundled_skills_checkpoint(agent, registry)
        return load_for_resume(resolve_checkpoint(name))
    except (CheckpointError, WeightsError) as error:
        raise _reworded(error, f"cannot read {flag}: {error}") from None


# ------------------------------------------------------------------ the start
@contextlib.contextmanager
def start_run(request: RunRequest) -> Iterator[TrainingRun]:
    """The run ``request`` asks for, ready to :meth:`~TrainingRun.run`, with its
    output locked until the block ends. Every rule of starting a run is checked
    here, in this order, before anything is written but the lock file."""
    from kix_cli.learning.settings import check_config

    config, out, resume = request.config, Path(request.out), request.resume
    check_config(config)  # every setting in its range, the seed included
    ckpt = None
    if resume is not None:
        ckpt, stored = read_resumed(resume)
        _check_resumed_config(config, stored, resume)
        check_resume_target(resume, out)
    elif out.exists():
        raise _exists(out)
    if out.suffix != ".ckpt":
        raise RunRequestError(f"--out must end in .ckpt, got {out}")
    check_ray_collectors(config, resume)
    check_output(out)  # kix_cli.runlock
    registry = None
    if config.agent != "base":
        if request.load_registry is not None:
            registry = request.load_registry()
        else:
            from kix_registry.manager import discover

            registry = discover()
    if ckpt is None:
        check_env(config.env, config.agent, registry)
    elif registry is not None:
        check_skills_installed(ckpt.skill_names(), registry, str(resume))
    with contextlib.ExitStack() as held:
        _lock_output(held, out, request.holder, new=ckpt is None)
        run = TrainingRun(
            config,
            out,
            registry=registry,
            save_every_s=request.save_every_s,
            threads=request.threads,
            backend=request.backend,
            ray_address=request.ray_address,
        )
        if ckpt is not None and resume is not None:
            run.restore(ckpt)
            _check_work_left(run, resume, request.frames_typed)
            run.carry_metrics(resume.with_suffix(".csv"))
        if request.skills_from is not None:
            assert registry is not None  # a KIX agent (__post_init__)
            source = request.skills or _read_source(
                request.skills_from, "--skills-from", registry, config.agent
            )
            # A skill whose plugin is missing or broken would silently be left out.
            check_skills_installed(source.skill_names(), registry, str(request.skills_from))
            run.adopt_skills(source, str(request.skills_from))
        if request.init_from is not None:
            assert registry is not None
            source = _read_source(request.init_from, "--init-from", registry, config.agent)
            check_skills_installed(source.skill_names(), registry, str(request.init_from))
            run.adopt_networks(source, str(request.init_from))
        yield run
