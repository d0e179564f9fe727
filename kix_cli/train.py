"""``kix train``: build the networks, run the stages, save checkpoints and metrics.

Stages (``TrainConfig.stage``):

* ``skills``: each skill is pretrained with PPO on procedurally generated scenes
  (:mod:`kix_cli.envs.scenes`) for ``pretrain_frames`` frames, then its success rate
  is measured on ``pretrain_eval_episodes`` fresh scenes;
* ``meta``: the meta-policy learns on the task with the skills frozen (or fine-tuned
  with ``finetune_skills``);
* ``all``: both, in that order. BASE has a single stage on the task.

A checkpoint is written atomically every ``save_every_s`` seconds, at the end of every
stage, at the end of the run and on Ctrl-C. Resuming loads networks, optimisers and
counters and carries on where the counters say; environments restart with seeds
derived from the run seed and the update count, so a resumed run is reproducible,
though not bit-identical to one that never stopped. Metrics go, one row per value, to
``<checkpoint stem>.csv`` beside the checkpoint (columns wall_s, stage, frames,
metric, value).
"""

from __future__ import annotations

import copy
import csv
import io
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from kix_registry import Skill
from kix_registry.manager import SkillRegistry
from kix_registry.policy import PolicySpec
from kix_registry.weights import state_mismatch

from kix_cli.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from kix_cli.envs.catalog import make_task_envs
from kix_cli.learning.config import TrainConfig
from kix_cli.learning.rollouts import OverlappedRollouts
from kix_cli.learning.workers import split_evenly, usable_workers

Logger = Callable[[str, dict[str, Any]], None]


class TrainingError(RuntimeError):
    """A run that cannot start or continue (reported as one line)."""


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


@dataclass
class StageProgress:
    """What the progress display shows."""

    stage: str
    frames: int
    total: int
    fps: float
    stats: dict[str, float]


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
    ) -> None:
        self.config = config
        self.time_limit_s = time_limit_s
        # torch's intra-op threads (``kix bench`` measures one against two). Not part
        # of the config: a run resumed with another count continues the same
        # experiment, only not bit for bit.
        self.threads = threads
        self.out = Path(out)
        self.on_progress = on_progress or (lambda progress: None)
        self.save_every_s = save_every_s
        self.csv_path = self.out.with_suffix(".csv")
        self.counters: dict[str, Any] = {
            "frames": 0,
            "episodes": 0,
            "updates": 0,
            "wall_s": 0.0,
            "stage_frames": {"skills": {}, "meta": 0, "base": 0},
            "skill_success": {},
        }
        self.optimizers: dict[str, torch.optim.Optimizer] = {}
        self.last_stats: dict[str, float] = {}
        self._started = time.monotonic()
        self._last_save = time.monotonic()
        self._wall_before = 0.0
        self._saves = 0
        # Set when a stage loop stopped at the time limit: no later stage starts.
        self.timed_out = False
        # The metrics file is started afresh by a new run's first row; resuming
        # carries over the rows of the checkpoint's frames first (carry_metrics).
        self._csv_started = False
        self.modules: dict[str, torch.nn.Module] = {}
        self.specs: dict[str, dict[str, Any]] = {}
        self.skill_objects: dict[str, Skill] = {}
        self.skills_from: str | None = None
        seed_everything(config.seed)  # before any network is initialised
        if config.agent == "base":
            spec = PolicySpec(config={"in_channels": 3})
            self.modules["base"] = spec.build()
            self.specs["base"] = {"arch": spec.arch, "config": spec.resolved_config()}
            self.meta_names: list[str] = []
        else:
            if registry is None:
                from kix_registry.manager import discover

                registry = discover()
            variant = config.agent
            names = variant_skills(registry, variant)
            if variant == "kix-r" and "reach" not in names:
                raise TrainingError("kix-r needs a 'reach' skill; none is installed")
            builders = registry.builders()
            for name in names:
                skill = registry.get(name).skill
                self.skill_objects[name] = skill
                self.modules[f"skill/{name}"] = skill.policy.build(builders)
                self.specs[f"skill/{name}"] = {
                    "arch": skill.policy.arch,
                    "config": skill.policy.resolved_config(),
                }
            from kix_cli.interaction.recommender import EXPLORE
            from kix_cli.knowledge.metapolicy import META_ARCH, MetaPolicy, MetaPolicyConfig

            self.meta_names = meta_interactions(registry, variant)
            if config.explore_option:
                if EXPLORE in self.meta_names:
                    raise TrainingError(
                        f"a skill plugin is named {EXPLORE!r}, the meta level's own explore "
                        "option; train without --explore-option or rename the skill"
                    )
                self.meta_names = [*self.meta_names, EXPLORE]
            meta_config = MetaPolicyConfig(
                interactions=self.meta_names, relation_features=config.relation_features
            )
            self.modules["meta"] = MetaPolicy(meta_config)
            self.specs["meta"] = {"arch": META_ARCH, "config": meta_config.to_dict()}

    # ----------------------------------------------------------- checkpoints
    def optimizer(self, module: str, lr: float) -> torch.optim.Optimizer:
        """The Adam optimiser of one module, created on first use (or restored).

        Optimisers are keyed ``meta``, ``base`` or ``skill:<name>`` in the checkpoint.
        """
        key = module.replace("/", ":")
        if key not in self.optimizers:
            params = self.modules[module].parameters()
            self.optimizers[key] = torch.optim.Adam(params, lr=lr, eps=1e-5)
        return self.optimizers[key]

    def to_checkpoint(self) -> Checkpoint:
        self.counters["wall_s"] = self._wall_before + time.monotonic() - self._started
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
        extra = {"skills_from": self.skills_from} if self.skills_from else {}
        return Checkpoint(
            extra=extra,
            agent=self.config.agent,
            env=self.config.env,
            config=self.config.to_dict(),
            counters=dict(self.counters),
            modules={k: m.state_dict() for k, m in self.modules.items()},
            module_specs=self.specs,
            skills=skills,
            optimizers={k: o.state_dict() for k, o in self.optimizers.items()},
        )

    def _skill_frames(self, name: str) -> int:
        frames = self.counters["stage_frames"]["skills"].get(name, 0)
        frames += self.counters.get("inherited_skill_frames", {}).get(name, 0)
        if self.config.finetune_skills:
            frames += self.counters.get("finetune_frames", {}).get(name, 0)
        return frames

    def _trained_on(self, name: str) -> str:
        parts = []
        origin = self.counters.get("inherited_trained_on", {}).get(name)
        if origin:
            parts.append(f"{origin} (from {Path(self.skills_from or '').name})")
        if self.counters["stage_frames"]["skills"].get(name):
            parts.append("kix scenes")
        if self.config.finetune_skills and self.counters.get("finetune_frames", {}).get(name):
            parts.append(self.config.env)
        return " + ".join(parts)

    def save(self) -> None:
        save_checkpoint(self.out, self.to_checkpoint())
        self._last_save = time.monotonic()
        self._saves += 1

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
            inherited = self.counters.setdefault("inherited_skill_frames", {})
            inherited[name] = int(ckpt.skills[name].get("frames", 0))
            origin = self.counters.setdefault("inherited_trained_on", {})
            origin[name] = ckpt.skills[name].get("trained_on") or "unknown"
            rate = ckpt.counters.get("skill_success", {}).get(name)
            self.counters["skill_success"][name] = rate if rate is not None else float("nan")
            adopted.append(name)
        self.skills_from = source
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
                self.optimizer(module, lr).load_state_dict(state)
        self.counters.update(ckpt.counters)
        self.skills_from = ckpt.extra.get("skills_from")
        self._wall_before = float(self.counters.get("wall_s", 0.0))

    # --------------------------------------------------------------- metrics
    def carry_metrics(self, source: Path) -> None:
        """Start the metrics file from ``source``'s rows (the resumed run's), dropping
        those past the checkpoint's frame count, which a crash after the last save
        left behind and the resumed run logs again, and any cut-off last row."""
        from kix_registry.weights import atomic_write

        if not source.exists():
            return
        frames = int(self.counters["frames"])
        kept = []
        with source.open(newline="") as handle:
            for row in csv.reader(handle):
                if len(row) != 5 or row[0] == "wall_s":
                    continue
                try:
                    if int(row[2]) <= frames:
                        kept.append(row)
                except ValueError:
                    continue

        def write(handle: Any) -> None:
            text = io.StringIO()
            writer = csv.writer(text)
            writer.writerow(["wall_s", "stage", "frames", "metric", "value"])
            writer.writerows(kept)
            handle.write(text.getvalue().encode())

        atomic_write(self.csv_path, write)
        self._csv_started = True

    def log(self, stage: str, frames: int, metrics: dict[str, float]) -> None:
        new = not self._csv_started
        self._csv_started = True
        wall = round(self._wall_before + time.monotonic() - self._started, 2)
        with self.csv_path.open("w" if new else "a", newline="") as handle:
            writer = csv.writer(handle)
            if new:
                writer.writerow(["wall_s", "stage", "frames", "metric", "value"])
            for key, value in sorted(metrics.items()):
                if isinstance(value, float) and math.isnan(value):
                    continue
                writer.writerow([wall, stage, frames, key, f"{value:.6g}"])

    # ---------------------------------------------------------------- stages
    def run(self) -> dict[str, Any]:
        config = self.config
        seed_everything(config.seed + int(self.counters["updates"]))
        torch.set_num_threads(self.threads)
        updates = int(self.counters["updates"])
        try:
            if config.agent == "base":
                self._run_base()
            else:
                if config.stage in ("all", "skills"):
                    for name in self.skill_objects:
                        self._pretrain_skill(name)
                        if self.timed_out:
                            break
                if config.stage in ("all", "meta") and not self.timed_out:
                    self._run_meta()
        finally:
            # A run that failed before its first update writes nothing, so the same
            # command can simply be run again.
            if self.counters["updates"] > updates or self._saves:
                self.save()
        return self.summary()

    def summary(self) -> dict[str, Any]:
        stats = self.last_stats
        return {
            "ckpt": str(self.out),
            "agent": self.config.agent,
            "env": self.config.env,
            "frames": int(self.counters["frames"]),
            "episodes": int(self.counters["episodes"]),
            "success_rate": _finite(stats.get("success_rate")),
            "mean_return": _finite(stats.get("mean_return")),
            "wall_s": round(float(self.counters["wall_s"]), 1),
            "stage_frames": self.counters["stage_frames"],
            "skill_success": self.counters["skill_success"],
        }

    def _seed(self, offset: int) -> int:
        return self.config.seed * 1_000_003 + 7919 * int(self.counters["updates"]) + offset

    def _pretrain_skill(self, name: str) -> None:
        from kix_cli.envs.scenes import SkillSceneEnv
        from kix_cli.learning.flat import FlatPPO

        config = self.config
        done = self.counters["stage_frames"]["skills"].get(name, 0)
        if done >= config.pretrain_frames or name in self.counters["skill_success"]:
            return
        skill = self.skill_objects[name]
        module = self.modules[f"skill/{name}"]
        envs = [
            SkillSceneEnv(skill, config.agent, shaped=config.shaped_skill_reward)
            for _ in range(config.envs)
        ]
        trainer = FlatPPO(
            envs,
            module,
            config.skill_ppo,
            config.exp_size,
            self._seed(1),
            optimizer=self.optimizer(f"skill/{name}", config.skill_ppo.lr),
            workers=config.rollout_workers,
            overlap=config.overlap_rollouts,
        )
        try:
            self._pretrain_loop(name, trainer, done)
        finally:
            trainer.close()
        if self.timed_out:  # a timed measurement, not a finished pretraining
            return
        rate = evaluate_skill(
            module, skill, config.agent, config.pretrain_eval_episodes, config.seed
        )
        self.counters["skill_success"][name] = rate
        self.log(f"skills/{name}", self.counters["frames"], {"eval/success_rate": rate})
        self.save()

    def _pretrain_loop(self, name: str, trainer: Any, done: int) -> None:
        config = self.config

        def record(total: int, step: int) -> None:
            self.counters["stage_frames"]["skills"][name] = total

        def reached_target() -> bool:
            window = trainer.stats
            return (
                len(window.successes) == window.successes.maxlen
                and self.last_stats["success_rate"] >= config.pretrain_target
            )

        # Scene episodes are not the task's: they do not count as the run's episodes.
        self._stage_loop(
            f"skills/{name}", trainer, config.pretrain_frames, done, record, reached_target, False
        )

    def _stage_loop(
        self,
        stage: str,
        trainer: Any,
        total: int,
        done: int,
        record: Callable[[int, int], None],
        finished: Callable[[], bool] = lambda: False,
        count_episodes: bool = True,
    ) -> None:
        """Train ``trainer`` (``train_iteration()``, ``frames``, ``stats``) from ``done``
        to ``total`` frames: counters, the CSV row and progress after every update, a
        checkpoint when due; stop early at the time limit or when ``finished()``.
        ``record(done, step)`` keeps the stage's own counters."""
        start = time.monotonic()
        frames0 = done
        while done < total:
            frames_before = trainer.frames
            episodes_before = trainer.stats.episodes
            logs = trainer.train_iteration()
            step = trainer.frames - frames_before
            done += step
            self.counters["frames"] += step
            if count_episodes:
                self.counters["episodes"] += trainer.stats.episodes - episodes_before
            self.counters["updates"] += 1
            record(done, step)
            self.last_stats = {k.split("/", 1)[1]: v for k, v in logs.items() if "charts/" in k}
            fps = (done - frames0) / max(time.monotonic() - start, 1e-9)
            self.log(stage, self.counters["frames"], {**logs, "charts/fps": fps})
            self.on_progress(StageProgress(stage, done, total, fps, self.last_stats))
            self.maybe_save()
            if self.out_of_time():
                self.timed_out = True
                break
            if finished():
                break

    def _run_meta(self) -> None:
        from kix_cli.agent import KixAgent
        from kix_cli.interaction.recommender import Recommender
        from kix_cli.learning.kix import KixTrainer, MetaLearner, SkillLearner

        config = self.config
        done = self.counters["stage_frames"]["meta"]
        if done >= config.frames:
            return
        skills = self.skill_objects
        policies = {name: self.modules[f"skill/{name}"] for name in skills}
        envs = make_task_envs(config.env, config.envs, config.reference_obs)

        agent = KixAgent(config.agent, config, self.modules["meta"], skills, policies)
        recommender_for = agent.recommender

        def learners_for(
            recommender: Recommender, acting: dict[str, torch.nn.Module], n_envs: int
        ) -> tuple[MetaLearner, dict[str, SkillLearner]]:
            meta = MetaLearner(
                recommender,
                config.meta_ppo,
                n_envs,
                # The batch is shared out like the environments.
                round(config.meta_exp_size * config.envs * n_envs / len(envs)),
                self._seed(3),
                optimizer=self.optimizer("meta", config.meta_ppo.lr),
                discount_per_step=config.meta_discount == "steps",
            )
            learners = {}
            if config.finetune_skills:
                for name in skills:
                    learners[name] = SkillLearner(
                        name,
                        acting[name],
                        config.skill_ppo,
                        config.exp_size * config.envs,
                        self._seed(4),
                        optimizer=self.optimizer(f"skill/{name}", config.skill_ppo.lr),
                    )
            return meta, learners

        def trainer_for(
            part: list[Any],
            stream: int,
            recommender: Recommender,
            acting: dict[str, torch.nn.Module],
            helpers: list[KixTrainer] | None = None,
        ) -> KixTrainer:
            # Stream 0 is this process's share; the others run in rollout processes
            # (their learners only gather; this process's optimisers update).
            runner = agent.runner(
                part,
                self._seed(2) + 104_729 * stream,
                recommender=recommender,
                policies=acting,
                record_segments=lambda name: config.finetune_skills,
            )
            return KixTrainer(runner, *learners_for(recommender, acting, len(part)), helpers)

        recommender = recommender_for(self.modules["meta"])
        if config.overlap_rollouts:
            # Every environment runs in the rollout process, with copies of the
            # networks that the trainer refreshes between batches.
            acting_meta = copy.deepcopy(self.modules["meta"])
            acting = {name: copy.deepcopy(module) for name, module in policies.items()}
            helper = trainer_for(envs, 0, recommender_for(acting_meta), acting)
            pairs = [(self.modules["meta"], acting_meta)]
            pairs += [(policies[name], acting[name]) for name in policies]
            overlapped = OverlappedRollouts(pairs, helper.collect_share)
            meta, learners = learners_for(recommender, policies, len(envs))
            trainer = KixTrainer(None, meta, learners, overlapped=overlapped)
        else:
            shares = split_evenly(envs, usable_workers(config.rollout_workers, len(envs)))
            helpers = [
                trainer_for(part, index, recommender, policies)
                for index, part in enumerate(shares[1:], start=1)
            ]
            trainer = trainer_for(shares[0], 0, recommender, policies, helpers)
        try:
            self._meta_loop(trainer, done)
        finally:
            trainer.close()

    def _meta_loop(self, trainer: Any, done: int) -> None:
        config = self.config
        finetune = self.counters.setdefault("finetune_frames", {})

        def record(total: int, step: int) -> None:
            self.counters["stage_frames"]["meta"] = total
            if config.finetune_skills:
                for name in self.skill_objects:
                    finetune[name] = finetune.get(name, 0) + step

        self._stage_loop("meta", trainer, config.frames, done, record)

    def _run_base(self) -> None:
        from kix_cli.learning.flat import FlatPPO, ImageObservation

        config = self.config
        done = self.counters["stage_frames"]["base"]
        if done >= config.frames:
            return
        tasks = make_task_envs(config.env, config.envs, config.reference_obs)
        envs = [ImageObservation(env) for env in tasks]
        trainer = FlatPPO(
            envs,
            self.modules["base"],
            config.skill_ppo,
            config.exp_size,
            self._seed(5),
            optimizer=self.optimizer("base", config.skill_ppo.lr),
            workers=config.rollout_workers,
            overlap=config.overlap_rollouts,
        )
        try:
            self._base_loop(trainer, done)
        finally:
            trainer.close()

    def _base_loop(self, trainer: Any, done: int) -> None:
        def record(total: int, step: int) -> None:
            self.counters["stage_frames"]["base"] = total

        self._stage_loop("base", trainer, self.config.frames, done, record)


def _finite(value: float | None) -> float | None:
    if value is None or not math.isfinite(value):
        return None
    return round(float(value), 4)


def evaluate_skill(
    policy: torch.nn.Module, skill: Skill, variant: str, episodes: int, seed: int
) -> float:
    """Success rate of a skill policy (sampling its actions) on fresh scenes."""
    from kix_cli.envs.scenes import SkillSceneEnv

    if episodes <= 0:
        return float("nan")
    generator = torch.Generator().manual_seed(seed + 99_991)
    batch = min(16, episodes)
    envs = [SkillSceneEnv(skill, variant) for _ in range(batch)]
    obs = [env.reset(seed=10_000_000 + seed * 10_007 + i)[0] for i, env in enumerate(envs)]
    started, successes, finished = batch, 0, 0
    active = list(range(batch))
    while active:
        with torch.no_grad():
            logits, _ = policy(torch.from_numpy(np.stack([obs[i] for i in active])))
            actions = torch.multinomial(logits.softmax(-1), 1, generator=generator).squeeze(-1)
        still = []
        for row, i in enumerate(active):
            o, _, terminated, truncated, info = envs[i].step(int(actions[row]))
            obs[i] = o
            if terminated or truncated:
                finished += 1
                successes += bool(info.get("success"))
                if started < episodes:
                    obs[i] = envs[i].reset(seed=10_000_000 + seed * 10_007 + started)[0]
                    started += 1
                    still.append(i)
            else:
                still.append(i)
        active = still
    return successes / finished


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
