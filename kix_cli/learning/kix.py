"""Algorithm 1 of the paper: collect meta and interaction experience, update both.

:class:`KixTrainer` drives a :class:`~kix_cli.execution.runner.KixRunner`. Meta-level
transitions are kept per environment in order, so GAE runs over each environment's
sequence of recommendations; an unfinished recommendation is carried over to the
next batch and bootstraps the sequence before it. Skill phases that finished are
the interaction policies' experience: each skill has its own PPO learner, its own
optimiser, and updates when it has gathered enough steps (or never, when frozen).

The meta update and the skills' updates touch disjoint parameters, optimisers and
generators, and nothing collects while they run, so they can run side by side in two
threads (torch releases the GIL in its kernels): the meta update in the calling
thread, the skills' in a worker, which hands back to the calling thread those it has
not started when the meta update is done. Each update does the same operations in
the same order on one torch thread as it would alone, so the results are the same
bit for bit (``tests/test_update_threads.py``). It is off
(:attr:`KixTrainer.overlap_updates`): on a machine whose cores are taken by other
runs it was no faster (docs/performance.md).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Any

import numpy as np
import torch

from kix_cli.execution.runner import KixRunner, MetaTransition, Segment
from kix_cli.interaction.recommender import EXPLORE, Decision, Recommender, score_key
from kix_cli.learning.packed_adam import clip_and_step
from kix_cli.learning.ppo import (
    PPOConfig,
    adam,
    categorical_evaluate,
    compute_gae,
    ppo_update,
    segment_gae,
)
from kix_cli.learning.rollouts import LocalRollouts, Rollouts, Share
from kix_cli.learning.stats import RunStats

# What a collector's share of a meta batch is: the decisions with their
# advantages, returns (GAE runs per environment, so it runs where they were played)
# and outcomes (1.0 / 0.0 for an interaction that succeeded / failed, nan for an
# exploration: the feasibility head's labels).
Prepared = tuple[list[Decision], list[float], list[float], list[float]]


class MetaLearner:
    """PPO on the recommender's decisions."""

    def __init__(
        self,
        recommender: Recommender,
        config: PPOConfig,
        n_envs: int,
        batch_decisions: int,
        seed: int,
        optimizer: torch.optim.Optimizer | None = None,
        discount_per_step: bool = True,
    ) -> None:
        self.recommender = recommender
        self.discount_per_step = discount_per_step
        self.config = config
        self.batch_decisions = batch_decisions
        params = recommender.policy.parameters()
        self.optimizer = optimizer or adam(params, config.lr)
        self.generator = torch.Generator().manual_seed(seed)
        self.sequences: list[list[MetaTransition]] = [[] for _ in range(n_envs)]
        self.updates = 0

    def add(self, env_index: int, transition: MetaTransition) -> None:
        self.sequences[env_index].append(transition)

    @property
    def size(self) -> int:
        return sum(len(s) for s in self.sequences)

    def ready(self) -> bool:
        return self.size >= self.batch_decisions

    def update(self, runner: KixRunner) -> dict[str, float]:
        return self.optimize([self.prepare(runner)])

    def prepare(self, runner: KixRunner) -> Prepared:
        """Take the gathered sequences: their decisions, advantages and returns."""
        decisions: list[Decision] = []
        advantages: list[float] = []
        returns: list[float] = []
        outcomes: list[float] = []
        for i, sequence in enumerate(self.sequences):
            if not sequence:
                continue
            # Bootstrap from the decision under way: an interaction or a frontier walk.
            in_progress = runner.in_progress(i)
            last_value = in_progress.value if in_progress is not None else 0.0
            rewards = np.array([[t.reward] for t in sequence], dtype=np.float32)
            values = np.array([[t.decision.value] for t in sequence], dtype=np.float32)
            dones = np.array([[float(t.done)] for t in sequence], dtype=np.float32)
            # SMDP discounting: an interaction that took k low-level steps discounts
            # by gamma**k, so long failures cost value; else gamma per decision.
            steps = np.array([[t.steps if self.discount_per_step else 1] for t in sequence])
            gammas = np.power(self.config.gamma, np.maximum(steps, 1)).astype(np.float32)
            adv, ret = compute_gae(
                rewards,
                values,
                dones,
                np.array([last_value], np.float32),
                gammas,
                self.config.gae_lambda,
            )
            decisions.extend(t.decision for t in sequence)
            advantages.extend(float(a) for a in adv[:, 0])
            returns.extend(float(r) for r in ret[:, 0])
            outcomes.extend(
                float("nan") if t.interaction == EXPLORE or t.judged else float(t.success)
                for t in sequence
            )
            sequence.clear()
        return decisions, advantages, returns, outcomes

    def optimize(self, shares: list[Prepared]) -> dict[str, float]:
        """The PPO update on the prepared shares of one batch."""
        decisions = [d for share_ in shares for d in share_[0]]
        advantages = [a for share_ in shares for a in share_[1]]
        returns = [r for share_ in shares for r in share_[2]]
        old_logprobs = torch.tensor([d.logprob for d in decisions], dtype=torch.float32)
        # The keys that find repeated graphs, once. Each minibatch's activated copies
        # come from one compiled pass (activation_batches), the same arrays as
        # stacking each decision's activation_batch, built once: a 512-decision
        # update's 32 minibatches took 21.4 ms that way, 6.0 ms this way.
        keys = [score_key(d.type_graph, d.candidates) for d in decisions]

        def evaluate(idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            rows = idx.tolist()
            logprob, entropy, chosen_value, _ = self.recommender.evaluate(
                [decisions[j] for j in rows], None, [keys[j] for j in rows]
            )
            return logprob, entropy, chosen_value

        logs = _ppo(self, evaluate, self.recommender.policy, old_logprobs, advantages, returns)
        if self.recommender.policy.config.feasibility_head:
            outcomes = [o for share_ in shares for o in share_[3]]
            logs.update(self._fit_feasibility(decisions, outcomes))
        return {f"meta/{k}": v for k, v in logs.items()}

    def _fit_feasibility(
        self, decisions: list[Decision], outcomes: list[float]
    ) -> dict[str, float]:
        """Train the feasibility head (and the layers under it) on the batch's attempted
        interactions: binary cross-entropy of the chosen (object, interaction)'s
        predicted chance against whether it succeeded. As many epochs and the same
        minibatch size as PPO, with the meta optimiser."""
        labelled = [j for j, o in enumerate(outcomes) if not np.isnan(o)]
        if not labelled:
            return {}
        targets = torch.tensor([outcomes[j] for j in labelled], dtype=torch.float32)
        size = len(labelled)
        minibatch = max(1, min(self.config.minibatch_size, size))
        parameters = list(self.recommender.policy.parameters())
        losses, correct, steps = 0.0, 0.0, 0
        for epoch in range(self.config.epochs):
            order = torch.randperm(size, generator=self.generator)
            for start in range(0, size, minibatch):
                rows = order[start : start + minibatch].tolist()
                chosen = [decisions[labelled[r]] for r in rows]
                predicted = self.recommender.feasibility_logits(chosen)
                target = targets[rows]
                loss = torch.nn.functional.binary_cross_entropy_with_logits(predicted, target)
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                clip_and_step(self.optimizer, parameters, self.config.max_grad_norm)
                losses += float(loss.detach())
                if epoch == self.config.epochs - 1:
                    correct += float(((predicted.detach() > 0).float() == target).sum())
                steps += 1
        return {
            "losses/feasibility_bce": losses / steps,
            "feasibility/accuracy": correct / size,
            "feasibility/success_rate": float(targets.mean()),
        }


class SkillLearner:
    """PPO for one interaction policy on the phases it executed."""

    def __init__(
        self,
        name: str,
        policy: torch.nn.Module,
        config: PPOConfig,
        batch_steps: int,
        seed: int,
        optimizer: torch.optim.Optimizer | None = None,
    ) -> None:
        self.name = name
        self.policy = policy
        self.config = config
        self.batch_steps = batch_steps
        self.optimizer = optimizer or adam(policy.parameters(), config.lr)
        self.generator = torch.Generator().manual_seed(seed)
        self.segments: list[Segment] = []
        self.updates = 0

    def add(self, segment: Segment) -> None:
        if segment.record and segment.actions:
            self.segments.append(segment)

    def take_segments(self) -> list[Segment]:
        """Hand the gathered segments over (a collector sends them to its trainer)."""
        segments, self.segments = self.segments, []
        return segments

    def ready(self) -> bool:
        return sum(len(s.actions) for s in self.segments) >= self.batch_steps

    def update(self) -> dict[str, float]:
        obs, actions, logprobs, advantages, returns = [], [], [], [], []
        for s in self.segments:
            adv, ret = segment_gae(s.rewards, s.values, self.config.gamma, self.config.gae_lambda)
            obs.extend(s.obs)
            actions.extend(s.actions)
            logprobs.extend(s.logprobs)
            advantages.extend(adv)
            returns.extend(ret)
        self.segments.clear()
        evaluate = categorical_evaluate(
            self.policy, torch.from_numpy(np.stack(obs)), torch.tensor(actions)
        )
        logs = _ppo(self, evaluate, self.policy, logprobs, advantages, returns)
        return {f"skill/{self.name}/{k}": v for k, v in logs.items()}


def _ppo(
    learner: MetaLearner | SkillLearner,
    evaluate: Any,
    module: torch.nn.Module,
    logprobs: Any,
    advantages: Any,
    returns: Any,
) -> dict[str, float]:
    """One PPO update of ``module`` with the learner's optimiser, config and generator
    (sampled log-probabilities, advantages and returns as float32 sequences)."""

    def floats(values: Any) -> torch.Tensor:
        return torch.as_tensor(np.asarray(values, dtype=np.float32))

    logs = ppo_update(
        evaluate,
        learner.optimizer,
        module.parameters(),
        floats(logprobs),
        floats(advantages),
        floats(returns),
        learner.config,
        learner.generator,
    )
    learner.updates += 1
    return logs


Update = Callable[[], dict[str, float]]


def cores_for_overlap() -> bool:
    """Whether the cores this process may run on hold two updates side by side, each
    with torch's intra-op threads: on fewer, the two would share a core and gain
    nothing."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity outside Linux
        cores = os.cpu_count() or 1
    return cores >= 2 * torch.get_num_threads()


def _disjoint(meta: MetaLearner | None, skills: dict[str, SkillLearner]) -> bool:
    """No parameter, optimiser or generator is shared by two learners."""
    learners: list[MetaLearner | SkillLearner] = [*skills.values()]
    modules = [learner.policy for learner in learners]
    if meta is not None:
        learners.append(meta)
        modules.append(meta.recommender.policy)
    params = [id(p) for module in modules for p in module.parameters()]
    states = [
        id(p)
        for learner in learners
        for group in learner.optimizer.param_groups
        for p in group["params"]
    ]
    return (
        len(set(params)) == len(params)
        and len(set(states)) == len(states)
        and len({id(learner.optimizer) for learner in learners}) == len(learners)
        and len({id(learner.generator) for learner in learners}) == len(learners)
    )


class KixTrainer:
    """Meta-policy (and optionally skill) learning on N environments.

    Experience comes from :attr:`rollouts` (:mod:`kix_cli.learning.rollouts`): this
    trainer's own runner collects in-process, and ``remote(collect_share)`` may build
    the collectors of the run's other shares (Ray actors,
    :mod:`kix_cli.learning.ray_rollouts`), which collect beside it; or ``rollouts``
    collects every environment elsewhere (overlapped actors, while this trainer
    updates) and ``runner`` is ``None``. Call :meth:`close` when done to stop them.
    """

    #: Run the meta update and the skills' updates in two threads (the same results).
    #: ``None``: when :func:`cores_for_overlap` says the cores allow, asked at every
    #: update. Off: with other runs on the cores it measured no faster
    #: (docs/performance.md), and it has not been measured with a core free.
    overlap_updates: bool | None = False

    def __init__(
        self,
        runner: KixRunner | None,
        meta: MetaLearner | None,
        skills: dict[str, SkillLearner],
        rollouts: Rollouts | None = None,
        remote: Callable[[Callable[[], Share]], Rollouts] | None = None,
    ) -> None:
        if (runner is None) == (rollouts is None):
            raise ValueError("a KixTrainer collects with its runner or its rollouts, not both")
        self.runner = runner
        self.meta = meta
        self.skills = skills
        self.stats = RunStats()
        # What this trainer's own share recorded since its last collect_share().
        self._share_stats = RunStats()
        self.frames = 0
        # Started at the first overlapped update (a collecting actor's trainer never
        # updates), kept until close().
        self._pool: ThreadPoolExecutor | None = None
        self._learners_disjoint = _disjoint(meta, skills)
        self.rollouts: Rollouts
        if rollouts is not None:
            self.rollouts = rollouts
        elif remote is not None:  # other shares collected remotely, beside this one
            self.rollouts = remote(self.collect_share)
        else:
            self.rollouts = LocalRollouts(self.collect_share)

    def close(self) -> None:
        """Stop the collectors that are not this process (a no-op in-process) and the
        update thread."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self.rollouts.close()

    def collect_share(self) -> Share:
        """Tick this trainer's runner until its meta learner has a full batch share:
        (prepared decisions, skill segments, statistics events, frames)."""
        # Scores cached before the weights changed (an update here, weights loaded in
        # an actor) are stale.
        self.runner.recommender.clear_cache()
        target = self.meta.batch_decisions if self.meta is not None else 1
        gathered = frames = 0
        stats = self._share_stats
        while gathered < target:
            result = self.runner.tick()
            frames += result.frames
            for i, transition in result.transitions:
                gathered += 1
                stats.add_decision(transition.interaction, transition.success, transition.steps)
                if self.meta is not None:
                    self.meta.add(i, transition)
            for segment in result.segments:
                stats.add_outcome(segment.skill, segment.success)
                if segment.skill in self.skills:
                    self.skills[segment.skill].add(segment)
            for episode in result.episodes:
                stats.add_episode(
                    episode.env_return, episode.success, episode.length, episode.meta_return
                )
        prepared = self.meta.prepare(self.runner) if self.meta is not None else None
        segments = {name: learner.take_segments() for name, learner in self.skills.items()}
        return prepared, segments, stats.drain(), frames

    def _take(self, result: Share, prepared: list[Prepared]) -> None:
        """Merge one share of the batch."""
        share_, segments, events, frames = result
        if share_ is not None:
            prepared.append(share_)
        for name, gathered in segments.items():
            if name in self.skills:
                self.skills[name].segments.extend(gathered)
        self.stats.replay(events)
        self.frames += frames

    def train_iteration(self) -> dict[str, float]:
        prepared: list[Prepared] = []
        for result in self.rollouts.collect():
            self._take(result, prepared)
        self.stats.drain()
        updates: list[Update] = []
        if self.meta is not None:
            meta = self.meta
            updates.append(lambda: meta.optimize(prepared))
        # A skill's readiness is its own segments': no other update changes it.
        updates.extend(learner.update for learner in self.skills.values() if learner.ready())
        logs: dict[str, float] = {}
        for update_logs in self._run_updates(updates):  # in the order a single thread runs them
            logs.update(update_logs)
        logs.update({f"charts/{k}": v for k, v in self.stats.summary().items()})
        return logs

    def _overlap(self) -> bool:
        wanted = self.overlap_updates
        if wanted is None:
            wanted = cores_for_overlap()
        return wanted and self._learners_disjoint

    def _run_updates(self, updates: list[Update]) -> list[dict[str, float]]:
        """Each update's logs, in order. Overlapped: the first (the meta update) here,
        the others in the worker from the front, while this thread, once done, takes
        those not yet started from the back. Every update has finished (or never
        started) when this returns or raises, so nothing writes parameters while a
        checkpoint is saved or weights are sent to collectors."""
        if len(updates) < 2 or not self._overlap():
            return [update() for update in updates]
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="kix-update")
        threads = torch.get_num_threads()

        def beside(update: Update) -> Update:
            def run() -> dict[str, float]:
                # Under OpenMP the intra-op thread count is per thread: a worker keeps
                # the count it first saw, and a different count changes reductions.
                if torch.get_num_threads() != threads:
                    torch.set_num_threads(threads)
                return update()

            return run

        futures: list[Future[dict[str, float]]] = [
            self._pool.submit(beside(update)) for update in updates[1:]
        ]
        done: dict[int, dict[str, float]] = {}
        try:
            done[0] = updates[0]()
            for index in range(len(futures) - 1, -1, -1):
                if not futures[index].cancel():  # started: so are those before it
                    break
                done[index + 1] = updates[index + 1]()
            for index, future in enumerate(futures):
                if index + 1 not in done:
                    done[index + 1] = future.result()
        finally:
            for future in futures:
                future.cancel()
            wait(futures)
        return [done[index] for index in range(len(updates))]
