"""A ``kix train`` run: networks, optimisers, counters, checkpoints, resume.

:class:`TrainingRun` builds the networks from the config (the installed skills'
policies and the meta-policy, or BASE's CNN), runs the stages
(:mod:`kix_cli.training.stages`) and writes a checkpoint atomically every
``save_every_s`` seconds, at the end of every stage, at the end of the run and on
Ctrl-C. Resuming loads networks, optimisers and :class:`RunCounters` and carries on
where the counters say; environments restart with seeds derived from the run seed
and the update count, so a resumed run is reproducible, though not bit-identical to
one that never stopped. Metrics go to ``<checkpoint stem>.csv`` beside the checkpoint
(:mod:`kix_cli.training.metrics`).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from kix_registry import Skill
from kix_registry.errors import UserError
from kix_registry.manager import SkillRegistry
from kix_registry.policy import PolicySpec
from kix_registry.weights import state_mismatch

from kix_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from kix_cli.execution.gc_tuning import fewer_collections
from kix_cli.frames import skill_finetuning, skill_pretraining
from kix_cli.learning.config import TrainConfig
from kix_cli.learning.ppo import adam, use_foreach
from kix_cli.learning.stats import RunStats
from kix_cli.networks import build_modules
from kix_cli.training import stages
from kix_cli.training.metrics import MetricsFile
from kix_cli.training.stages import StageProgress

Logger = Callable[[str, dict[str, Any]], None]


class TrainingError(UserError, RuntimeError):
    """A run that cannot start or continue (reported as one line, exit code 1 unless
    ``exit_code`` says otherwise)."""

    def __init__(self, message: str, exit_code: int = 1) -> None:
        super().__init__(message)
        self.exit_code = exit_code


def meta_interactions(registry: SkillRegistry, variant: str) -> list[str]:
    """The meta level's action set: the variant's interactions, reach excluded (KIX-R
    runs reach before every interaction rather than as a choice of its own)."""
    return [name for name in registry.interaction_names(variant) if name != "reach"]


def variant_skills(registry: SkillRegistry, variant: str) -> list[str]:
    """Every skill a variant executes (KIX-R includes reach)."""
    return list(registry.interaction_names(variant))


def seed_everything(seed: int) -> None:
    import random

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def _stage_frames() -> dict[str, Any]:
    return {"skills": {}, "meta": 0, "base": 0}


@dataclass
class RunCounters:
    """How far a run has got; stored in its checkpoint as a JSON object."""

    frames: int = 0
    """Environment frames of every stage together."""
    episodes: int = 0
    """Task episodes finished (skill scenes not counted)."""
    updates: int = 0
    """PPO updates of every learner together (reseeds the streams on resume)."""
    wall_s: float = 0.0
    """Wall time spent, across resumes."""
    stage_frames: dict[str, Any] = field(default_factory=_stage_frames)
    """Frames per stage: ``skills`` (per skill), ``meta``, ``base``."""
    skill_success: dict[str, float] = field(default_factory=dict)
    """Each skill's success on fresh scenes after pretraining (or its source's)."""
    inherited_skill_frames: dict[str, int] = field(default_factory=dict)
    """Frames each skill adopted from another run (``--skills-from``) was trained
    for there: its pretraining and its fine-tuning together."""
    inherited_pretrain_frames: dict[str, int] = field(default_factory=dict)
    """Scene frames of pretraining behind each adopted skill (:mod:`kix_cli.frames`)."""
    inherited_finetune_frames: dict[str, int] = field(default_factory=dict)
    """Task frames each adopted skill was fine-tuned on in its source run."""
    inherited_trained_on: dict[str, str] = field(default_factory=dict)
    """Where adopted skills were trained."""
    finetune_frames: dict[str, int] = field(default_factory=dict)
    """Meta-stage frames each skill was fine-tuned for (``finetune_skills``)."""
    inherited_meta_frames: int = 0
    """Meta-stage frames of a meta-policy adopted from another run (``--init-from``),
    its own inherited ones included."""

    # Written only once used, as the checkpoints before this class wrote them.
    _OPTIONAL = (
        "inherited_skill_frames",
        "inherited_pretrain_frames",
        "inherited_finetune_frames",
        "inherited_trained_on",
        "finetune_frames",
        "inherited_meta_frames",
    )

    def to_dict(self) -> dict[str, Any]:
        out = copy.deepcopy(asdict(self))
        for key in self._OPTIONAL:
            if not out[key]:
                del out[key]
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunCounters:
        known = {f.name for f in fields(cls)}
        return cls(**copy.deepcopy({k: v for k, v in data.items() if k in known}))


class TrainingRun:
    """One ``kix train`` run: networks, optimisers, counters and the stage loops."""

    def __init__(
        self,
        config: TrainConfig,
        out: Path,
        registry: SkillRegistry | None = None,
        on_progress: Callable[[StageProgress], None] | None = None,
        save_every_s: float = 120.0,
        time_limit_s: float | None = None,
        threads: int = 1,
        backend: str = "local",
        ray_address: str | None = None,
    ) -> None:
        self.config = config
        # ``--backend`` as asked. The stages do not branch on it: one collector runs
        # in this process, more (``--rollout-workers``, ``--overlap-rollouts``) are
        # Ray actors on this machine or on the cluster at ``ray_address``. Like the
        # thread count, not part of the config: a run may resume on another backend.
        self.backend = backend
        self.ray_address = ray_address
        self.time_limit_s = time_limit_s
        # torch's intra-op threads (``kix bench`` measures one against two). Not part
        # of the config: a run resumed with another count continues the same
        # experiment, only not bit for bit.
        self.threads = threads
        self.out = Path(out)
        self.on_progress = on_progress or (lambda progress: None)
        self.save_every_s = save_every_s
        self.csv_path = self.out.with_suffix(".csv")
        self.metrics = MetricsFile(self.csv_path)
        self.counters = RunCounters()
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self.last_stats: dict[str, float] = {}
        # The running stage's statistics windows (saved with the checkpoint), and the
        # ones a resumed checkpoint carried until their stage starts again.
        self._live_stats: tuple[str, RunStats] | None = None
        self._saved_stats: dict[str, Any] | None = None
        self._started = time.monotonic()
        self._last_save = time.monotonic()
        self._wall_before = 0.0
        self._saves = 0
        # Set when a stage loop stopped at the time limit: no later stage starts.
        self.timed_out = False
        self.modules: dict[str, torch.nn.Module] = {}
        self.specs: dict[str, dict[str, Any]] = {}
        self.skill_objects: dict[str, Skill] = {}
        self.skills_from: str | None = None
        self.init_from: str | None = None
        # The skills adopted from ``skills_from`` or ``init_from`` by this start.
        self.adopted_skills: list[str] = []
        # Networks are built on one torch thread whatever ``threads`` says: the
        # orthogonal initialisation's QR takes about 250 ms a matrix on two threads
        # against 0.25 ms on one, and its result depends on the thread count, so a
        # seed now gives the same initial weights on any machine and for any
        # ``--threads`` (as the Ray actors, which build on one thread, always did).
        # :meth:`run` sets ``threads`` for the updates.
        torch.set_num_threads(1)
        seed_everything(config.seed)  # before any network is initialised
        if config.agent == "base":
            spec = PolicySpec(config={"in_channels": 3})
            self.specs["base"] = {"arch": spec.arch, "config": spec.resolved_config()}
            self.meta_names: list[str] = []
        else:
            if registry is None:
                from kix_registry.manager import discover

                registry = discover()
            stages.curriculum_phases(config)  # an unknown environment fails here, not later
            variant = config.agent
            names = variant_skills(registry, variant)
            if variant == "kix-r" and "reach" not in names:
                raise TrainingError("kix-r needs a 'reach' skill; none is installed")
            unknown = [name for name in config.pretrain_only if name not in names]
            if unknown:
                raise TrainingError(
                    f"--skill {unknown[0]}: no installed {variant} skill is called "
                    f"{unknown[0]!r} (kix skills list shows them)"
                )
            for name in names:
                skill = registry.get(name).skill
                self.skill_objects[name] = skill
                self.specs[f"skill/{name}"] = {
                    "arch": skill.policy.arch,
                    "config": skill.policy.resolved_config(),
                }
            from kix_cli.interaction.recommender import EXPLORE
            from kix_cli.knowledge.metapolicy import META_ARCH, MetaPolicyConfig, edge_width

            self.meta_names = meta_interactions(registry, variant)
            if config.explore_option:
                if EXPLORE in self.meta_names:
                    raise TrainingError(
                        f"a skill plugin is named {EXPLORE!r}, the meta level's own explore "
                        "option; train without --explore-option or rename the skill"
                    )
                self.meta_names = [*self.meta_names, EXPLORE]
            meta_config = MetaPolicyConfig(
                interactions=self.meta_names,
                relation_features=config.relation_features,
                history_features=config.history_features,
                focus_readout=config.focus_readout,
                memory_features=config.object_memory,
                feasibility_head=config.feasibility_head,
                feasibility_object_bias=config.feasibility_object_bias,
                colour_relation=config.colour_relation,
                edge_features=edge_width(config.colour_relation),
            )
            self.specs["meta"] = {"arch": META_ARCH, "config": meta_config.to_dict()}
        # In the specs' order, the skills before the meta-policy: the seed's weights.
        self.modules = build_modules(self.specs, registry)

    # ----------------------------------------------------------- checkpoints
    def optimizer(self, module: str, lr: float) -> torch.optim.Optimizer:
        """The Adam optimiser of one module, created on first use (or restored).

        Optimisers are keyed ``meta``, ``base`` or ``skill:<name>`` in the checkpoint.
        """
        key = module.replace("/", ":")
        if key not in self.optimizers:
            params = self.modules[module].parameters()
            self.optimizers[key] = adam(params, lr)
        return self.optimizers[key]

    def to_checkpoint(self) -> Checkpoint:
        self.counters.wall_s = self._wall_before + time.monotonic() - self._started
        skills = {}
        for name, skill in self.skill_objects.items():
            spec = self.specs[f"skill/{name}"]
            skills[name] = {
                "version": skill.version,
                "variant": self.config.agent,
                "arch": spec["arch"],
                "config": spec["config"],
                "obs_spec": skill.policy.obs_spec(),
                "trained_on": self._trained_on(name),
                "frames": int(self._skill_frames(name)),
            }
        extra: dict[str, Any] = {"skills_from": self.skills_from} if self.skills_from else {}
        if self.init_from:
            extra["init_from"] = self.init_from
        if self._live_stats is not None:
            stage, stats = self._live_stats
            extra["stats"] = {"stage": stage, **stats.to_dict()}
        elif self._saved_stats is not None:
            extra["stats"] = self._saved_stats
        return Checkpoint(
            extra=extra,
            agent=self.config.agent,
            env=self.config.env,
            config=self.config.to_dict(),
            counters=self.counters.to_dict(),
            modules={k: m.state_dict() for k, m in self.modules.items()},
            module_specs=self.specs,
            skills=skills,
            optimizers={k: o.state_dict() for k, o in self.optimizers.items()},
        )

    def _skill_frames(self, name: str) -> int:
        frames = self.counters.stage_frames["skills"].get(name, 0)
        frames += self.counters.inherited_skill_frames.get(name, 0)
        if self.config.finetune_skills:
            frames += self.counters.finetune_frames.get(name, 0)
        return frames

    def _trained_on(self, name: str) -> str:
        parts = []
        origin = self.counters.inherited_trained_on.get(name)
        if origin:
            parts.append(f"{origin} (from {Path(self.skills_from or '').name})")
        if self.counters.stage_frames["skills"].get(name):
            parts.append("kix scenes")
        if self.config.finetune_skills and self.counters.finetune_frames.get(name):
            parts.append(self.config.env)
        return " + ".join(parts)

    def save(self) -> None:
        try:
            save_checkpoint(self.out, self.to_checkpoint())
        except OSError as error:  # atomic: the last checkpoint is still there
            error.filename = error.filename or str(self.out)
            raise
        self._last_save = time.monotonic()
        self._saves += 1

    @property
    def saved(self) -> bool:
        """Whether this run has written its checkpoint at least once."""
        return self._saves > 0

    def finished_stages(self) -> dict[str, int] | None:
        """The frames done per stage when no stage of the config has anything left
        to do (a resumed run asked for no more frames than it has), else None."""
        return stages.finished_stages(self)

    def maybe_save(self) -> None:
        if time.monotonic() - self._last_save >= self.save_every_s:
            self.save()

    def out_of_time(self) -> bool:
        """The run's time limit (``kix bench`` measures this way) has passed. A stage
        loop checks it after each update, so every stage that starts updates once."""
        limit = self.time_limit_s
        return limit is not None and time.monotonic() - self._started >= limit

    def adopt_skills(self, ckpt: Checkpoint, source: str) -> list[str]:
        """Start from another run's skills (same variant): load their weights and skip
        their pretraining. Returns the skills adopted; the others are pretrained."""
        if ckpt.agent != self.config.agent:
            raise TrainingError(
                f"{source} holds {ckpt.agent} skills; this run is {self.config.agent}"
            )
        mismatch = ckpt.observation_mismatch()
        if mismatch:
            raise TrainingError(f"{source}: {mismatch}")
        adopted = []
        for name in self.skill_objects:
            if name not in ckpt.skills:
                continue
            mismatch = state_mismatch(
                self.modules[f"skill/{name}"].state_dict(), ckpt.skill_state(name)
            )
            if mismatch:
                raise TrainingError(f"skill {name!r} in {source} does not match: {mismatch}")
            try:
                self.modules[f"skill/{name}"].load_state_dict(ckpt.skill_state(name), strict=True)
            except RuntimeError as error:
                first = str(error).strip().splitlines()[0]
                raise TrainingError(f"skill {name!r} in {source} does not match: {first}") from None
            frames = int(ckpt.skills[name].get("frames", 0))
            self.counters.inherited_skill_frames[name] = frames
            known = skill_pretraining(ckpt.counters)
            if name in known:  # a run's skill: its counters say what the frames were
                source_finetuned = bool(ckpt.config.get("finetune_skills"))
                pretrained = known[name]
                finetuned = skill_finetuning(ckpt.counters, source_finetuned).get(name, 0)
            else:  # installed or exported weights: their frames, as trained
                pretrained, finetuned = frames, 0
            self.counters.inherited_pretrain_frames[name] = pretrained
            self.counters.inherited_finetune_frames[name] = finetuned
            origin = self.counters.inherited_trained_on
            origin[name] = ckpt.skills[name].get("trained_on") or "unknown"
            rate = ckpt.counters.get("skill_success", {}).get(name)
            self.counters.skill_success[name] = rate if rate is not None else float("nan")
            adopted.append(name)
        self.skills_from = source
        self.adopted_skills = adopted
        return adopted

    def adopt_networks(self, ckpt: Checkpoint, source: str) -> list[str]:
        """Warm start (``--init-from``): the meta-policy and the skills of another run
        of the same agent, to go on training under this run's settings (an explore
        mode, a lever switched on). Optimisers and counters start afresh; the frames
        behind the adopted networks are kept as inherited. Returns the skills adopted."""
        if self.config.agent == "base" or "meta" not in ckpt.modules:
            raise TrainingError(f"{source} has no meta-policy; --init-from needs a KIX run")
        adopted = self.adopt_skills(ckpt, source)
        meta = self.modules["meta"]
        mismatch = state_mismatch(meta.state_dict(), ckpt.modules["meta"])
        if mismatch:
            raise TrainingError(
                f"the meta-policy in {source} does not match this run's: {mismatch} "
                "(its relation and history features must be set as in that run)"
            )
        meta.load_state_dict(ckpt.modules["meta"], strict=True)
        counters = ckpt.counters
        self.counters.inherited_meta_frames = int(
            counters.get("stage_frames", {}).get("meta", 0)
        ) + int(counters.get("inherited_meta_frames", 0))
        self.init_from = source
        return adopted

    def restore(self, ckpt: Checkpoint) -> None:
        """Load networks, optimisers and counters from a checkpoint of this config."""
        missing = sorted(set(self.modules) - set(ckpt.modules))
        if missing:
            raise TrainingError(f"checkpoint lacks module {missing[0]!r}")
        for name, module in self.modules.items():
            # Name the tensor and both shapes, not just torch's first line.
            mismatch = state_mismatch(module.state_dict(), ckpt.modules[name])
            if mismatch:
                raise TrainingError(f"module {name!r} does not match: {mismatch}")
            try:
                module.load_state_dict(ckpt.modules[name], strict=True)
            except RuntimeError as error:
                first = str(error).strip().splitlines()[0]
                raise TrainingError(f"module {name!r} does not match: {first}") from None
        for key, state in ckpt.optimizers.items():
            module = key.replace(":", "/")
            if module in self.modules:
                lr = self.config.meta_ppo.lr if module == "meta" else self.config.skill_ppo.lr
                optimizer = self.optimizer(module, lr)
                optimizer.load_state_dict(state)
                use_foreach(optimizer)
        self.counters = RunCounters.from_dict(ckpt.counters)
        self.skills_from = ckpt.extra.get("skills_from")
        self.init_from = ckpt.extra.get("init_from")
        saved = ckpt.extra.get("stats")
        self._saved_stats = saved if isinstance(saved, dict) else None
        self._wall_before = float(self.counters.wall_s)

    def track_stats(self, stage: str, stats: RunStats) -> None:
        """Save ``stats``' windows with every checkpoint from now on. Resumed into the
        stage it was saved in, the run first fills them from the checkpoint, so its
        success figures continue over the same recent episodes. A checkpoint written
        before this feature carries none: the windows then start empty, as before."""
        saved, self._saved_stats = self._saved_stats, None
        if saved is not None and saved.get("stage") == stage:
            try:
                stats.load_dict(saved)
            except ValueError as error:
                raise TrainingError(f"checkpoint {self.out}: {error}") from None
        self._live_stats = (stage, stats)

    # --------------------------------------------------------------- metrics
    def carry_metrics(self, source: Path) -> None:
        """Start the metrics file from ``source``'s rows (the resumed run's) up to the
        checkpoint's frames (:meth:`MetricsFile.carry`)."""
        self.metrics.carry(source, int(self.counters.frames))

    def log(self, stage: str, frames: int, metrics: dict[str, float]) -> None:
        """One CSV row per metric, stamped with the run's wall time."""
        wall = round(self._wall_before + time.monotonic() - self._started, 2)
        self.metrics.log(wall, stage, frames, metrics)

    # ---------------------------------------------------------------- stages
    def run(self) -> dict[str, Any]:
        config = self.config
        seed_everything(config.seed + int(self.counters.updates))
        torch.set_num_threads(self.threads)
        updates = int(self.counters.updates)
        try:
            with fewer_collections():
                self._run_stages()
        finally:
            # A run that failed before its first update writes nothing, so the same
            # command can simply be run again.
            if self.counters.updates > updates or self._saves:
                self.save()
        return self.summary()

    def _run_stages(self) -> None:
        config = self.config
        if config.agent == "base":
            stages.run_base(self)
            return
        if config.stage in ("all", "skills"):
            only = config.pretrain_only
            for name in self.skill_objects:
                if only and name not in only:
                    continue
                stages.pretrain_skill(self, name)
                if self.timed_out:
                    break
        if config.stage in ("all", "meta") and not self.timed_out:
            stages.run_meta(self)

    def summary(self) -> dict[str, Any]:
        stats = self.last_stats
        return {
            "ckpt": str(self.out),
            "agent": self.config.agent,
            "env": self.config.env,
            # The quantity --frames bounds: the meta stage (BASE: its one stage).
            "frames": int(
                self.counters.stage_frames["base" if self.config.agent == "base" else "meta"]
            ),
            "pretrain_frames": int(sum(self.counters.stage_frames["skills"].values())),
            "frames_in_run": int(self.counters.frames),
            "episodes": int(self.counters.episodes),
            "success_rate": _finite(stats.get("success_rate")),
            "mean_return": _finite(stats.get("mean_return")),
            "wall_s": round(float(self.counters.wall_s), 1),
            "stage_frames": self.counters.stage_frames,
            "skill_success": self.counters.skill_success,
        }

    def stream_seed(self, offset: int) -> int:
        """A seed for one of the run's random streams (``offset`` tells them apart),
        new after every update so a resumed run does not replay its streams."""
        return self.config.seed * 1_000_003 + 7919 * int(self.counters.updates) + offset


def _finite(value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), 4)


BUNDLED = "bundled"


def bundled_skills_checkpoint(agent: str, registry: SkillRegistry | None = None) -> Checkpoint:
    """The installed skills' own weights (``$KIX_SKILL_WEIGHTS``, a plugin's folder or
    its bundled files) as a checkpoint that :meth:`TrainingRun.adopt_skills` accepts.
    Skills without weights for ``agent`` are left out (and so get pretrained)."""
    from kix_registry.manager import discover
    from kix_registry.weights import load_weights

    from kix_cli.checkpoint import skill_metadata

    registry = registry or discover()
    ckpt = Checkpoint(agent=agent, env="")
    for name in variant_skills(registry, agent):
        skill = registry.get(name).skill
        ref = skill.weights(agent)
        if ref.path is None:
            continue
        loaded = load_weights(
            ref.path, skill=name, variant=agent, architectures=registry.builders()
        )
        ckpt.modules[f"skill/{name}"] = loaded.module.state_dict()
        ckpt.skills[name] = skill_metadata(loaded.metadata)
    return ckpt


def load_for_resume(path: Path) -> Checkpoint:
    """The checkpoint ``--resume`` names (errors are :class:`CheckpointError`)."""
    return load_checkpoint(path)
