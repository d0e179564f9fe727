"""The stages of a training run, one loop for all of them.

* ``skills``: each skill is pretrained with PPO on procedurally generated scenes
  (:mod:`kix_cli.envs.scenes`) for ``pretrain_frames`` frames, or until its recent
  success reaches ``pretrain_target``, then measured on ``pretrain_eval_episodes``
  fresh scenes (:func:`pretrain_skill`);
* ``meta``: the meta-policy learns on the task with the skills frozen, or fine-tuned
  with ``finetune_skills`` (:func:`run_meta`);
* BASE has a single stage on the task (:func:`run_base`).

Each runs :func:`stage_loop`: train, count, log, report progress, checkpoint when due.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from kix_registry import Skill

from kix_cli.envs.catalog import make_task_envs
from kix_cli.learning.rollouts import OverlappedRollouts
from kix_cli.learning.workers import split_evenly, usable_workers


class StageHost(Protocol):
    """What a stage needs of its run (:class:`kix_cli.training.run.TrainingRun`)."""

    config: Any
    counters: Any
    modules: dict[str, torch.nn.Module]
    skill_objects: dict[str, Skill]
    last_stats: dict[str, float]
    timed_out: bool
    on_progress: Callable[[StageProgress], None]

    def optimizer(self, module: str, lr: float) -> torch.optim.Optimizer: ...
    def stream_seed(self, offset: int) -> int: ...
    def log(self, stage: str, frames: int, metrics: dict[str, float]) -> None: ...
    def save(self) -> None: ...
    def maybe_save(self) -> None: ...
    def out_of_time(self) -> bool: ...


@dataclass
class StageProgress:
    """What the progress display shows."""

    stage: str
    frames: int
    total: int
    fps: float
    stats: dict[str, float]


def pretrain_skill(run: StageHost, name: str) -> None:
    from kix_cli.envs.scenes import SkillSceneEnv
    from kix_cli.learning.flat import FlatPPO

    config = run.config
    done = run.counters.stage_frames["skills"].get(name, 0)
    if done >= config.pretrain_frames or name in run.counters.skill_success:
        return
    skill = run.skill_objects[name]
    module = run.modules[f"skill/{name}"]
    envs = [
        SkillSceneEnv(skill, config.agent, shaped=config.shaped_skill_reward)
        for _ in range(config.envs)
    ]
    trainer = FlatPPO(
        envs,
        module,
        config.skill_ppo,
        config.exp_size,
        run.stream_seed(1),
        optimizer=run.optimizer(f"skill/{name}", config.skill_ppo.lr),
        workers=config.rollout_workers,
        overlap=config.overlap_rollouts,
    )
    try:
        _pretrain_loop(run, name, trainer, done)
    finally:
        trainer.close()
    if run.timed_out:  # a timed measurement, not a finished pretraining
        return
    rate = evaluate_skill(module, skill, config.agent, config.pretrain_eval_episodes, config.seed)
    run.counters.skill_success[name] = rate
    run.log(f"skills/{name}", run.counters.frames, {"eval/success_rate": rate})
    run.save()


def _pretrain_loop(run: StageHost, name: str, trainer: Any, done: int) -> None:
    config = run.config

    def record(total: int, step: int) -> None:
        run.counters.stage_frames["skills"][name] = total

    def reached_target() -> bool:
        window = trainer.stats
        return (
            len(window.successes) == window.successes.maxlen
            and run.last_stats["success_rate"] >= config.pretrain_target
        )

    # Scene episodes are not the task's: they do not count as the run's episodes.
    stage_loop(
        run, f"skills/{name}", trainer, config.pretrain_frames, done, record, reached_target, False
    )


def stage_loop(
    run: StageHost,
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
        run.counters.frames += step
        if count_episodes:
            run.counters.episodes += trainer.stats.episodes - episodes_before
        run.counters.updates += 1
        record(done, step)
        run.last_stats = {k.split("/", 1)[1]: v for k, v in logs.items() if "charts/" in k}
        fps = (done - frames0) / max(time.monotonic() - start, 1e-9)
        run.log(stage, run.counters.frames, {**logs, "charts/fps": fps})
        run.on_progress(StageProgress(stage, done, total, fps, run.last_stats))
        run.maybe_save()
        if run.out_of_time():
            run.timed_out = True
            break
        if finished():
            break


def run_meta(run: StageHost) -> None:
    from kix_cli.agent import KixAgent
    from kix_cli.interaction.recommender import Recommender
    from kix_cli.learning.kix import KixTrainer, MetaLearner, SkillLearner

    config = run.config
    done = run.counters.stage_frames["meta"]
    if done >= config.frames:
        return
    skills = run.skill_objects
    policies = {name: run.modules[f"skill/{name}"] for name in skills}
    envs = make_task_envs(config.env, config.envs, config.reference_obs)

    agent = KixAgent(config.agent, config, run.modules["meta"], skills, policies)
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
            run.stream_seed(3),
            optimizer=run.optimizer("meta", config.meta_ppo.lr),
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
                    run.stream_seed(4),
                    optimizer=run.optimizer(f"skill/{name}", config.skill_ppo.lr),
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
            run.stream_seed(2) + 104_729 * stream,
            recommender=recommender,
            policies=acting,
            record_segments=lambda name: config.finetune_skills,
        )
        return KixTrainer(runner, *learners_for(recommender, acting, len(part)), helpers)

    recommender = recommender_for(run.modules["meta"])
    if config.overlap_rollouts:
        # Every environment runs in the rollout process, with copies of the
        # networks that the trainer refreshes between batches.
        acting_meta = copy.deepcopy(run.modules["meta"])
        acting = {name: copy.deepcopy(module) for name, module in policies.items()}
        helper = trainer_for(envs, 0, recommender_for(acting_meta), acting)
        pairs = [(run.modules["meta"], acting_meta)]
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
        _meta_loop(run, trainer, done)
    finally:
        trainer.close()


def _meta_loop(run: StageHost, trainer: Any, done: int) -> None:
    config = run.config
    finetune = run.counters.finetune_frames

    def record(total: int, step: int) -> None:
        run.counters.stage_frames["meta"] = total
        if config.finetune_skills:
            for name in run.skill_objects:
                finetune[name] = finetune.get(name, 0) + step

    stage_loop(run, "meta", trainer, config.frames, done, record)


def run_base(run: StageHost) -> None:
    from kix_cli.learning.flat import FlatPPO, ImageObservation

    config = run.config
    done = run.counters.stage_frames["base"]
    if done >= config.frames:
        return
    tasks = make_task_envs(config.env, config.envs, config.reference_obs)
    envs = [ImageObservation(env) for env in tasks]
    trainer = FlatPPO(
        envs,
        run.modules["base"],
        config.skill_ppo,
        config.exp_size,
        run.stream_seed(5),
        optimizer=run.optimizer("base", config.skill_ppo.lr),
        workers=config.rollout_workers,
        overlap=config.overlap_rollouts,
    )
    try:
        _base_loop(run, trainer, done)
    finally:
        trainer.close()


def _base_loop(run: StageHost, trainer: Any, done: int) -> None:
    def record(total: int, step: int) -> None:
        run.counters.stage_frames["base"] = total

    stage_loop(run, "base", trainer, run.config.frames, done, record)


def evaluate_skill(
    policy: torch.nn.Module, skill: Skill, variant: str, episodes: int, seed: int
) -> float:
    """Success rate of a skill policy (sampling its actions) on fresh scenes."""
    from kix_cli.envs.scenes import SkillSceneEnv
    from kix_cli.execution.episodes import PlayedEpisode, play_episodes

    if episodes <= 0:
        return float("nan")
    envs = [SkillSceneEnv(skill, variant) for _ in range(min(16, episodes))]
    first = 10_000_000 + seed * 10_007
    outcomes: list[bool] = []

    def logits_of(obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return policy(torch.from_numpy(obs))[0].numpy()

    def on_end(episode: PlayedEpisode) -> None:
        outcomes.append(bool(episode.info.get("success")))

    generator = torch.Generator().manual_seed(seed + 99_991)
    play_episodes(envs, logits_of, range(first, first + episodes), on_end, generator)
    return sum(outcomes) / len(outcomes)
