"""One KIX agent: the three levels put together, from a checkpoint or from a run.

:class:`KixAgent` holds what acting needs: the meta-policy (knowledge), the skills'
interaction rules and policies (interaction), and the config that says how the
runner executes them (execution: exploration mode, fail-fast, rewards). Training,
``kix eval``, ``kix render``, ``kix transfer`` and the scripts all build their
:class:`~kix_cli.execution.runner.KixRunner` through :meth:`KixAgent.runner`, so a
switch added to the config reaches every one of them.

Acting needs the environment, not only its observation: a skill's end is judged on
the environment's interaction state (as the paper's interaction policies are), so
the agent acts through a runner that steps the environments itself.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from kix_registry.errors import UserError

from kix_cli.learning.choices import META_POLICIES

if TYPE_CHECKING:
    from kix_registry.manager import SkillRegistry
    from kix_registry.skill import Skill

    from kix_cli.checkpoint import Checkpoint
    from kix_cli.execution.runner import KixRunner
    from kix_cli.interaction.recommender import Recommender
    from kix_cli.learning.config import AgentConfig


#: ``KIX_ENGINE=minigrid`` runs every agent on minigrid's own step instead of the
#: compiled engine (:meth:`KixAgent.compiled_engine_applies`).
ENGINE_ENV = "KIX_ENGINE"


def compiled_engine_enabled() -> bool:
    """False where ``KIX_ENGINE=minigrid`` turns the compiled engine off."""
    return os.environ.get(ENGINE_ENV, "compiled") != "minigrid"


class AgentError(UserError, ValueError):
    """A checkpoint that cannot be made into an agent here (one line): no meta stage,
    a skill that is not installed, weights that do not fit their specs."""


def require_skills(names: list[str], registry: SkillRegistry, where: str) -> None:
    """Every skill ``where`` needs comes from an installed plugin: a missing one would
    silently be left out of the run."""
    for name in names:
        if name not in registry:
            raise AgentError(
                f"{where} needs skill {name!r}, which is not installed "
                f"({missing_skill_reason(name, registry)})"
            )


def missing_skill_reason(name: str, registry: SkillRegistry) -> str:
    """Why skill ``name`` is not installed: the plugins that failed to load (one of
    them may be the one providing it), or else the skills that are installed."""
    broken = [p for p in registry.problems if p.kind == "import-error"]
    named = [p for p in broken if p.plugin == name]  # entry points are named after skills
    if named or broken:
        return "a plugin failed to load: " + "; ".join(str(p) for p in (named or broken))
    installed = ", ".join(e.skill.name for e in registry.ordered()) or "none"
    return f"installed: {installed}"


def _registry_skills(ckpt: Checkpoint, registry: SkillRegistry, where: str) -> dict[str, Any]:
    skills = {}
    for name in ckpt.skill_names():
        if name not in registry:
            raise AgentError(
                f"{where} uses skill {name!r}, which is not installed "
                f"({missing_skill_reason(name, registry)})"
            )
        skills[name] = registry.get(name).skill
    return skills


def _build_from_checkpoint(
    ckpt: Checkpoint, where: str
) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """(meta-policy, skill predicates, skill policies), rebuilt from the checkpoint."""
    from kix_registry.manager import discover

    from kix_cli.networks import build_modules

    check_observations(ckpt, where)
    registry = discover()  # once: it loads every plugin's entry point
    skills = _registry_skills(ckpt, registry, where)
    policies = {}
    for name in ckpt.skill_names():
        spec = ckpt.module_specs.get(f"skill/{name}") or ckpt.skills[name]
        module = build_modules({f"skill/{name}": spec}, registry)[f"skill/{name}"]
        load_state(module, ckpt.skill_state(name), f"skill {name!r}", where)
        policies[name] = module
    meta_spec = ckpt.module_specs.get("meta")
    if meta_spec is None or "meta" not in ckpt.modules:
        raise AgentError(f"{where} has no meta-policy (was its meta stage run?)")
    try:
        meta = build_modules({"meta": meta_spec})["meta"]
    except (TypeError, ValueError) as error:
        raise AgentError(f"{where}: the meta-policy's config is not valid ({error})") from None
    load_state(meta, ckpt.modules["meta"], "the meta-policy", where)
    from kix_cli.interaction.recommender import EXPLORE

    missing = [n for n in meta.config.interactions if n not in skills and n != EXPLORE]
    if missing:
        raise AgentError(f"{where}: the meta-policy acts with {missing[0]!r}, not stored")
    return meta, skills, policies


def check_observations(ckpt: Checkpoint, where: str) -> None:
    """Refuse a checkpoint whose networks read observations of another shape."""
    mismatch = ckpt.observation_mismatch()
    if mismatch:
        raise AgentError(f"{where}: {mismatch}; retrain it with this version of kix")


def load_state(module: torch.nn.Module, state: dict, what: str, where: str) -> None:
    """Load ``state`` into ``module`` strictly, or refuse in one line naming the tensor."""
    from kix_registry.weights import state_mismatch

    # Name the tensor, its module and both shapes (torch's message lists them all).
    mismatch = state_mismatch(module.state_dict(), state)
    if mismatch:
        raise AgentError(f"{where}: {what} does not fit its spec: {mismatch}")
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as error:
        first = str(error).strip().splitlines()[0]
        raise AgentError(f"{where}: {what} does not match its spec ({first})") from None


@dataclass
class KixAgent:
    """A KIX-R or KIX-A agent ready to act."""

    variant: str
    """kix-r (a separate reach skill) or kix-a (reaching inside every skill)."""
    config: AgentConfig
    """What acting needs of the run's config: how the recommender masks and how the
    runner executes (no training setting)."""
    meta: torch.nn.Module
    """The meta-policy over type graphs."""
    skills: Mapping[str, Skill]
    """Each interaction's skill: what it applies to, its success and failure rules."""
    policies: Mapping[str, torch.nn.Module]
    """Each skill's interaction policy."""
    meta_policy: str = "trained"
    """trained (the network decides) or uniform: every decision drawn uniformly among
    the (object, interaction) pairs the masks allow, the control that shows what the
    masks, helpers and skills solve without the meta-policy's knowledge."""

    @classmethod
    def from_checkpoint(
        cls,
        ckpt: Checkpoint | str | Path,
        env: str | None = None,
        reference_obs: bool = False,
        where: str | None = None,
        meta_policy: str = "trained",
        **overrides: Any,
    ) -> KixAgent:
        """Rebuild the agent a checkpoint holds, every network from its stored spec
        (errors are one-line :class:`AgentError`). ``env``
        replaces the environment the config names (what :meth:`task_envs` makes);
        ``overrides`` replace further config fields (``fail_fast=False``: how a lever
        changes a trained agent); ``meta_policy="uniform"`` replaces the meta-policy's
        choices by uniform ones (:attr:`meta_policy`)."""
        from kix_cli.checkpoint import Checkpoint, load_checkpoint
        from kix_cli.learning.config import TrainConfig

        if not isinstance(ckpt, Checkpoint):
            where = where or str(ckpt)
            ckpt = load_checkpoint(ckpt, map_optimizers=False)
        where = where or "the checkpoint"
        if meta_policy not in META_POLICIES:
            known = ", ".join(META_POLICIES)
            raise AgentError(f"unknown meta-policy {meta_policy!r} (known: {known})")
        if ckpt.agent not in ("kix-r", "kix-a"):
            raise AgentError(f"{where} holds a {ckpt.agent} agent, not a KIX one")
        overrides["reference_obs"] = reference_obs
        if env is not None:
            overrides["env"] = env
        config = TrainConfig.from_dict({**ckpt.config, **overrides}).acting()
        meta, skills, policies = _build_from_checkpoint(ckpt, where)
        return cls(ckpt.agent, config, meta, skills, policies, meta_policy)

    def recommender(self, meta: torch.nn.Module | None = None) -> Recommender:
        """The meta level's recommender over ``meta`` (default: the agent's own; a
        rollout process passes its acting copy)."""
        from kix_cli.interaction.recommender import Recommender

        return Recommender.for_skills(
            meta if meta is not None else self.meta,
            self.skills,
            self.config.object_temperature,
            self.config.mask_preconditions,
            uniform=self.meta_policy == "uniform",
        )

    def runner(
        self,
        envs: Sequence[Any],
        seed: int,
        *,
        episode_seeds: Iterator[int] | None = None,
        stop_after_seeds: bool = False,
        recommender: Recommender | None = None,
        policies: Mapping[str, torch.nn.Module] | None = None,
        record_segments: Callable[[str], bool] | None = None,
        greedy: bool = False,
        compiled: bool = False,
        decision_values: bool = True,
    ) -> KixRunner:
        """A runner that plays ``envs`` with this agent, as the config says.

        ``episode_seeds`` gives every episode its own seed (evaluation); without it
        each environment is seeded once and continues its stream (training).
        ``stop_after_seeds`` stops an environment once they run out, instead of
        letting it play unseeded episodes (evaluation, whose seeds are finite).
        ``recommender``/``policies`` replace the agent's own (acting copies in a
        rollout process); ``record_segments`` says which skills' steps to keep for
        fine-tuning; ``greedy`` takes the most likely object, interaction and action
        instead of sampling them (``kix eval --deterministic``); ``compiled`` steps
        them with the compiled engine where it applies
        (:meth:`compiled_engine_applies`), else on minigrid; ``decision_values=False``
        leaves the decisions' state values (PPO's bootstrap) uncomputed (evaluation)."""
        from kix_cli.execution.runner import KixRunner, reference_graphs

        engine: Callable[[list[Any]], Any] | None = None
        if compiled and self.compiled_engine_applies():
            from kix_cli.envs.compiled_step import CompiledGrids  # numba: only when used

            # The runner observes every state it steps into, so the grids need not.
            engine = partial(CompiledGrids, observe_every_state=False)

        return KixRunner(
            list(envs),
            recommender or self.recommender(),
            dict(self.skills),
            dict(policies if policies is not None else self.policies),
            self.variant,
            seed,
            **self.config.runner_options(),
            record_segments=record_segments or (lambda name: False),
            episode_seeds=episode_seeds,
            stop_after_seeds=stop_after_seeds,
            graphs=reference_graphs if self.config.reference_obs else None,
            greedy=greedy,
            engine=engine,
            decision_values=decision_values,
        )

    def compiled_engine_applies(self) -> bool:
        """Can :meth:`runner` step this agent's environments with the compiled
        engine? Its observations are the fast path's (not ``reference_obs``), and
        every skill is a built-in one, whose success and failure tests read the
        snapshot alone; a plugin skill may read the minigrid object, which the
        engine does not keep up to date, so its agent runs on minigrid.
        ``KIX_ENGINE=minigrid`` in the environment turns the engine off (the same
        results, tested; for checking and profiling)."""
        if not compiled_engine_enabled():
            return False
        return not self.config.reference_obs and all(
            type(skill).__module__.startswith("kix_skills.") for skill in self.skills.values()
        )

    def task_envs(self, count: int) -> list[Any]:
        """``count`` environments of the config's task, wrapped as the runner wants."""
        from kix_cli.envs.catalog import make_task_envs

        return make_task_envs(self.config.env, count, self.config.reference_obs)


__all__ = ["KixAgent"]
