"""kix from Python (notebooks, scripts): train, evaluate, play episodes, list skills.

A thin facade over the library the ``kix`` command runs, so a notebook gets the same
runs and the same numbers without a shell:

* :func:`train` is ``kix train`` (skill pretraining, then the meta stage; the
  checkpoint written atomically, under the same lock on ``out``);
* :func:`evaluate` is ``kix eval`` (the same seeds, episodes and numbers);
* :func:`load_agent` gives an :class:`Agent` that plays gymnasium episodes, whole
  (:meth:`Agent.run_episode`) or one action at a time (:meth:`Agent.reset`, then
  :meth:`Agent.act` while the caller steps the environment);
* :func:`skills` lists the installed interaction skills (``kix skills list``).

Checkpoints are paths or the names of the bundled ones (``kix-r-1dlhb``, see
:mod:`kix_cli.checkpoints`). Errors a user can cause are
:class:`~kix_registry.errors.UserError` subclasses with one-line messages, as on the
command line. See ``docs/api.md``.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from kix_cli.agent import AgentError, KixAgent, check_observations, load_state
from kix_cli.checkpoint import CheckpointNotFoundError, load_checkpoint
from kix_cli.checkpoints import BUNDLED_DIR
from kix_cli.envs.catalog import make_task_envs, resolve_env
from kix_cli.evaluate import PLANNER
from kix_cli.learning.choices import DEFAULT_PRESET, EVAL_ENVS, META_POLICIES
from kix_cli.learning.config import TrainConfig, make_config
from kix_cli.learning.ranges import MAX_SEED

__all__ = [
    "Agent",
    "EnvObservationError",
    "EpisodeResult",
    "EvalResult",
    "SkillInfo",
    "WeightsInfo",
    "evaluate",
    "load_agent",
    "make_env",
    "make_train_config",
    "resolve_checkpoint",
    "skills",
    "train",
    "wrap_env",
]

_OBS_KEYS = frozenset({"image", "object_ids", "carried_id"})


class EnvObservationError(AgentError):
    """An environment an agent cannot act in: not MiniGrid, or (for
    :meth:`Agent.reset`) without kix's observations (the object identities)."""


# ------------------------------------------------------------------ checkpoints
def resolve_checkpoint(ckpt: str | Path) -> Path:
    """The checkpoint file ``ckpt`` names: an existing path, else a bundled
    checkpoint's name (``kix-r-1dlhb``, with or without ``.ckpt``), so notebooks need
    not know where the package is installed."""
    path = Path(ckpt)
    if path.exists():
        return path
    name = path.name if path.suffix == ".ckpt" else f"{path.name}.ckpt"
    bundled = BUNDLED_DIR / name
    if path.parent == Path(".") and bundled.is_file():
        return bundled
    names = ", ".join(p.stem for p in sorted(BUNDLED_DIR.glob("*.ckpt"))) or "none"
    raise CheckpointNotFoundError(
        f"checkpoint {ckpt}: no such file, nor a bundled checkpoint of that name (bundled: {names})"
    )


# ------------------------------------------------------------------- training
def make_train_config(
    config: TrainConfig | Mapping[str, Any] | None = None, **settings: Any
) -> TrainConfig:
    """The :class:`TrainConfig` a run uses, built as ``kix train`` builds it.

    ``config`` is a config (``settings`` then replace its fields) or a mapping of
    settings; mappings and ``settings`` are applied over the preset they name
    (``preset``, default ``"learned"``) and checked like ``--set`` (names, types,
    choices; :class:`~kix_cli.learning.settings.SettingsError` otherwise). PPO
    settings are dotted (``"meta_ppo.lr"``) or nested (``meta_ppo={"lr": 1e-4}``)."""
    from kix_cli.learning.settings import apply_settings, check_config, coerce

    given = config if isinstance(config, Mapping) else {}
    flat = {**_flat_settings(given), **_flat_settings(settings)}
    values = {key: coerce(key, value) for key, value in flat.items()}  # names too
    if isinstance(config, TrainConfig):
        base = config
    else:
        base = make_config(coerce("preset", values.pop("preset", DEFAULT_PRESET)))
    built = apply_settings(base, values)
    return check_config(replace(built, env=resolve_env(built.env)))  # ranges too


def _flat_settings(settings: Mapping[str, Any]) -> dict[str, Any]:
    """Dotted names for nested PPO settings; ``None`` values left out (as
    :func:`~kix_cli.learning.config.make_config` does)."""
    from kix_cli.learning.ppo import PPOConfig

    flat: dict[str, Any] = {}
    for key, value in settings.items():
        if isinstance(value, PPOConfig):
            value = asdict(value)
        if isinstance(value, Mapping):
            flat.update({f"{key}.{sub}": v for sub, v in value.items() if v is not None})
        elif value is not None:
            flat[key] = value
    return flat


def train(
    config: TrainConfig | Mapping[str, Any] | None = None,
    *,
    out: str | Path | None = None,
    resume: str | Path | None = None,
    skills_from: str | Path | None = None,
    init_from: str | Path | None = None,
    progress: bool = False,
    save_every: float = 120.0,
    threads: int = 1,
    **settings: Any,
) -> Path:
    """Train an agent as ``kix train`` does and return its checkpoint.

    KIX runs pretrain each skill on generated scenes, then train the meta stage
    (``stage`` selects one); BASE trains on the task. ``config``/``settings`` as in
    :func:`make_train_config`. ``out`` (default ``runs/<agent>-<env>.ckpt``, as the
    CLI) must not exist yet; it is locked for the run and written atomically every
    ``save_every`` seconds, after each stage, at the end and on Ctrl-C (which then
    propagates), metrics in ``<out>.csv``. ``resume`` (a checkpoint ``kix train`` or
    this function wrote) continues that run, as ``kix train --resume`` does: its
    settings are kept and only ``frames`` and ``pretrain_frames`` may change (any
    other setting given must agree); it writes to ``resume`` unless ``out`` names a
    new file. ``skills_from`` (a checkpoint or ``"bundled"``) starts from those
    skills and skips their pretraining; ``init_from`` (a checkpoint of the same
    agent) starts from all its networks, meta-policy too. ``progress=True`` shows a
    progress bar per stage on stderr."""
    from kix_cli.training.start import (
        RunRequest,
        default_output,
        read_resumed,
        resumed_config,
        start_run,
    )

    if resume is not None:
        resume = Path(resume)
        if isinstance(config, TrainConfig):
            raise ValueError(
                "resume continues its checkpoint's config; give frames= or "
                "pretrain_frames=, not a TrainConfig"
            )
        asked = {**_flat_settings(config or {}), **_flat_settings(settings)}
        if "env" in asked:  # a short name means the gym ID the checkpoint stores
            asked["env"] = resolve_env(asked["env"])
        _, stored = read_resumed(resume)
        config = resumed_config(stored, asked, resume)
        out = resume if out is None else out
    else:
        config = make_train_config(config, **settings)
    request = RunRequest(
        config,
        Path(out) if out is not None else default_output(config),
        resume=resume,
        skills_from=skills_from,
        init_from=init_from,
        load_registry=_registry,
        holder="kix_cli.api.train",
        save_every_s=save_every,
        threads=threads,
    )
    with start_run(request) as run, _progress_bars(run) if progress else contextlib.nullcontext():
        run.run()
    return request.out


def _registry() -> Any:
    """The plugin registry; each plugin it skipped is a warning (as on the CLI)."""
    from kix_registry.manager import discover

    registry = discover()
    for problem in registry.problems:
        warnings.warn(f"skipped {problem}", stacklevel=3)
    return registry


@contextlib.contextmanager
def _progress_bars(run: Any) -> Iterator[None]:
    """One rich bar per stage (frames done of the stage's total) on stderr."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    bars = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:,.0f}/{task.total:,.0f} frames"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
    )
    tasks: dict[str, Any] = {}

    def on_progress(p: Any) -> None:
        if p.stage not in tasks:
            tasks[p.stage] = bars.add_task(p.stage, total=p.total)
        bars.update(tasks[p.stage], completed=p.frames)

    run.on_progress = on_progress
    with bars:
        yield


# ----------------------------------------------------------------- evaluation
@dataclass(frozen=True)
class EvalResult:
    """What ``kix eval`` reports for one agent, with the per-episode values."""

    ckpt: str
    """The checkpoint file (or ``planner``)."""
    agent: str
    """kix-r, kix-a, base or planner."""
    env: str
    """Gymnasium ID of the environment played."""
    seed: int
    """Episode ``i`` was reset with seed ``seed + i``."""
    episodes: int
    success_rate: float
    success_ci95: tuple[float, float]
    """95% Wilson score interval of the success rate."""
    mean_return: float
    returns: tuple[float, ...]
    successes: tuple[bool, ...]
    lengths: tuple[int, ...]
    """Low-level steps of each episode."""
    meta_policy: str | None = None
    """trained or uniform (the control) for KIX agents; None for BASE and the planner."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values (tuples as lists)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def evaluate(
    ckpt: str | Path,
    env: str | None = None,
    episodes: int = 200,
    seed: int = 1_000_000,
    *,
    workers: int | None = 1,
    envs: int = EVAL_ENVS,
    reference_obs: bool = False,
    meta_policy: str = "trained",
    deterministic: bool = False,
) -> EvalResult:
    """Evaluate as ``kix eval --ckpt CKPT --env ENV --episodes N --seed S`` does: the
    same episodes (episode ``i`` reset with ``seed + i``, actions sampled from
    generators seeded per episode) and the same numbers, whatever ``workers`` and
    ``envs`` (environments in lockstep per process). ``deterministic=True`` is
    ``kix eval --deterministic``: the most likely choice at every level, no sampling
    (the planner is unaffected).

    ``workers`` processes split the episodes; ``None`` is all cores, as the CLI. The
    default is this process alone: worker processes are spawned, and spawning from a
    script re-runs it unless its code sits under ``if __name__ == "__main__":``.

    ``ckpt`` is a path, a bundled checkpoint's name or ``"planner"`` (which needs
    ``env``); ``env`` defaults to the one the checkpoint was trained on.
    ``meta_policy="uniform"`` is the control: the checkpoint's agent with every
    decision drawn uniformly among the pairs its masks allow."""
    from kix_cli.evaluate import evaluate_checkpoint, evaluate_planner

    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    _check_seed(seed)
    _check_seed(seed + episodes - 1)
    if meta_policy not in META_POLICIES:
        raise ValueError(f"meta_policy must be one of {', '.join(META_POLICIES)}")
    if str(ckpt) == PLANNER:
        if meta_policy != "trained":
            raise ValueError("the planner has no meta-policy to replace")
        if env is None:
            raise ValueError("the planner needs env=")
        evaluation = evaluate_planner(env, episodes, seed)
    else:
        path = resolve_checkpoint(ckpt)
        cores = workers or os.cpu_count() or 1
        evaluation = evaluate_checkpoint(
            path,
            env,
            episodes,
            seed,
            envs,
            reference_obs,
            cores,
            meta_policy=meta_policy,
            deterministic=deterministic,
        )
    summary = evaluation.summary()
    low, high = summary["success_ci95"]
    return EvalResult(
        ckpt=evaluation.ckpt,
        agent=evaluation.agent,
        env=evaluation.env,
        seed=seed,
        episodes=evaluation.episodes,
        success_rate=summary["success_rate"],
        success_ci95=(low, high),
        mean_return=summary["mean_return"],
        returns=tuple(float(r) for r in evaluation.returns),
        successes=tuple(bool(s) for s in evaluation.successes),
        lengths=tuple(int(n) for n in evaluation.lengths),
        meta_policy=evaluation.meta_policy,
    )


def _check_seed(seed: int) -> None:
    if not 0 <= seed <= MAX_SEED:
        raise ValueError(f"seeds must be between 0 and {MAX_SEED}, got {seed}")


# ------------------------------------------------------------- environments
def make_env(env: str | int, reference_obs: bool = False) -> gym.Env:
    """An environment as kix's agents see it: ``gymnasium.make`` of a task number,
    short name or gymnasium ID, with kix's observations (the view plus per-episode
    object identities), as ``kix eval`` makes them."""
    return make_task_envs(env, 1, reference_obs)[0]  # type: ignore[arg-type]


def wrap_env(env: gym.Env) -> gym.Env:
    """``env`` with kix's observations (:class:`~kix_cli.envs.fast_view.
    FastObservationWrapper`), or ``env`` itself if it already has them. Wrap before
    the first step: identities are given in the order objects are first seen."""
    if _has_kix_observations(env):
        return env
    from kix_cli.envs.fast_view import FastObservationWrapper

    _check_minigrid(env)
    try:
        return FastObservationWrapper(env)
    except ValueError as error:  # e.g. another agent_view_size
        raise EnvObservationError(f"{_describe(env)}: {error}") from None


def _has_kix_observations(env: Any) -> bool:
    space = getattr(env, "observation_space", None)
    return (
        isinstance(space, gym.spaces.Dict)
        and _OBS_KEYS.issubset(space.spaces)
        and callable(getattr(env, "object_of", None))
    )


def _check_minigrid(env: Any) -> None:
    from minigrid.minigrid_env import MiniGridEnv

    if not isinstance(getattr(env, "unwrapped", None), MiniGridEnv):
        raise EnvObservationError(
            f"{_describe(env)} is not a MiniGrid environment; kix agents play MiniGrid "
            "tasks (kix_cli.api.make_env('1dlhb'), or gymnasium.make('KIX/...'))"
        )


def _describe(env: Any) -> str:
    spec = getattr(env, "spec", None)
    return f"env {spec.id}" if spec is not None else f"env {type(env).__name__}"


# ---------------------------------------------------------------------- agents
@dataclass(frozen=True)
class EpisodeResult:
    """How one episode went."""

    seed: int
    """Its reset seed (drawn at random when none was given)."""
    success: bool
    """The environment's goal was reached."""
    episode_return: float
    length: int
    """Low-level steps."""
    actions: tuple[int, ...]
    """Every low-level action, in order (replaying them from the seed replays it)."""
    interactions: int | None
    """Meta decisions carried out (KIX agents; ``None`` for BASE)."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values."""
        return {**asdict(self), "actions": list(self.actions)}


class Agent:
    """A trained agent that plays gymnasium episodes (from :func:`load_agent`).

    Two ways to play. :meth:`run_episode` plays a whole episode. :meth:`reset` binds
    an environment and starts an episode; then :meth:`act` gives each low-level
    action while the caller steps the environment::

        obs = agent.reset(env, seed=0)
        while True:
            obs, reward, terminated, truncated, info = env.step(agent.act(obs))
            if terminated or truncated:
                break

    Acting needs the environment, not only the observation: a KIX skill ends when
    its success predicate holds, and predicates are judged on the environment's
    object state. With the same seed both ways play the same episode; ``kix eval``
    plays episode ``i`` as ``run_episode(env, seed=seed + i)`` does."""

    def __init__(self, agent: str, ckpt: str, trained_on: str) -> None:
        self.agent = agent
        """kix-r, kix-a or base."""
        self.ckpt = ckpt
        """The checkpoint file it was loaded from."""
        self.trained_on = trained_on
        """Gymnasium ID of the environment its checkpoint was trained on."""
        self.seed: int | None = None
        """Reset seed of the episode :meth:`reset` started (``None`` before)."""
        self.deterministic = False
        """Act greedily (the most likely choice at every level) instead of sampling."""

    def __repr__(self) -> str:
        return f"<Agent {self.agent} from {self.ckpt}>"

    def reset(self, env: gym.Env, seed: int | None = None) -> dict[str, Any]:
        """Bind ``env``, reset it with ``seed`` (drawn at random if ``None``; see
        :attr:`seed`) and return its first observation. KIX agents need ``env``
        with kix's observations (:func:`make_env`, :func:`wrap_env`): the caller
        steps it, so the agent cannot wrap it."""
        raise NotImplementedError

    def act(self, obs: dict[str, Any]) -> int:
        """The next low-level action in the bound environment, given the observation
        its last step (or :meth:`reset`) returned. Once the episode has ended, call
        :meth:`reset` before acting again."""
        raise NotImplementedError

    def run_episode(self, env: gym.Env, seed: int | None = None) -> EpisodeResult:
        """Play one whole episode of ``env`` from reset seed ``seed`` (drawn at random
        if ``None``); ``env`` is wrapped with kix's observations if it lacks them, and
        keeps its final state."""
        raise NotImplementedError

    def _unbound(self) -> AgentError:
        return AgentError(f"{self!r} has no environment: call agent.reset(env) before act")


def load_agent(ckpt: str | Path, deterministic: bool = False) -> Agent:
    """The agent a checkpoint holds (a path or a bundled name), every network rebuilt
    from the file (KIX skills' predicates from the installed plugins). A bad file or
    a missing skill is a one-line :class:`~kix_registry.errors.UserError`.
    ``deterministic`` makes it act greedily, as ``kix eval --deterministic``."""
    path = resolve_checkpoint(ckpt)
    where = str(path)
    loaded = load_checkpoint(path, map_optimizers=False)
    if loaded.agent == "base":
        agent: Agent = _BaseAgent(loaded, where)
    else:
        agent = _KixAgent(KixAgent.from_checkpoint(loaded, where=where), where, loaded.env)
    agent.deterministic = bool(deterministic)
    return agent


def _episode_seed(seed: int | None) -> int:
    if seed is None:
        return secrets.randbelow(2**31)
    _check_seed(int(seed))
    return int(seed)


class _OneEpisode(gym.Wrapper):
    """``env`` as one ``run_episode`` plays it: actions recorded; resets after the
    first skipped (a runner resets an environment whose episode ended), so the
    environment keeps its final state. Other attributes are ``env``'s."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[int] = []
        self._last: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        if self._last is not None:
            return self._last, {}
        self._last, info = self.env.reset(**kwargs)
        return self._last, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        self.actions.append(int(action))
        outcome = self.env.step(action)
        self._last = outcome[0]
        return outcome  # type: ignore[return-value]

    def __getattr__(self, name: str) -> Any:
        if name == "env" or name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.env, name)  # object_of and friends of kix's wrappers


class _KixAgent(Agent):
    """A KIX-R or KIX-A agent, played by a one-environment
    :class:`~kix_cli.execution.runner.KixRunner`."""

    # One tick is a recommendation with no step (its skill acts from the next tick)
    # or one step, so an action comes within two ticks.
    _TICKS_PER_ACTION = 2

    def __init__(self, kix: KixAgent, ckpt: str, trained_on: str) -> None:
        super().__init__(kix.variant, ckpt, trained_on)
        self.kix = kix
        """The library's agent (meta-policy, skills, config)."""
        self._runner: Any = None
        self._ticking: Any = None  # the tick whose step the caller is taking

    def reset(self, env: gym.Env, seed: int | None = None) -> dict[str, Any]:
        _check_minigrid(env)
        if not _has_kix_observations(env):
            raise EnvObservationError(
                f"{_describe(env)} lacks kix's observations (object identities); "
                "make it with kix_cli.api.make_env, or wrap it with "
                "kix_cli.api.wrap_env before resetting"
            )
        self.seed = _episode_seed(seed)
        self._ticking = None
        # The runner resets env with the seed and seeds the episode's generators.
        self._runner = self.kix.runner(
            [env], self.seed, episode_seeds=iter([self.seed]), greedy=self.deterministic
        )
        return self._runner.obs[0]

    def act(self, obs: dict[str, Any]) -> int:
        if self._runner is None:
            raise self._unbound()
        if self._ticking is not None:
            # The caller stepped the last action: finish its tick. Reward and the end
            # of the episode are the caller's; the runner acts alike without them.
            ticking, self._ticking = self._ticking, None
            try:
                ticking.send((obs, 0.0, False, False, {}))
            except StopIteration:
                pass
            else:
                raise RuntimeError("the runner stepped one environment twice in a tick")
        for _ in range(self._TICKS_PER_ACTION):
            ticking = self._runner.steps()
            try:
                _, action = next(ticking)
            except StopIteration:
                continue
            self._ticking = ticking
            return int(action)
        raise RuntimeError(f"no action within {self._TICKS_PER_ACTION} ticks")

    def run_episode(self, env: gym.Env, seed: int | None = None) -> EpisodeResult:
        seed = _episode_seed(seed)
        played = _OneEpisode(wrap_env(env))
        runner = self.kix.runner(
            [played], seed, episode_seeds=iter([seed]), greedy=self.deterministic
        )
        while True:
            ended = runner.tick().episodes
            if ended:
                record = ended[0]
                return EpisodeResult(
                    seed=seed,
                    success=record.success,
                    episode_return=record.env_return,
                    length=record.length,
                    actions=tuple(played.actions),
                    interactions=record.interactions,
                )


class _BaseAgent(Agent):
    """BASE (flat PPO on the 3-channel view), sampling as ``kix eval`` does: from a
    generator seeded with the episode's seed."""

    def __init__(self, ckpt: Any, where: str) -> None:
        from kix_cli.execution.inference import policy_forward
        from kix_cli.networks import build_modules

        super().__init__("base", where, ckpt.env)
        check_observations(ckpt, where)
        self.policy: torch.nn.Module = build_modules({"base": ckpt.module_specs["base"]})["base"]
        """BASE's CNN actor-critic."""
        load_state(self.policy, ckpt.modules["base"], "the BASE policy", where)
        self._forward = policy_forward(self.policy)
        self._image: Any = None
        self._generator: torch.Generator | None = None

    def _logits(self, batch: np.ndarray) -> np.ndarray:
        from kix_cli.evaluate import greedy_logits

        logits = self._forward(batch)[0]
        return greedy_logits(logits) if self.deterministic else logits

    def reset(self, env: gym.Env, seed: int | None = None) -> dict[str, Any]:
        from kix_cli.learning.flat import ImageObservation

        _check_minigrid(env)
        self.seed = _episode_seed(seed)
        self._image = ImageObservation(env)  # for its observation(): BASE's input
        self._generator = torch.Generator().manual_seed(self.seed)
        obs, _ = env.reset(seed=self.seed)
        return obs

    def act(self, obs: dict[str, Any]) -> int:
        if self._generator is None:
            raise self._unbound()
        # kix_cli.execution.episodes.play_episodes' sampling, for one environment.
        logits = self._logits(np.stack([self._image.observation(obs)]))
        probs = torch.as_tensor(logits).softmax(-1)
        return int(torch.multinomial(probs[0], 1, generator=self._generator))

    def run_episode(self, env: gym.Env, seed: int | None = None) -> EpisodeResult:
        from kix_cli.execution.episodes import PlayedEpisode, play_episodes
        from kix_cli.learning.flat import ImageObservation

        _check_minigrid(env)
        seed = _episode_seed(seed)
        played = _OneEpisode(env)
        ended: list[PlayedEpisode] = []
        play_episodes([ImageObservation(played)], self._logits, [seed], ended.append)
        (episode,) = ended
        return EpisodeResult(
            seed=seed,
            success=bool(episode.terminated and episode.last_reward > 0),  # as kix eval
            episode_return=float(episode.episode_return),
            length=int(episode.length),
            actions=tuple(played.actions),
            interactions=None,
        )


# ---------------------------------------------------------------------- skills
@dataclass(frozen=True)
class WeightsInfo:
    """Where a skill's weights for one agent variant come from."""

    source: str
    """``path`` ($KIX_SKILL_WEIGHTS or the plugin's weights folder), ``bundled`` (the
    plugin's package data) or ``untrained``."""
    path: Path | None
    trained_on: str | None
    frames: int | None
    error: str | None = None
    """Why the file's metadata could not be read, if it could not."""


@dataclass(frozen=True)
class SkillInfo:
    """An installed interaction skill, as ``kix skills list`` shows it."""

    name: str
    version: str
    distribution: str
    """The installed package that provides it."""
    plugin: str
    """Its ``kix.skills`` entry point."""
    description: str
    variants: tuple[str, ...]
    """Agent variants that use it (KIX-A has no reach)."""
    applies_to: tuple[str, ...]
    """Object types it can target."""
    weights: Mapping[str, WeightsInfo]
    """Per variant of :attr:`variants`: where its weights come from."""

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        out["variants"], out["applies_to"] = list(self.variants), list(self.applies_to)
        out["weights"] = {
            variant: {**asdict(info), "path": info.path and str(info.path)}
            for variant, info in self.weights.items()
        }
        return out


def skills() -> list[SkillInfo]:
    """The installed skills, in the registry's order (the meta level's action order).
    Plugins that failed to load are skipped with a warning; two plugins registering
    one name is a :class:`~kix_registry.manager.PluginError`."""
    return [
        SkillInfo(
            name=entry.skill.name,
            version=entry.skill.version,
            distribution=entry.distribution,
            plugin=entry.plugin,
            description=entry.skill.description,
            variants=tuple(entry.skill.variants),
            applies_to=tuple(entry.skill.applies_to),
            weights=MappingProxyType(
                {v: _weights_info(entry.skill, v) for v in entry.skill.variants}
            ),
        )
        for entry in _registry()
    ]


def _weights_info(skill: Any, variant: str) -> WeightsInfo:
    from kix_registry.weights import WeightsError, read_metadata

    ref = skill.weights(variant)
    if ref.path is None:
        return WeightsInfo(ref.source, None, None, None)
    try:
        metadata = read_metadata(ref.path, skill=skill.name)
    except WeightsError as error:
        return WeightsInfo(ref.source, ref.path, None, None, str(error))
    return WeightsInfo(ref.source, ref.path, metadata.trained_on or None, metadata.frames)
