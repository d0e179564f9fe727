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

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
from kix_registry import Skill

from kix_cli.envs.catalog import make_task_envs, resolve_env
from kix_cli.learning.rollouts import ray_collectors, split_evenly, usable_workers
from kix_cli.metric_names import current_name


class StageHost(Protocol):
    """What a stage needs of its run (:class:`kix_cli.training.run.TrainingRun`)."""

    config: Any
    counters: Any
    ray_address: str | None
    modules: dict[str, torch.nn.Module]
    specs: dict[str, dict[str, Any]]
    skill_objects: dict[str, Skill]
    last_stats: dict[str, float]
    timed_out: bool
    on_progress: Callable[[StageProgress], None]

    def optimizer(self, module: str, lr: float) -> torch.optim.Optimizer: ...
    def track_stats(self, stage: str, stats: Any) -> None: ...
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


def skill_pretrained(run: StageHost, name: str) -> bool:
    """Skill ``name``'s pretraining has nothing left to do: its frames are spent or
    its success was measured."""
    done = run.counters.stage_frames["skills"].get(name, 0)
    return done >= run.config.pretrain_frames or name in run.counters.skill_success


def finished_stages(run: StageHost) -> dict[str, int] | None:
    """The frames each stage of the config has done, when none of them has anything
    left to do (``skills/<name>``, ``meta``, ``base``); None when some stage would
    train. A resumed run with nothing left would write nothing."""
    config, counters = run.config, run.counters
    if config.agent == "base":
        done = counters.stage_frames["base"]
        return {"base": done} if done >= config.frames else None
    finished = {}
    if config.stage in ("all", "skills"):
        for name in run.skill_objects:
            if not skill_pretrained(run, name):
                return None
            finished[f"skills/{name}"] = counters.stage_frames["skills"].get(name, 0)
    if config.stage in ("all", "meta"):
        if counters.stage_frames["meta"] < config.frames:
            return None
        finished["meta"] = counters.stage_frames["meta"]
    return finished


def pretrain_skill(run: StageHost, name: str) -> None:
    from kix_cli.envs.scenes import SkillSceneEnv
    from kix_cli.learning.flat import FlatPPO

    config = run.config
    if skill_pretrained(run, name):
        return
    done = run.counters.stage_frames["skills"].get(name, 0)
    skill = run.skill_objects[name]
    module = run.modules[f"skill/{name}"]
    seed = run.stream_seed(1)
    count = _own_envs(config)
    envs = [
        SkillSceneEnv(skill, config.agent, shaped=config.shaped_skill_reward) for _ in range(count)
    ]
    trainer = FlatPPO(
        envs,
        module,
        config.skill_ppo,
        config.exp_size,
        seed,
        optimizer=run.optimizer(f"skill/{name}", config.skill_ppo.lr),
        engine=scene_engine(envs),
        **_ray_flat_rollouts(run, f"skill/{name}", seed),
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


def csv_metrics(logs: dict[str, float], sps: float, trainer: Any) -> dict[str, float]:
    """One update's CSV row: the learner's logs under CleanRL's names, frames per
    second as ``charts/SPS`` and the learning rate as ``charts/learning_rate``."""
    row = {current_name(key): value for key, value in logs.items()}
    row["charts/SPS"] = sps
    optimizer = getattr(trainer, "optimizer", None)
    if optimizer is not None:
        row["charts/learning_rate"] = float(optimizer.param_groups[0]["lr"])
    return row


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
    run.track_stats(stage, trainer.stats)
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
        run.log(stage, run.counters.frames, csv_metrics(logs, fps, trainer))
        run.on_progress(StageProgress(stage, done, total, fps, run.last_stats))
        run.maybe_save()
        if run.out_of_time():
            run.timed_out = True
            break
        if finished():
            break


def share_learners(
    config: Any,
    recommender: Any,
    acting: dict[str, torch.nn.Module],
    n_envs: int,
    meta_seed: int,
    skill_seed: int,
    optimizer: Callable[[str, float], torch.optim.Optimizer | None] = lambda module, lr: None,
) -> tuple[Any, dict[str, Any]]:
    """The meta learner (and, fine-tuning, the skill learners) of one share of
    ``n_envs`` of the run's environments. In an actor they only gather; ``optimizer``
    gives the driver's optimisers to the learners that update."""
    from kix_cli.learning.kix import MetaLearner, SkillLearner

    meta = MetaLearner(
        recommender,
        config.meta_ppo,
        n_envs,
        # The batch is shared out like the environments.
        round(config.meta_exp_size * n_envs),
        meta_seed,
        optimizer=optimizer("meta", config.meta_ppo.lr),
        discount_per_step=config.meta_discount == "steps",
    )
    learners = {}
    if config.finetune_skills:
        for name in acting:
            learners[name] = SkillLearner(
                name,
                acting[name],
                config.skill_ppo,
                config.exp_size * config.envs,
                skill_seed,
                optimizer=optimizer(f"skill/{name}", config.skill_ppo.lr),
            )
    return meta, learners


def ray_meta_share(
    config: dict[str, Any],
    specs: dict[str, dict[str, Any]],
    count: int,
    runner_seed: int,
    meta_seed: int,
    skill_seed: int,
) -> tuple[Callable[[], Any], dict[str, torch.nn.Module]]:
    """Build one Ray actor's share of the meta stage: ``count`` environments, the
    skills from the installed plugins, networks from ``specs`` (their weights arrive
    with every collection). Module-level, so Ray sends it by name and only plain data
    travels."""
    from kix_registry.manager import discover

    from kix_cli.agent import KixAgent
    from kix_cli.learning.config import TrainConfig
    from kix_cli.learning.kix import KixTrainer
    from kix_cli.networks import build_modules

    run_config = TrainConfig.from_dict(config)
    registry = discover()
    names = [key.split("/", 1)[1] for key in specs if key.startswith("skill/")]
    # The meta-policy first, as the actors always built it (their weights arrive with
    # every collection; the order keeps the torch generator's state after building).
    skill_specs = {f"skill/{name}": specs[f"skill/{name}"] for name in names}
    modules = build_modules({"meta": specs["meta"], **skill_specs}, registry)
    skills = {name: registry.get(name).skill for name in names}
    policies = {name: modules[f"skill/{name}"] for name in names}
    agent = KixAgent(run_config.agent, run_config.acting(), modules["meta"], skills, policies)
    recommender = agent.recommender(modules["meta"])
    runner = agent.runner(
        make_task_envs(run_config.env, count, run_config.reference_obs),
        runner_seed,
        recommender=recommender,
        policies=policies,
        record_segments=lambda name: run_config.finetune_skills,
        compiled=True,
    )
    meta, learners = share_learners(run_config, recommender, policies, count, meta_seed, skill_seed)
    return KixTrainer(runner, meta, learners).collect_share, modules


def _reseed_share(kwargs: dict[str, Any], restart: int) -> dict[str, Any]:
    """A replacement actor's share: new environment seeds, so it does not replay."""
    key = "runner_seed" if "runner_seed" in kwargs else "seed"
    return {**kwargs, key: kwargs[key] + 15_485_863 * restart}


def ray_flat_share(
    config: dict[str, Any],
    specs: dict[str, dict[str, Any]],
    module: str,
    count: int,
    first_env: int,
    stream: int,
    seed: int,
) -> tuple[Callable[[], Any], dict[str, torch.nn.Module]]:
    """One Ray actor's share of skill pretraining (``module`` ``skill/<name>``, on
    scenes) or of BASE (``module`` ``base``, on the task): the
    :class:`~kix_cli.learning.flat.FlatCollector` share this process would collect as
    share ``stream``, environments ``first_env`` onwards."""
    from kix_registry.manager import discover

    from kix_cli.learning.config import TrainConfig
    from kix_cli.learning.flat import FlatCollector, ImageObservation, stream_generator
    from kix_cli.networks import build_modules

    run_config = TrainConfig.from_dict(config)
    registry = discover()
    policy = build_modules({module: specs[module]}, registry)[module]
    if module == "base":
        tasks = make_task_envs(run_config.env, count, run_config.reference_obs)
        envs = [ImageObservation(env) for env in tasks]
    else:
        from kix_cli.envs.scenes import SkillSceneEnv

        skill = registry.get(module.split("/", 1)[1]).skill
        shaped = run_config.shaped_skill_reward
        envs = [SkillSceneEnv(skill, run_config.agent, shaped=shaped) for _ in range(count)]
    # BASE and skill pretraining both train with skill_ppo, as in run_base/pretrain_skill.
    share = FlatCollector(
        envs,
        policy,
        run_config.skill_ppo,
        run_config.exp_size,
        seed,
        stream_generator(seed, stream),
        first_env=first_env,
        engine=base_engine(run_config) if module == "base" else scene_engine(envs),
    )
    return share.collect_share, {module: policy}


def _ray_flat_rollouts(run: StageHost, module: str, seed: int) -> dict[str, Any]:
    """A FlatPPO stage's collectors beyond this process, as FlatPPO keywords: with
    ``--rollout-workers N`` Ray actors for the shares after this process's first
    (``remote``), with ``--overlap-rollouts`` overlapped actors for every share
    (``rollouts``), none with one collector. Shares are cut and seeded the same way
    whichever collects them."""
    config = run.config
    option = ray_collectors(config)
    if option is None:
        return {}
    from kix_cli.learning.ray_rollouts import OverlappedRayRollouts, RayRollouts, require_ray

    require_ray(option)
    counts = [len(part) for part in split_evenly(list(range(config.envs)), _actors(config))]
    firsts = np.cumsum([0, *counts[:-1]]).tolist()
    shares = [
        {
            "config": config.to_dict(),
            "specs": run.specs,
            "module": module,
            "count": count,
            "first_env": int(first),
            "stream": stream,
            "seed": seed,
        }
        for stream, (count, first) in enumerate(zip(counts, firsts))
    ]
    learner = {module: run.modules[module]}
    if config.overlap_rollouts:
        rollouts = OverlappedRayRollouts(
            learner, ray_flat_share, shares, _reseed_share, address=run.ray_address
        )
        return {"rollouts": rollouts}

    def remote(local: Callable[[], Any]) -> Any:
        return RayRollouts(
            learner, ray_flat_share, shares[1:], _reseed_share, address=run.ray_address, local=local
        )

    return {"remote": remote}


# Runner seeds of a curriculum's phases are spaced by this (the last phase, ``env``,
# keeps the stream a run without a curriculum has).
PHASE_SEED_STRIDE = 7_919


def curriculum_phases(config: Any) -> list[tuple[str, str, int]]:
    """The meta stage's phases: (stage name, gymnasium ID, the meta frames it ends
    at), the curriculum's environments in order (stage ``meta:NAME``), then ``env``
    (stage ``meta``) up to ``frames``."""
    phases, end = [], 0
    for item in config.curriculum:
        name, _, frames = item.rpartition(":")
        end += int(frames)
        phases.append((f"meta:{name.strip()}", resolve_env(name), end))
    return [*phases, ("meta", config.env, config.frames)]


def run_meta(run: StageHost) -> None:
    from kix_cli.agent import KixAgent
    from kix_cli.learning.kix import KixTrainer

    config = run.config
    done = run.counters.stage_frames["meta"]
    if done >= config.frames:
        return
    skills = run.skill_objects
    policies = {name: run.modules[f"skill/{name}"] for name in skills}
    agent = KixAgent(config.agent, config.acting(), run.modules["meta"], skills, policies)
    recommender = agent.recommender(run.modules["meta"])

    def learners(n_envs: int) -> tuple[Any, dict[str, Any]]:
        """This process's learners, the ones that update (with the run's optimisers)."""
        return share_learners(
            config,
            recommender,
            policies,
            n_envs,
            run.stream_seed(3),
            run.stream_seed(4),
            optimizer=run.optimizer,
        )

    if config.overlap_rollouts:  # every environment in actors, none here
        trainer = KixTrainer(None, *learners(config.envs), rollouts=ray_meta_rollouts(run, None))
        try:
            _meta_loop(run, trainer, "meta", done, config.frames)
        finally:
            trainer.close()
        return

    def remote(collect_share: Callable[[], Any]) -> Any:
        return ray_meta_rollouts(run, collect_share)

    # This process collects the first share; with --rollout-workers N, Ray actors the
    # others. A curriculum (one process) plays its environments first, each phase
    # with its own environments and learners over the run's networks and optimisers.
    phases = curriculum_phases(config)
    for phase, (stage, env_id, end) in enumerate(phases):
        if done >= end:
            continue
        envs = make_task_envs(env_id, _own_envs(config), config.reference_obs)
        seed_offset = PHASE_SEED_STRIDE * (len(phases) - 1 - phase)
        runner = agent.runner(
            envs,
            run.stream_seed(2) + seed_offset,  # share 0's seed, as in ray_meta_rollouts
            recommender=recommender,
            policies=policies,
            record_segments=lambda name: config.finetune_skills,
            compiled=True,
        )
        trainer = KixTrainer(
            runner, *learners(len(envs)), remote=remote if ray_collectors(config) else None
        )
        try:
            _meta_loop(run, trainer, stage, done, end)
        finally:
            trainer.close()
        done = run.counters.stage_frames["meta"]
        if run.timed_out:
            return


def ray_meta_rollouts(run: StageHost, local: Callable[[], Any] | None) -> Any:
    """The meta stage's collectors on Ray. Synchronous: ``local`` (this process's
    share, the first of ``--rollout-workers``) and one actor per other share.
    Overlapped (``--overlap-rollouts``; ``local`` is not used): one actor per share,
    every share included. Each share is seeded by its place among them, wherever it
    is collected."""
    from kix_cli.learning.ray_rollouts import OverlappedRayRollouts, RayRollouts, require_ray

    config = run.config
    require_ray(ray_collectors(config) or "--backend ray")
    counts = [len(part) for part in split_evenly(list(range(config.envs)), _actors(config))]
    shares = [
        {
            "config": config.to_dict(),
            "specs": run.specs,
            "count": count,
            "runner_seed": run.stream_seed(2) + 104_729 * stream,
            "meta_seed": run.stream_seed(3),
            "skill_seed": run.stream_seed(4),
        }
        for stream, count in enumerate(counts)
    ]
    learner = {"meta": run.modules["meta"]}
    learner.update({f"skill/{name}": run.modules[f"skill/{name}"] for name in run.skill_objects})
    if config.overlap_rollouts:
        return OverlappedRayRollouts(
            learner, ray_meta_share, shares, _reseed_share, address=run.ray_address
        )
    return RayRollouts(
        learner, ray_meta_share, shares[1:], _reseed_share, address=run.ray_address, local=local
    )


def _actors(config: Any) -> int:
    """Collectors of a run: ``--rollout-workers`` of them, at most one per environment."""
    return usable_workers(config.rollout_workers, config.envs)


def _own_envs(config: Any) -> int:
    """Environments this process steps: none when overlapped, else the first share."""
    if config.overlap_rollouts:
        return 0
    return len(split_evenly(list(range(config.envs)), _actors(config))[0])


def _meta_loop(run: StageHost, trainer: Any, stage: str, done: int, total: int) -> None:
    config = run.config
    finetune = run.counters.finetune_frames

    def record(total: int, step: int) -> None:
        run.counters.stage_frames["meta"] = total
        if config.finetune_skills:
            for name in run.skill_objects:
                finetune[name] = finetune.get(name, 0) + step

    stage_loop(run, stage, trainer, total, done, record)


def base_engine(config: Any) -> Callable[[list[Any]], Any] | None:
    """The compiled engine BASE collects on: on the fast observations (not
    ``reference_obs``) unless ``KIX_ENGINE=minigrid``; None for minigrid's steps. The
    same steps either way (``tests/test_compiled_flat.py``)."""
    from kix_cli.agent import compiled_engine_enabled

    if not compiled_engine_enabled() or config.reference_obs:
        return None
    from kix_cli.envs.compiled_flat import ImageGrids  # numba: only when used

    return ImageGrids


def scene_engine(envs: list[Any]) -> Callable[[list[Any]], Any] | None:
    """The compiled engine a skill's pretraining scenes collect on: for the built-in
    skills (a plugin's steps on minigrid) unless ``KIX_ENGINE=minigrid``. The same
    steps either way (``tests/test_compiled_flat.py``)."""
    from kix_cli.agent import compiled_engine_enabled

    if not compiled_engine_enabled():
        return None
    from kix_cli.envs.compiled_flat import SceneGrids, scene_engine_applies

    return SceneGrids if scene_engine_applies(envs) else None


def run_base(run: StageHost) -> None:
    from kix_cli.learning.flat import FlatPPO, ImageObservation

    config = run.config
    done = run.counters.stage_frames["base"]
    if done >= config.frames:
        return
    seed = run.stream_seed(5)
    tasks = make_task_envs(config.env, _own_envs(config), config.reference_obs)
    envs = [ImageObservation(env) for env in tasks]
    trainer = FlatPPO(
        envs,
        run.modules["base"],
        config.skill_ppo,
        config.exp_size,
        seed,
        optimizer=run.optimizer("base", config.skill_ppo.lr),
        engine=base_engine(config),
        **_ray_flat_rollouts(run, "base", seed),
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
