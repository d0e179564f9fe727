"""Algorithm 1 of the paper: collect meta and interaction experience, update both.

:class:`KixTrainer` drives a :class:`~kix_cli.execution.runner.KixRunner`. Meta-level
transitions are kept per environment in order, so GAE runs over each environment's
sequence of recommendations; an unfinished recommendation is carried over to the
next batch and bootstraps the sequence before it. Skill phases that finished are
the interaction policies' experience: each skill has its own PPO learner, its own
optimiser, and updates when it has gathered enough steps (or never, when frozen).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from kix_cli.execution.runner import KixRunner, MetaTransition, Segment
from kix_cli.interaction.recommender import Recommender
from kix_cli.learning.ppo import (
    PPOConfig,
    categorical_evaluate,
    compute_gae,
    ppo_update,
    segment_gae,
)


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
        self.optimizer = optimizer or torch.optim.Adam(params, lr=config.lr, eps=1e-5)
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
        decisions, advantages, returns = [], [], []
        for i, sequence in enumerate(self.sequences):
            if not sequence:
                continue
            in_progress = runner.attempts[i]
            last_value = in_progress.decision.value if in_progress is not None else 0.0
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
            advantages.extend(adv[:, 0])
            returns.extend(ret[:, 0])
            sequence.clear()
        old_logprobs = torch.tensor([d.logprob for d in decisions], dtype=torch.float32)

        def evaluate(idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            logprob, entropy, chosen_value, _ = self.recommender.evaluate(
                [decisions[int(j)] for j in idx]
            )
            return logprob, entropy, chosen_value

        logs = ppo_update(
            evaluate,
            self.optimizer,
            self.recommender.policy.parameters(),
            old_logprobs,
            torch.tensor(np.array(advantages, dtype=np.float32)),
            torch.tensor(np.array(returns, dtype=np.float32)),
            self.config,
            self.generator,
        )
        self.updates += 1
        return {f"meta/{k}": v for k, v in logs.items()}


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
        self.optimizer = optimizer or torch.optim.Adam(policy.parameters(), lr=config.lr, eps=1e-5)
        self.generator = torch.Generator().manual_seed(seed)
        self.segments: list[Segment] = []
        self.updates = 0

    def add(self, segment: Segment) -> None:
        if segment.record and segment.actions:
            self.segments.append(segment)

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
        logs = ppo_update(
            evaluate,
            self.optimizer,
            self.policy.parameters(),
            torch.tensor(logprobs, dtype=torch.float32),
            torch.tensor(np.array(advantages, dtype=np.float32)),
            torch.tensor(np.array(returns, dtype=np.float32)),
            self.config,
            self.generator,
        )
        self.updates += 1
        return {f"skill/{self.name}/{k}": v for k, v in logs.items()}


@dataclass
class KixStats:
    """Running statistics over the most recent episodes and attempts."""

    window: int = 200

    def __post_init__(self) -> None:
        self.returns: deque[float] = deque(maxlen=self.window)
        self.successes: deque[float] = deque(maxlen=self.window)
        self.meta_returns: deque[float] = deque(maxlen=self.window)
        self.lengths: deque[int] = deque(maxlen=self.window)
        self.skill_outcomes: dict[str, deque[float]] = {}
        self.episodes = 0

    def summary(self) -> dict[str, float]:
        def mean(values: deque) -> float:
            return float(np.mean(values)) if values else float("nan")

        out = {
            "success_rate": mean(self.successes),
            "mean_return": mean(self.returns),
            "meta_return": mean(self.meta_returns),
            "mean_length": mean(self.lengths),
        }
        for name, outcomes in sorted(self.skill_outcomes.items()):
            out[f"skill_success/{name}"] = mean(outcomes)
        return out


class KixTrainer:
    """Meta-policy (and optionally skill) learning on N environments."""

    def __init__(
        self,
        runner: KixRunner,
        meta: MetaLearner | None,
        skills: dict[str, SkillLearner],
    ) -> None:
        self.runner = runner
        self.meta = meta
        self.skills = skills
        self.stats = KixStats()
        self.frames = 0

    def collect(self) -> None:
        """Tick the runner until the meta learner has a full batch."""
        target = self.meta.batch_decisions if self.meta is not None else 1
        gathered = 0
        while gathered < target:
            result = self.runner.tick()
            self.frames += result.frames
            for i, transition in result.transitions:
                gathered += 1
                if self.meta is not None:
                    self.meta.add(i, transition)
            for segment in result.segments:
                self.stats.skill_outcomes.setdefault(
                    segment.skill, deque(maxlen=self.stats.window)
                ).append(float(segment.success))
                if segment.skill in self.skills:
                    self.skills[segment.skill].add(segment)
            for episode in result.episodes:
                self.stats.episodes += 1
                self.stats.returns.append(episode.env_return)
                self.stats.successes.append(float(episode.success))
                self.stats.meta_returns.append(episode.meta_return)
                self.stats.lengths.append(episode.length)

    def train_iteration(self) -> dict[str, float]:
        self.collect()
        logs: dict[str, float] = {}
        if self.meta is not None:
            logs.update(self.meta.update(self.runner))
        for learner in self.skills.values():
            if learner.ready():
                logs.update(learner.update())
        logs.update({f"charts/{k}": v for k, v in self.stats.summary().items()})
        return logs
