"""Evaluate a checkpoint: episodes with fixed seeds, success, returns, interactions.

Every network is rebuilt from the checkpoint alone (its ``module_specs``); only the
skills' success predicates come from the installed plugins, and a checkpoint whose
skills are not installed is refused. Episode ``i`` always uses reset seed
``seed + i``, so two evaluations with the same seed play the same layouts. Actions
are sampled from the policies (as in training).

Every evaluation takes an optional ``on_episode`` callback, called with an
:class:`EpisodeDone` as each evaluated episode ends (in the order they end; from the
worker processes through a queue when the episodes are split over processes). It
only watches: the episodes and the result are the same with it or without.
"""

from __future__ import annotations

import ctypes
import math
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kix_cli.agent import AgentError, check_observations, load_state
from kix_cli.checkpoint import Checkpoint, load_checkpoint
from kix_cli.execution.gc_tuning import fewer_collections
from kix_cli.learning.choices import EVAL_ENVS


@dataclass(frozen=True)
class EpisodeDone:
    """One evaluated episode, as an ``on_episode`` callback gets it."""

    seed: int
    success: bool
    episode_return: float
    length: int


OnEpisode = Callable[[EpisodeDone], None]


@dataclass
class Evaluation:
    """What one agent did over a set of episodes."""

    ckpt: str
    agent: str
    env: str
    seeds: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    returns: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    interactions: list[int] = field(default_factory=list)
    skill_attempts: dict[str, int] = field(default_factory=dict)
    skill_successes: dict[str, int] = field(default_factory=dict)
    recommendations: Counter = field(default_factory=Counter)
    # KIX agents: "trained" or "uniform", the control (KixAgent.meta_policy); None for
    # the planner and BASE, which have no meta-policy.
    meta_policy: str | None = None

    @property
    def episodes(self) -> int:
        return len(self.seeds)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else float("nan")

    def wilson_interval(self, z: float = 1.96) -> tuple[float, float]:
        """95% Wilson score interval of the success rate."""
        n = self.episodes
        if n == 0:
            return (float("nan"), float("nan"))
        p = self.success_rate
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        return (max(0.0, centre - half), min(1.0, centre + half))

    def topk_returns(self, k: int) -> list[float]:
        """The k highest episode returns, best first (the paper's return profile)."""
        return sorted(self.returns, reverse=True)[:k]

    def summary(self, top_k: int = 100) -> dict[str, Any]:
        low, high = self.wilson_interval()
        out: dict[str, Any] = {
            "ckpt": self.ckpt,
            "agent": self.agent,
            "meta_policy": self.meta_policy,
            "env": self.env,
            "episodes": self.episodes,
            "success_rate": self.success_rate,
            "success_ci95": [low, high],
            "mean_return": float(np.mean(self.returns)) if self.returns else float("nan"),
            "median_return": float(np.median(self.returns)) if self.returns else float("nan"),
            "mean_steps": float(np.mean(self.lengths)) if self.lengths else float("nan"),
            "topk_returns": self.topk_returns(top_k),
        }
        if self.skill_attempts:
            out["interactions_per_episode"] = float(np.mean(self.interactions))
            out["skill_success"] = {
                name: self.skill_successes.get(name, 0) / count
                for name, count in sorted(self.skill_attempts.items())
                if count
            }
            # Ties by name: the counter's own order is the order pairs were first seen,
            # which depends on how the episodes were split over workers.
            ranked = sorted(self.recommendations.items(), key=lambda item: (-item[1], item[0]))
            out["top_recommendations"] = [
                {"object": obj, "interaction": inter, "count": n} for (obj, inter), n in ranked[:5]
            ]
        return out


PLANNER = "planner"


def evaluate_planner(
    env: str, episodes: int = 200, seed: int = 1_000_000, on_episode: OnEpisode | None = None
) -> Evaluation:
    """The privileged planner as a reference agent (the upper bound of every table)."""
    from kix_cli.envs.catalog import make_env, resolve_env
    from kix_cli.envs.planner import run_planner_episode

    env_id = resolve_env(env)
    result = Evaluation(ckpt=PLANNER, agent=PLANNER, env=env_id)
    instance = make_env(env_id)
    for episode_seed in range(seed, seed + episodes):
        played = run_planner_episode(instance, episode_seed)
        result.seeds.append(episode_seed)
        result.successes.append(played.success)
        result.returns.append(played.episode_return)
        result.lengths.append(played.steps)
        result.interactions.append(len(played.interactions))
        if on_episode is not None:
            on_episode(
                EpisodeDone(episode_seed, played.success, played.episode_return, played.steps)
            )
    return result


@dataclass(frozen=True)
class EpisodePlan:
    """What an evaluation plays, whichever process or Ray task plays it: ``episodes``
    episodes reset with seeds ``seed`` onwards on ``env`` (None: the checkpoint's
    own), ``envs`` of them in lockstep, with the trained or the uniform meta-policy,
    sampling or greedy."""

    env: str | None = None
    episodes: int = 200
    seed: int = 1_000_000
    envs: int = EVAL_ENVS
    reference_obs: bool = False
    meta_policy: str = "trained"
    deterministic: bool = False

    def share(self, start: int, stop: int) -> EpisodePlan:
        """Episodes ``start`` .. ``stop - 1`` of this plan (a worker's seed range)."""
        return replace(self, episodes=stop - start, seed=self.seed + start)


def evaluate_checkpoint(
    path: str | Path,
    env: str | None = None,
    episodes: int = 200,
    seed: int = 1_000_000,
    envs: int = EVAL_ENVS,
    reference_obs: bool = False,
    workers: int = 1,
    on_episode: OnEpisode | None = None,
    backend: str = "local",
    ray_address: str | None = None,
    meta_policy: str = "trained",
    deterministic: bool = False,
) -> Evaluation:
    """Run ``episodes`` episodes of the checkpoint's agent on ``env`` (default: the
    env it was trained on), split over ``workers`` processes by seed ranges;
    ``on_episode`` is called as each one ends. ``backend="ray"`` spreads the seed
    ranges over Ray tasks instead (this machine's cores, or the cluster at
    ``ray_address``). ``meta_policy="uniform"`` plays the checkpoint's agent with the
    uniform meta-policy (:attr:`~kix_cli.agent.KixAgent.meta_policy`).
    ``deterministic`` takes the most likely choice at every level (object,
    interaction, action) instead of sampling, as SB3's ``predict(deterministic=True)``.

    Every episode samples from generators seeded by its own seed, so its draws do not
    depend on the worker or environment that plays it, and small evaluations give the
    same result for any number of workers and environments, on either backend
    (tested). The numpy networks' batched arithmetic can round a row differently with
    the batch it is in, so over many thousands of episodes a choice between two
    probabilities equal to the last bits may go the other way with other
    ``envs``/``workers``; the same arguments always give the same result."""
    plan = EpisodePlan(env, episodes, seed, envs, reference_obs, meta_policy, deterministic)
    if backend == "ray":
        return _evaluate_ray(path, plan, workers, on_episode, ray_address)
    if workers > 1 and episodes > 1:
        return _evaluate_parallel(path, plan, workers, on_episode)
    return _evaluate_here(path, plan, on_episode)


def _evaluate_here(path: str | Path, plan: EpisodePlan, on_episode: OnEpisode | None) -> Evaluation:
    """The plan's episodes in this process."""
    from kix_cli.envs.catalog import make_task_envs, resolve_env
    from kix_cli.learning.config import TrainConfig

    where = str(path)
    torch.set_num_threads(1)  # before loading: building the networks runs their init's QR
    ckpt = load_checkpoint(path, map_optimizers=False)
    env_id = resolve_env(plan.env) if plan.env else ckpt.env
    config = TrainConfig.from_dict(
        {**ckpt.config, "env": env_id, "reference_obs": plan.reference_obs}
    )
    n = max(1, min(plan.envs, plan.episodes))
    kix = ckpt.agent != "base"
    result = Evaluation(
        ckpt=where, agent=ckpt.agent, env=env_id, meta_policy=plan.meta_policy if kix else None
    )
    tasks = make_task_envs(env_id, n, plan.reference_obs)
    if ckpt.agent == "base" and plan.meta_policy != "trained":
        raise AgentError(f"{where} holds a BASE agent, which has no meta-policy to replace")
    with fewer_collections():
        if ckpt.agent == "base":
            _evaluate_base(ckpt, tasks, plan, result, where, on_episode)
        else:
            _evaluate_kix(ckpt, config, tasks, plan, result, where, on_episode)
    return merge_evaluations([result])  # episodes in seed order


def _evaluate_parallel(
    path: str | Path, plan: EpisodePlan, workers: int, on_episode: OnEpisode | None = None
) -> Evaluation:
    """The plan's seed ranges over ``workers`` spawned processes, as a queue of
    shares (:func:`worker_shares`) that each worker takes the next of when it is done."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, wait

    workers = min(workers, plan.episodes)
    chunks = worker_shares(plan.episodes, workers)
    context = multiprocessing.get_context("spawn")  # no forked torch state
    # The workers put each finished episode on this queue (handed to them as they
    # start); this process passes them on to on_episode while it waits.
    queue = context.SimpleQueue() if on_episode is not None else None
    try:
        pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=context,
            initializer=_start_worker,
            initargs=(queue, os.getpid()),
        )
        try:
            futures = [pool.submit(_evaluate_share, path, plan.share(a, b)) for a, b in chunks]
            if queue is not None and on_episode is not None:
                waiting = set(futures)
                while waiting:
                    _, waiting = wait(waiting, timeout=0.1)
                    _drain(queue, on_episode)
                _drain(queue, on_episode)  # a put is written before its worker returns
            parts = [future.result() for future in futures]
        except BaseException:
            # Ctrl-C, SIGTERM, a failed share: end the workers now instead of waiting
            # for the episodes they are computing.
            for process in list((getattr(pool, "_processes", None) or {}).values()):
                process.kill()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown()
    finally:
        if queue is not None:
            queue.close()
    return merge_evaluations(parts)


#: Shares per worker of a local parallel evaluation: with one seed range each, a
#: worker whose range happened to hold short episodes sat idle while the other
#: finished its long ones (Task 0's failures run to 3,600 steps).
SHARES_PER_WORKER = 4


def worker_shares(episodes: int, workers: int) -> list[tuple[int, int]]:
    """Contiguous (start, stop) episode ranges, about ``SHARES_PER_WORKER`` per
    worker and in seed order, for the pool to hand out as workers come free. Each
    share pays one checkpoint load (under a second), so none is made smaller than
    needed to keep every worker busy to the end."""
    count = min(episodes, max(1, workers) * SHARES_PER_WORKER) if workers > 1 else 1
    bounds = np.linspace(0, episodes, count + 1).astype(int)
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


#: Episodes per Ray evaluation task: small enough for progress to move, large enough
#: that a task's start-up (loading the checkpoint) stays a small part of it.
RAY_EPISODES_PER_TASK = 25


def _evaluate_ray(
    path: str | Path,
    plan: EpisodePlan,
    workers: int,
    on_episode: OnEpisode | None,
    address: str | None,
) -> Evaluation:
    """Seed ranges as Ray tasks. The checkpoint travels as bytes through the object
    store (once), so the cluster's machines need no shared filesystem; each finished
    range reports its episodes to ``on_episode``."""
    from kix_cli.learning.ray_rollouts import start_ray

    load_checkpoint(path, map_optimizers=False)  # a bad file fails here, in one line
    ray = start_ray(address, num_cpus=None if address else max(1, workers))
    blob = ray.put(Path(path).read_bytes())
    task = ray.remote(num_cpus=1)(_ray_evaluate_share)
    episodes = plan.episodes
    size = max(1, min(RAY_EPISODES_PER_TASK, -(-episodes // max(1, workers))))
    starts = range(0, episodes, size)
    futures = {task.remote(blob, plan.share(a, min(a + size, episodes))): a for a in starts}
    parts = []
    waiting = list(futures)
    while waiting:
        done, waiting = ray.wait(waiting, num_returns=1)
        part = ray.get(done[0])
        parts.append(part)
        if on_episode is not None:
            for j, episode_seed in enumerate(part.seeds):
                on_episode(
                    EpisodeDone(episode_seed, part.successes[j], part.returns[j], part.lengths[j])
                )
    merged = merge_evaluations(parts)
    merged.ckpt = str(path)
    return merged


def _ray_evaluate_share(blob: bytes, plan: EpisodePlan) -> Evaluation:
    """One Ray task's seed range, on a private copy of the checkpoint."""
    import tempfile

    with tempfile.TemporaryDirectory(prefix="kix-eval-") as folder:
        copy = Path(folder) / "agent.ckpt"
        copy.write_bytes(blob)
        return _evaluate_here(copy, plan, None)


# A worker process's queue of finished episodes (set as it starts), or None.
_episode_queue: Any = None


def _start_worker(queue: Any, parent: int) -> None:
    """An evaluation process's set-up: its episode queue, and an end with its parent."""
    global _episode_queue
    _episode_queue = queue
    die_with_parent(parent)


PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


def die_with_parent(parent: int) -> None:
    """End this process when ``parent`` ends, however it ends (``kill``, ``kill -9``):
    a stopped ``kix eval`` must not leave its workers computing episodes nobody reads.
    On Linux the kernel sends SIGKILL at the parent's death; elsewhere a thread polls
    ``os.getppid()``. A parent already gone ends this process at once."""
    armed = False
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            armed = libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0) == 0
        except (OSError, AttributeError):
            armed = False
    if os.getppid() != parent:
        os._exit(1)
    if armed:
        return

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="kix-parent-watch", daemon=True).start()


def _evaluate_share(path: str | Path, plan: EpisodePlan) -> Evaluation:
    """One worker's seed range, reporting its episodes on the queue if it has one."""
    report = _episode_queue.put if _episode_queue is not None else None
    return _evaluate_here(path, plan, report)


def _drain(queue: Any, on_episode: OnEpisode) -> None:
    while not queue.empty():
        on_episode(queue.get())


def merge_evaluations(parts: list[Evaluation]) -> Evaluation:
    """One evaluation from several over disjoint seeds, episodes ordered by seed."""
    first = parts[0]
    merged = Evaluation(
        ckpt=first.ckpt, agent=first.agent, env=first.env, meta_policy=first.meta_policy
    )
    rows = sorted(
        (
            (
                p.seeds[j],
                p.successes[j],
                p.returns[j],
                p.lengths[j],
                p.interactions[j] if j < len(p.interactions) else None,
            )
            for p in parts
            for j in range(len(p.seeds))
        ),
        key=lambda row: row[0],
    )
    for seed_, success, ret, length, interactions in rows:
        merged.seeds.append(seed_)
        merged.successes.append(success)
        merged.returns.append(ret)
        merged.lengths.append(length)
        if interactions is not None:  # BASE has no interactions
            merged.interactions.append(interactions)
    for p in parts:
        for name, count in p.skill_attempts.items():
            merged.skill_attempts[name] = merged.skill_attempts.get(name, 0) + count
        for name, count in p.skill_successes.items():
            merged.skill_successes[name] = merged.skill_successes.get(name, 0) + count
        merged.recommendations.update(p.recommendations)
    return merged


def evaluation_runner(
    ckpt: Checkpoint,
    config: Any,
    envs: list[Any],
    seed: int,
    episodes: int,
    where: str,
    meta_policy: str = "trained",
    greedy: bool = False,
) -> Any:
    """A :class:`~kix_cli.execution.runner.KixRunner` of the checkpoint's agent that
    plays the episodes seeded ``seed`` .. ``seed + episodes - 1``."""
    from kix_cli.agent import KixAgent

    agent = KixAgent.from_checkpoint(
        ckpt,
        env=config.env,
        reference_obs=config.reference_obs,
        where=where,
        meta_policy=meta_policy,
    )
    return agent.runner(
        envs,
        seed,
        episode_seeds=iter(range(seed, seed + episodes)),
        stop_after_seeds=True,
        greedy=greedy,
        compiled=True,
        decision_values=False,  # nothing learns from them
    )


def _evaluate_kix(
    ckpt: Checkpoint,
    config: Any,
    envs: list[Any],
    plan: EpisodePlan,
    result: Evaluation,
    where: str,
    on_episode: OnEpisode | None = None,
) -> None:
    from kix_cli.knowledge.graphs import NODE_TYPES

    episodes, seed = plan.episodes, plan.seed
    runner = evaluation_runner(
        ckpt, config, envs, seed, episodes, where, plan.meta_policy, greedy=plan.deterministic
    )
    # Recommendations and skill phases of each environment's current episode. Every
    # episode that ends is one of the seeds: an environment stops once they run out.
    pending: dict[int, list[tuple[str, str]]] = {}
    phases: dict[int, list[tuple[str, bool]]] = {}
    while len(result.seeds) < episodes:
        out = runner.tick()
        for i, transition in out.transitions:
            d = transition.decision
            kind = NODE_TYPES[int(np.argmax(d.type_graph.x[d.target_node, : len(NODE_TYPES)]))]
            pending.setdefault(i, []).append((kind, transition.interaction))
        for segment in out.segments:
            phases.setdefault(segment.env, []).append((segment.skill, segment.success))
        for episode in out.episodes:
            played = pending.pop(episode.env, [])
            ran = phases.pop(episode.env, [])
            assert episode.seed is not None
            result.seeds.append(int(episode.seed))
            result.successes.append(episode.success)
            result.returns.append(episode.env_return)
            result.lengths.append(episode.length)
            result.interactions.append(episode.interactions)
            result.recommendations.update(played)
            for skill, success in ran:
                result.skill_attempts[skill] = result.skill_attempts.get(skill, 0) + 1
                result.skill_successes[skill] = result.skill_successes.get(skill, 0) + success
            if on_episode is not None:
                on_episode(
                    EpisodeDone(
                        int(episode.seed), episode.success, episode.env_return, episode.length
                    )
                )


def _evaluate_base(
    ckpt: Checkpoint,
    envs: list[Any],
    plan: EpisodePlan,
    result: Evaluation,
    where: str,
    on_episode: OnEpisode | None = None,
) -> None:
    from kix_cli.execution.episodes import PlayedEpisode, play_episodes
    from kix_cli.execution.inference import policy_forward
    from kix_cli.learning.flat import ImageObservation
    from kix_cli.networks import build_modules

    check_observations(ckpt, where)
    policy = build_modules({"base": ckpt.module_specs["base"]})["base"]
    load_state(policy, ckpt.modules["base"], "the BASE policy", where)
    forward = policy_forward(policy)

    def on_end(episode: PlayedEpisode) -> None:
        success = episode.terminated and episode.last_reward > 0
        result.seeds.append(episode.seed)
        result.successes.append(success)
        result.returns.append(episode.episode_return)
        result.lengths.append(episode.length)
        if on_episode is not None:
            on_episode(EpisodeDone(episode.seed, success, episode.episode_return, episode.length))

    # Each episode samples from its own generator, reseeded from its seed: it plays
    # the same whichever environment or worker runs it.
    wrapped = [ImageObservation(env) for env in envs]
    logits_of = (lambda obs: greedy_logits(forward(obs)[0])) if plan.deterministic else None
    logits_of = logits_of or (lambda obs: forward(obs)[0])
    play_episodes(wrapped, logits_of, range(plan.seed, plan.seed + plan.episodes), on_end)


def greedy_logits(logits: np.ndarray) -> np.ndarray:
    """Logits under which sampling always gives the most likely action (the first of
    ties), as argmax would: every other action gets minus infinity."""
    out = np.full_like(logits, -np.inf)
    rows = np.arange(logits.shape[0])
    out[rows, np.argmax(logits, axis=-1)] = 0.0
    return out
