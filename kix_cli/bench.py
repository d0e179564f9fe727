"""Throughput measurements for ``kix bench``.

All measurements step ``MiniGrid-ObstructedMaze-Full-v1`` in this process with the same
seeded stream of random actions, resetting when an episode ends:

``raw_minigrid_sps``   minigrid alone (``gymnasium.make``, observations from ``gen_obs``)
``kix_env_sps``        kix's environment path: the fast observation with object ids
                       plus Φ and Ψ, memoised on the view (``GraphCache``)
``kix_env_uncached_sps`` the same with Φ and Ψ built for every step (``fast_graphs``)
``reference_env_sps``  the reference path: ``ObjectViewWrapper`` plus ``psi(phi(obs))``
``train_fps``          end-to-end ``kix train`` frames/s on ObstructedMaze-Full (Task 0)
                       for BASE and KIX-R: collection and PPO updates together. KIX-R
                       runs its meta stage with untrained skills (throughput does not
                       need trained ones).
``train_fps_two_workers`` the same with ``--rollout-workers 2`` (a Ray actor collects
                       half the environments while this process collects the other)
``train_fps_overlap``  the same with ``--overlap-rollouts`` (a Ray actor collects the
                       next batch during the update)
``train_fps_two_threads`` the same with ``--threads 2``
                       These two rows need the ray extra (``None`` without it). Ray
                       starts once, before the rows, and each row's clock starts
                       when its actors are ready: start-up is not in the frames/s.
``eval_sps``           ``kix eval`` of the bundled KIX-R (``kix-r-task0``) on Task 0, in this
                       process: its low-level steps per second over 128 environments in
                       lockstep (``kix eval``'s default per worker), every episode seeded
                       as ``kix eval`` seeds them; loading the checkpoint is not timed
``eval_sps_workers``   the same as ``kix eval`` runs by default: one worker process per
                       core, each on its own seed range, timed over the same window
                       after all have loaded (their steps per second added up)
``workload_fps``       the runs users make, end to end (collection and updates):
                       ``meta_1dlhb`` and ``meta_task0``, the meta stage with the
                       bundled skills and a meta-policy that learns (Task 0 with
                       ``--meta-discount decision``, as in docs/results.md's recipe);
                       ``skill_pretraining``, PPO on the first skill's scenes; ``base``,
                       the BASE line of ``train_fps`` (one measurement, two names)

``ratios`` divides each row by raw minigrid at the start; ``ratios_around`` divides it
by raw minigrid measured just before and just after it, which still holds when the
machine's speed drifts during the bench (see :func:`run_bench`). ``kix bench --rounds
N`` runs the whole bench N times and reports each row's median (``combine_rounds``).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from kix_cli.execution.gc_tuning import fewer_collections
from kix_cli.learning.choices import EVAL_ENVS

ENV_ID = "MiniGrid-ObstructedMaze-Full-v1"
_CHECK_EVERY = 64  # steps between clock reads


def _make_raw() -> gym.Env:
    import minigrid  # noqa: F401  (registers the MiniGrid-* IDs)

    return gym.make(ENV_ID)


def _actions(env: gym.Env, n: int, seed: int) -> list[int]:
    return np.random.default_rng(seed).integers(env.action_space.n, size=n).tolist()


def measure_sps(
    env: gym.Env,
    seconds: float,
    on_obs: Callable[[Any], object] | None = None,
    seed: int = 0,
) -> float:
    """Steps per second of ``env`` under random actions for about ``seconds``.

    ``on_obs`` is applied to every observation (reset ones included), as a learner
    would; the clock runs only while stepping, after a first reset.
    """
    actions = _actions(env, 1 << 16, seed)
    mask = len(actions) - 1
    episode = 0
    obs, _ = env.reset(seed=seed)
    if on_obs is not None:
        on_obs(obs)
    steps = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(_CHECK_EVERY):
            obs, _r, terminated, truncated, _info = env.step(actions[steps & mask])
            steps += 1
            if terminated or truncated:
                episode += 1
                obs, _ = env.reset(seed=seed + episode)
            if on_obs is not None:
                on_obs(obs)
        now = time.perf_counter()
        if now >= deadline:
            return steps / (now - start)


def raw_minigrid_sps(seconds: float, seed: int = 0) -> float:
    """(a) minigrid stepping alone, single process."""
    return measure_sps(_make_raw(), seconds, seed=seed)


def kix_env_sps(seconds: float, seed: int = 0, cached: bool = True) -> tuple[float, float]:
    """(b) the fast observation path plus the graph build (Φ, Ψ).

    Returns (steps/s, fraction of graphs found in the cache; 0 when not ``cached``).
    """
    from kix_cli.envs.fast_view import FastObservationWrapper
    from kix_cli.knowledge.fast_graphs import GraphCache, fast_graphs

    env = FastObservationWrapper(_make_raw())
    if not cached:
        return measure_sps(env, seconds, fast_graphs, seed), 0.0
    cache = GraphCache()
    sps = measure_sps(env, seconds, cache, seed)
    return sps, cache.hits / max(1, cache.hits + cache.misses)


def reference_env_sps(seconds: float, seed: int = 0) -> float:
    """The reference path: minigrid's observation with identities plus ``psi(phi(obs))``."""
    from kix_cli.knowledge import ObjectViewWrapper, phi, psi

    return measure_sps(ObjectViewWrapper(_make_raw()), seconds, lambda o: psi(phi(o)), seed)


_META_1DLHB = {"agent": "kix-r", "env": "1dlhb", "stage": "meta", "skills": "bundled"}
_META_TASK0 = {**_META_1DLHB, "env": "full", "meta_discount": "decision"}
_PRETRAINING = {"agent": "kix-r", "stage": "skills", "pretrain_target": 2.0}
#: The wide rows' environments, as a multiple of ``kix bench --envs``. Each gathers
#: that many times fewer decisions (the declared preset's 8 become 2), so an update
#: sees as many decisions as at the default width: one tick then serves four times
#: the environments.
WIDE = 4
#: The meta decisions per environment of a wide row (the declared preset's 8 / WIDE).
WIDE_META_EXP_SIZE = 8 // WIDE
_WIDE = {"envs_times": WIDE, "meta_exp_size": WIDE_META_EXP_SIZE}

# The ``kix train`` runs behind ``workload_fps``: TrainConfig fields, plus ``skills``
# ("bundled": start the meta stage from the installed skills' weights) and
# ``envs_times`` (environments as a multiple of ``kix bench --envs``). Those with
# ``overlap`` collect in a Ray actor.
WORKLOADS: dict[str, dict[str, Any]] = {
    "meta_1dlhb": _META_1DLHB,
    "meta_task0": _META_TASK0,
    # Never stops early (target above 1), so the whole share is PPO on scenes.
    "skill_pretraining": _PRETRAINING,
    "meta_1dlhb_wide": {**_META_1DLHB, **_WIDE},
    "meta_task0_wide": {**_META_TASK0, **_WIDE},
    "meta_1dlhb_wide_overlap": {**_META_1DLHB, **_WIDE, "overlap": True},
    "meta_task0_wide_overlap": {**_META_TASK0, **_WIDE, "overlap": True},
    "skill_pretraining_overlap": {**_PRETRAINING, "overlap": True},
}


def workload_fps(name: str, seconds: float, envs: int = 16) -> float:
    """:func:`train_fps` of workload ``name`` of :data:`WORKLOADS` at ``envs``
    environments (times its ``envs_times``)."""
    spec = dict(WORKLOADS[name])
    envs *= spec.pop("envs_times", 1)
    return train_fps(seconds=seconds, envs=envs, **spec)


def train_fps(
    agent: str,
    seconds: float,
    envs: int = 16,
    seed: int = 0,
    threads: int = 1,
    workers: int = 1,
    overlap: bool = False,
    env: str = "full",
    stage: str = "meta",
    skills: str | None = None,
    **overrides: Any,
) -> float:
    """(c) frames/s of ``kix train`` (rollouts and updates) for about ``seconds`` of
    its stage loop (the collectors' start-up excluded).

    ``skills="bundled"`` starts from the installed skills' weights, as
    ``--skills-from bundled`` does; ``overrides`` are further config fields. At least
    one full rollout and update always runs, so tiny budgets overrun.
    """
    import tempfile
    from pathlib import Path

    from kix_cli.envs.catalog import resolve_env
    from kix_cli.learning.config import make_config
    from kix_cli.training import StageProgress, TrainingRun, bundled_skills_checkpoint

    # The declared preset, as every bench row was measured before learned became the
    # default: its ratios stay comparable across the history in docs/performance.md.
    config = make_config(
        "declared",
        agent=agent,
        env=resolve_env(env),
        frames=10**12,
        pretrain_frames=10**12,
        stage=stage,
        envs=envs,
        seed=seed,
        rollout_workers=workers,
        overlap_rollouts=overlap,
        **overrides,
    )
    import torch

    before = torch.get_num_threads()
    seen: list[StageProgress] = []

    def out_of_time() -> bool:
        # The stage loop's own clock (its frames over its frames/s): it starts once the
        # collectors are built, so Ray actors' start-up does not use up the budget.
        return bool(seen) and seen[-1].frames / max(seen[-1].fps, 1e-9) >= seconds

    with tempfile.TemporaryDirectory() as folder:
        run = TrainingRun(
            config,
            Path(folder) / "bench.ckpt",
            on_progress=seen.append,
            save_every_s=float("inf"),
            threads=threads,
        )
        run.out_of_time = out_of_time  # type: ignore[method-assign]
        if skills == "bundled":
            run.adopt_skills(bundled_skills_checkpoint(agent), "bundled")
        elif skills is not None:
            raise ValueError(f"skills must be 'bundled' or None, got {skills!r}")
        try:
            run.run()
        finally:
            torch.set_num_threads(before)
    return seen[-1].fps


#: The checkpoint, environment and seed of the evaluation row (``kix eval``'s defaults).
EVAL_CKPT, EVAL_ENV, EVAL_SEED = "kix-r-task0", "full", 1_000_000


def eval_sps(seconds: float, envs: int = EVAL_ENVS, seed: int = EVAL_SEED) -> float:
    """Low-level steps per second of ``kix eval --ckpt kix-r-task0 --task 0`` in one
    process (``--workers 1``), for about ``seconds`` after the checkpoint is loaded.

    The same runner ``kix eval`` plays with: ``envs`` environments in lockstep, episode
    ``i`` seeded ``seed + i`` with its own generators. It runs until at least one
    step is taken (the first tick only decides)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)  # as kix eval runs
    try:
        return _timed_ticks(_eval_runner(envs, seed), seconds)
    finally:
        torch.set_num_threads(before)


def _eval_runner(envs: int, seed: int) -> Any:
    """The bundled KIX-R's evaluation runner on Task 0, as ``kix eval`` builds it,
    with episodes that never run out."""
    import itertools

    from kix_cli.agent import KixAgent
    from kix_cli.checkpoint import load_checkpoint
    from kix_cli.checkpoints import resolve_checkpoint
    from kix_cli.envs.catalog import make_task_envs, resolve_env

    path = resolve_checkpoint(EVAL_CKPT)
    env_id = resolve_env(EVAL_ENV)
    agent = KixAgent.from_checkpoint(
        load_checkpoint(path, map_optimizers=False), env=env_id, where=str(path)
    )
    tasks = make_task_envs(env_id, envs, False)
    return agent.runner(
        tasks, seed, episode_seeds=itertools.count(seed), compiled=True, decision_values=False
    )


def _timed_ticks(runner: Any, seconds: float) -> float:
    """Frames per second of ``runner``'s ticks for about ``seconds`` (at least one frame),
    with the garbage collector as ``kix eval`` sets it."""
    frames = 0
    with fewer_collections():
        start = time.perf_counter()
        deadline = start + seconds
        while True:
            frames += runner.tick().frames
            now = time.perf_counter()
            if now >= deadline and frames:
                return frames / (now - start)


#: Seeds between two evaluation workers' first episodes (each plays its own range,
#: as ``kix eval`` splits the seeds).
EVAL_WORKER_SEEDS = 100_000


def eval_sps_workers(
    seconds: float, workers: int | None = None, envs: int = EVAL_ENVS, seed: int = EVAL_SEED
) -> float:
    """Low-level steps per second of ``kix eval --ckpt kix-r-task0 --task 0`` as it runs
    by default: ``workers`` processes (default: one per core), spawned as ``kix eval``
    spawns them, each playing :func:`eval_sps`'s runner on its own seed range (worker
    ``k`` from ``seed + k * EVAL_WORKER_SEEDS``). Every worker loads the checkpoint
    first; then all of them play the same ``seconds`` (a barrier starts their clocks
    together), and their rates add up. A worker that fails ends the others' wait and
    the measurement with a ``RuntimeError``."""
    import multiprocessing
    import os

    count = workers or os.cpu_count() or 1
    context = multiprocessing.get_context("spawn")  # no forked torch state
    barrier = context.Barrier(count)
    rates = context.SimpleQueue()
    processes = [
        context.Process(
            target=_eval_worker,
            args=(seconds, envs, seed + k * EVAL_WORKER_SEEDS, barrier, rates, os.getpid()),
            daemon=True,
        )
        for k in range(count)
    ]
    for process in processes:
        process.start()
    try:
        while any(process.is_alive() for process in processes):
            if any(process.exitcode not in (None, 0) for process in processes):
                barrier.abort()  # the others would wait for it at the barrier forever
                break
            processes[0].join(timeout=0.2)
        for process in processes:
            process.join()
        if any(process.exitcode != 0 for process in processes):
            raise RuntimeError("an evaluation worker of the bench failed (see its error above)")
        return sum(rates.get() for _ in processes)
    finally:
        for process in processes:
            if process.is_alive():
                process.terminate()


def _eval_worker(
    seconds: float, envs: int, seed: int, barrier: Any, rates: Any, parent: int
) -> None:
    """One :func:`eval_sps_workers` process: load, wait for the others, play, report."""
    import torch

    from kix_cli.evaluate import die_with_parent

    die_with_parent(parent)
    torch.set_num_threads(1)  # as kix eval's workers run
    runner = _eval_runner(envs, seed)
    barrier.wait()
    rates.put(_timed_ticks(runner, seconds))


# run_bench's measurements of one share (raw minigrid at the start, the three env
# paths) and of two (the eight training rows, the workloads and the two evaluations).
_ONE_SHARE = 4
_TWO_SHARES = 8 + len(WORKLOADS) + 2
#: Raw minigrid is measured again after every row (the three env paths and the rows
#: of two shares), for half a share each: a row's ``ratios_around`` divides by the
#: mean of the raw rates just before and just after it.
_BRACKETS = 3 + _TWO_SHARES
_BRACKET_SHARE = 0.5
#: How many measurements :func:`run_bench` makes (what ``on_measure`` counts up to).
MEASUREMENTS = _ONE_SHARE + _TWO_SHARES
#: How far raw minigrid's rate may move between the run's start and end before
#: ``kix bench`` warns that its ratios moved with it (this machine's own noise
#: between runs is about 10%).
RAW_DRIFT_WARNING = 0.1


def run_bench(
    seconds: float = 6.0,
    train_envs: int = 16,
    on_measure: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Run all measurements within about ``seconds`` in total.

    ``on_measure(name)`` is called as each of the :data:`MEASUREMENTS` measurements
    starts (``kix bench`` shows it as progress).

    The four environment paths get one share each; the eight training runs (BASE
    and KIX-R: as ``kix train`` runs by default, with two rollout workers, with
    overlapped rollouts and with two torch threads), the further workloads
    (:data:`WORKLOADS`) and the evaluation get two shares each (a training iteration
    is long, so a short share is noisier). The two-worker and overlapped rows (the
    workloads with ``overlap`` among them) collect in Ray actors; a Ray this process
    has not already joined is started for them and shut down after them.

    Raw minigrid is measured first, and the ``ratios`` divide by that. It is then
    measured again after every row, for half a share (within that row's measurement,
    as ``on_measure`` counts), and each row's ``ratios_around`` divides by the mean
    of the raw rates just before and just after it: this machine's raw rate moved
    by up to 1.7x within one bench, which moves every ratio against the start's by
    as much. ``raw_minigrid_trace`` holds those rates in order, from the start;
    ``raw_minigrid_sps_end`` is the last, ``raw_minigrid_sps_before_eval`` the one
    just before the evaluations, and ``raw_minigrid_end_vs_start`` says how far the
    machine moved over the run.
    """
    if seconds <= 0:
        raise ValueError("seconds must be positive")
    share = seconds / (_ONE_SHARE + 2 * _TWO_SHARES + _BRACKET_SHARE * _BRACKETS)
    trace: list[float] = []  # raw minigrid's rate at the start and after every row
    around: dict[str, float] = {}  # a row's ratio key: the raw rate around it

    def measure(name: str, run: Callable[[], Any], key: str | None = None) -> Any:
        """Run one measurement; a row (``key``) is followed by raw minigrid again."""
        if on_measure is not None:
            on_measure(name)
        value = run()
        if key is not None and value is not None:
            trace.append(raw_minigrid_sps(_BRACKET_SHARE * share))
            around[key] = (trace[-2] + trace[-1]) / 2
        return value

    raw = measure("raw minigrid", lambda: raw_minigrid_sps(share))
    trace.append(raw)
    kix, hit_rate = measure("kix env path, cached", lambda: kix_env_sps(share), "kix_env_vs_raw")
    uncached, _ = measure(
        "kix env path, uncached",
        lambda: kix_env_sps(share, cached=False),
        "kix_env_uncached_vs_raw",
    )
    reference = measure(
        "reference env path", lambda: reference_env_sps(share), "reference_env_vs_raw"
    )
    agents = ("base", "kix-r")

    def rows(label: str, key: str, **options: Any) -> dict[str, float | None]:
        return {
            agent: measure(
                f"train {agent}{label}",
                lambda a=agent: train_fps(a, 2 * share, train_envs, **options),
                f"train_{agent}{key}_vs_raw",
            )
            for agent in agents
        }

    def workload(name: str) -> float:
        return measure(
            name, lambda: workload_fps(name, 2 * share, train_envs), f"workload_{name}_vs_raw"
        )

    on_ray = [name for name, spec in WORKLOADS.items() if spec.get("overlap")]
    trained = rows("", "")
    workloads: dict[str, float | None] = {}
    ray = _start_ray()
    try:
        if ray is None:  # no ray extra: these rows are not measured
            for name in ("two workers", "overlap"):
                for agent in agents:
                    measure(f"train {agent}, {name}: needs the ray extra", lambda: None)
            two_workers = overlap = dict.fromkeys(agents)
            for name in on_ray:
                workloads[name] = measure(f"{name}: needs the ray extra", lambda: None)
        else:
            two_workers = rows(", 2 rollout workers", "_two_workers", workers=2)
            overlap = rows(", overlapped rollouts", "_overlap", overlap=True)
            workloads.update((name, workload(name)) for name in on_ray)
    finally:
        if ray is not None and ray.started_here:
            ray.module.shutdown()
    two_threads = rows(", 2 threads", "_two_threads", threads=2)
    workloads.update((name, workload(name)) for name in WORKLOADS if name not in on_ray)
    workloads = {name: workloads[name] for name in WORKLOADS}  # the table's order
    workloads["base"] = trained["base"]
    around["workload_base_vs_raw"] = around["train_base_vs_raw"]
    raw_eval = trace[-1]
    evaluation = measure(
        f"kix eval {EVAL_CKPT}", lambda: eval_sps(2 * share), "eval_kix-r_task0_vs_raw"
    )
    evaluation_workers = measure(
        f"kix eval {EVAL_CKPT}, a worker per core",
        lambda: eval_sps_workers(2 * share),
        "eval_kix-r_task0_workers_vs_raw",
    )
    raw_end = trace[-1]
    # every row's rate under its ratio's key (None: a Ray row without the ray extra)
    rates: dict[str, float | None] = {
        "kix_env_vs_raw": kix,
        "kix_env_uncached_vs_raw": uncached,
        "reference_env_vs_raw": reference,
        **{f"train_{agent}_vs_raw": fps for agent, fps in trained.items()},
        **{f"train_{agent}_two_workers_vs_raw": fps for agent, fps in two_workers.items()},
        **{f"train_{agent}_overlap_vs_raw": fps for agent, fps in overlap.items()},
        **{f"train_{agent}_two_threads_vs_raw": fps for agent, fps in two_threads.items()},
        **{f"workload_{name}_vs_raw": fps for name, fps in workloads.items()},
        "eval_kix-r_task0_vs_raw": evaluation,
        "eval_kix-r_task0_workers_vs_raw": evaluation_workers,
    }
    ratios = {key: _ratio(fps, raw) for key, fps in rates.items()}
    ratios_around = {key: None if fps is None else fps / around[key] for key, fps in rates.items()}
    ratios["raw_minigrid_end_vs_start"] = raw_end / raw
    return {
        "env_id": ENV_ID,
        "seconds": seconds,
        "raw_minigrid_sps": raw,
        "raw_minigrid_sps_end": raw_end,
        "raw_minigrid_sps_before_eval": raw_eval,
        "raw_minigrid_trace": trace,
        "kix_env_sps": kix,
        "kix_env_uncached_sps": uncached,
        "reference_env_sps": reference,
        "graph_cache_hit_rate": hit_rate,
        "train_fps": trained,
        "train_fps_two_workers": two_workers,
        "train_fps_overlap": overlap,
        "train_fps_two_threads": two_threads,
        "workload_fps": workloads,
        "eval_sps": evaluation,
        "eval_sps_workers": evaluation_workers,
        "ratios": ratios,
        "ratios_around": ratios_around,
    }


def combine_rounds(rounds: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Several :func:`run_bench` reports, one after the other, as one: each row's
    ratio to raw minigrid around it, as the median of the rounds and the least and
    greatest of them (``None`` for a row a round did not measure), and every round's
    report in order under ``rounds``.

    One bench's ratios move with this machine's speed, which swung by up to 1.9x
    between rows of one run; the median of rounds run at different times is what a
    target is judged on when the rows are close to it."""
    if not rounds:
        raise ValueError("combine_rounds needs at least one round")

    def per_row(pick: Callable[[list[float]], float]) -> dict[str, float | None]:
        combined: dict[str, float | None] = {}
        for key in rounds[0]["ratios_around"]:
            values = [report["ratios_around"][key] for report in rounds]
            known = [v for v in values if v is not None]
            combined[key] = pick(known) if len(known) == len(values) else None
        return combined

    trace = [rate for report in rounds for rate in report["raw_minigrid_trace"]]
    return {
        "env_id": rounds[0]["env_id"],
        "seconds": rounds[0]["seconds"],
        "round_count": len(rounds),
        "ratios_around_median": per_row(statistics.median),
        "ratios_around_min": per_row(min),
        "ratios_around_max": per_row(max),
        "raw_minigrid_min": min(trace),
        "raw_minigrid_max": max(trace),
        "rounds": list(rounds),
    }


#: The rows ``kix bench --only`` measures by name: every workload, BASE (the
#: ``base`` workload, ``kix train --agent base``), the evaluation in one process and
#: with a worker per core.
NAMED_ROWS: tuple[str, ...] = (*WORKLOADS, "base", "eval", "eval_workers")


def measure_rows(
    names: Sequence[str],
    seconds: float,
    train_envs: int = 16,
    rounds: int = 1,
    on_measure: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Only the rows ``names`` (of :data:`NAMED_ROWS`), each for about ``seconds``,
    ``rounds`` times in turn, each between two measurements of raw minigrid (half as
    long each) as :func:`run_bench` brackets its rows.

    For each row: its rate and the raw rate around it in every round, their ratios,
    and the ratios' median, least and greatest (``None`` throughout for a Ray row
    without the ray extra). ``on_measure(name)`` is called as each row starts."""
    unknown = [name for name in names if name not in NAMED_ROWS]
    if unknown or not names:
        raise ValueError(f"unknown bench row {unknown[0]!r}" if unknown else "no bench row named")
    if seconds <= 0 or rounds < 1:
        raise ValueError("seconds must be positive and rounds at least 1")

    def rate(name: str) -> float | None:
        if name == "eval":
            return eval_sps(seconds)
        if name == "eval_workers":
            return eval_sps_workers(seconds)
        if name == "base":
            return train_fps("base", seconds, train_envs)
        if WORKLOADS[name].get("overlap") and ray is None:
            return None
        return workload_fps(name, seconds, train_envs)

    needs_ray = any(WORKLOADS.get(name, {}).get("overlap") for name in names)
    ray = _start_ray() if needs_ray else None
    rows: dict[str, dict[str, Any]] = {
        name: {"rates": [], "raw_around": [], "ratios": []} for name in names
    }
    try:
        raw = raw_minigrid_sps(_BRACKET_SHARE * seconds)
        for round_number in range(rounds):
            for name in names:
                if on_measure is not None:
                    on_measure(f"round {round_number + 1}/{rounds}: {name}")
                fps = rate(name)
                after = raw_minigrid_sps(_BRACKET_SHARE * seconds)
                around = (raw + after) / 2
                raw = after
                rows[name]["rates"].append(fps)
                rows[name]["raw_around"].append(around)
                rows[name]["ratios"].append(None if fps is None else fps / around)
    finally:
        if ray is not None and ray.started_here:
            ray.module.shutdown()
    for row in rows.values():
        known = [r for r in row["ratios"] if r is not None]
        complete = len(known) == len(row["ratios"])
        for key, pick in (("median", statistics.median), ("min", min), ("max", max)):
            row[f"ratio_{key}"] = pick(known) if complete else None
    return {"env_id": ENV_ID, "seconds": seconds, "round_count": rounds, "rows": rows}


class _Ray:
    """Ray as the bench started (or found) it."""

    def __init__(self, module: Any, started_here: bool) -> None:
        self.module = module
        self.started_here = started_here


def _start_ray() -> _Ray | None:
    """Ray on this machine's cores, started once for every row that uses actors (its
    start-up is no row's); ``None`` without the ray extra."""
    from kix_cli.learning.ray_rollouts import RayUnavailableError, require_ray, start_ray

    try:
        ray = require_ray()
    except RayUnavailableError:
        return None
    started_here = not ray.is_initialized()
    return _Ray(start_ray(), started_here)


def _ratio(fps: float | None, raw: float) -> float | None:
    return None if fps is None else fps / raw


__all__ = [
    "ENV_ID",
    "MEASUREMENTS",
    "RAW_DRIFT_WARNING",
    "WIDE",
    "WIDE_META_EXP_SIZE",
    "NAMED_ROWS",
    "WORKLOADS",
    "combine_rounds",
    "eval_sps",
    "eval_sps_workers",
    "kix_env_sps",
    "measure_rows",
    "measure_sps",
    "raw_minigrid_sps",
    "reference_env_sps",
    "run_bench",
    "train_fps",
    "workload_fps",
]
