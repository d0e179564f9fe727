"""PPO on plain image observations: BASE on a task, and skill pretraining on scenes.

Both are "one CNN actor-critic, N environments, fixed-length rollouts": the
environments return (C, 7, 7) float32 observations and take MiniGrid's discrete
actions. :class:`FlatCollector` collects ``rollout_steps`` steps from every environment of a
share with one batched forward pass per step; :class:`FlatPPO`, the learner, merges
the shares and runs the shared PPO update (as the meta stage's
:class:`~kix_cli.learning.kix.KixTrainer` keeps its runner and learners apart).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from kix_cli.execution.inference import log_softmax, policy_forward
from kix_cli.learning.ppo import PPOConfig, adam, categorical_evaluate, compute_gae, ppo_update
from kix_cli.learning.rollouts import LocalRollouts, Rollouts, Share
from kix_cli.learning.stats import RunStats


class ImageObservation(gym.ObservationWrapper):
    """BASE's input: MiniGrid's 7x7x3 encoding as a (3, 7, 7) float32 array."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.observation_space = gym.spaces.Box(0, 255, (3, 7, 7), np.float32)

    def observation(self, observation: dict[str, Any]) -> np.ndarray:
        return np.ascontiguousarray(observation["image"].transpose(2, 0, 1), dtype=np.float32)


class FlatCollector:
    """One share's collection: ``rollout_steps`` steps of ``policy`` on ``envs``
    (environments ``first_env`` onwards of the run), one batched forward pass per step,
    actions drawn from ``generator``. What a Ray actor runs; :class:`FlatPPO` updates."""

    def __init__(
        self,
        envs: list[gym.Env],
        policy: nn.Module,
        config: PPOConfig,
        rollout_steps: int,
        seed: int,
        generator: torch.Generator,
        first_env: int = 0,
        engine: Callable[[list[gym.Env]], Any] | None = None,
    ) -> None:
        self.envs = list(envs)
        self._forward = policy_forward(policy)  # numpy for the paper's CNN
        self.config = config
        self.rollout_steps = rollout_steps
        self.generator = generator
        # Episodes this share finished since its last collect_share().
        self._share_stats = RunStats()
        # Environment i resets with seed + i however the environments are shared out.
        obs = [env.reset(seed=seed + first_env + i)[0] for i, env in enumerate(self.envs)]
        self._obs = np.stack(obs)
        # A compiled engine (``engine(envs)`` after the resets: the stage hands in
        # one of envs/compiled_flat's) steps every environment in one call, minigrid
        # still resetting them: the same observations, rewards and ends as their own
        # steps, for BASE's tasks and built-in skills' scenes.
        self._engine: Any = engine(self.envs) if engine is not None else None
        self._episode_return = np.zeros(len(self.envs), dtype=np.float64)
        self._episode_length = np.zeros(len(self.envs), dtype=np.int64)

    def _success(self, info: dict[str, Any], reward: float, terminated: bool) -> bool:
        if "success" in info:
            return bool(info["success"])
        return bool(terminated and reward > 0)  # MiniGrid rewards only reaching the goal

    def _step(self, actions: np.ndarray) -> tuple[np.ndarray, ...]:
        """Every environment's step by its action, as (observations, rewards,
        terminated, truncated, successes) arrays: minigrid's steps, or an engine's one
        compiled call (which gives them so)."""
        if self._engine is not None:
            return self._engine.step(actions)
        outcomes = [env.step(int(a)) for env, a in zip(self.envs, actions)]
        obs, reward, terminated, truncated, info = zip(*outcomes)
        success = [self._success(i, r, t) for i, r, t in zip(info, reward, terminated)]
        return (
            np.stack(obs),
            np.asarray(reward, dtype=np.float64),
            np.asarray(terminated, dtype=bool),
            np.asarray(truncated, dtype=bool),
            np.asarray(success, dtype=bool),
        )

    def _reset(self, i: int) -> tuple[np.ndarray, dict]:
        """Environment ``i``'s next episode (on minigrid, and with an engine reloaded
        into its compiled grids)."""
        if self._engine is None:
            return self.envs[i].reset()
        return self._engine.reset(i)

    def collect_share(self) -> Share:
        """One rollout of this collector's environments: (arrays, statistics events,
        frames), what :meth:`FlatPPO.collect` merges from every share."""
        steps, n = self.rollout_steps, len(self.envs)
        obs_buf = np.zeros((steps, n, *self._obs.shape[1:]), dtype=np.float32)
        actions = np.zeros((steps, n), dtype=np.int64)
        logprobs = np.zeros((steps, n), dtype=np.float32)
        values = np.zeros((steps, n), dtype=np.float32)
        rewards = np.zeros((steps, n), dtype=np.float32)
        dones = np.zeros((steps, n), dtype=np.float32)
        for t in range(steps):
            obs_buf[t] = self._obs
            logits, values[t] = self._forward(self._obs)
            actions[t] = _sample(torch.from_numpy(logits), self.generator).numpy()
            logprobs[t] = log_softmax(logits)[np.arange(n), actions[t]]
            obs, reward, terminated, truncated, success = self._step(actions[t])
            rewards[t] = reward
            self._episode_return += reward
            self._episode_length += 1
            self._obs[:] = obs
            for i in np.flatnonzero(terminated | truncated).tolist():
                self._share_stats.add_episode(
                    self._episode_return[i], bool(success[i]), int(self._episode_length[i])
                )
                self._episode_return[i] = 0.0
                self._episode_length[i] = 0
                self._obs[i] = self._reset(i)[0]
                # Truncation is treated as an end too: the time limit is part of the
                # task (an interaction's budget, an episode's max_steps).
                dones[t, i] = 1.0
        last_values = self._forward(self._obs)[1]
        advantages, returns = compute_gae(
            rewards, values, dones, last_values, self.config.gamma, self.config.gae_lambda
        )
        arrays = {
            "obs": obs_buf.reshape(steps * n, *obs_buf.shape[2:]),
            "actions": actions.reshape(-1),
            "logprobs": logprobs.reshape(-1),
            "advantages": advantages.reshape(-1),
            "returns": returns.reshape(-1),
        }
        return arrays, self._share_stats.drain(), steps * n


def stream_generator(seed: int, stream: int) -> torch.Generator:
    """The generator of share ``stream``: each share of the environments samples from
    its own stream, and the learner shuffles its minibatches with share 0's."""
    return torch.Generator().manual_seed(seed + 104_729 * stream)


class FlatPPO:
    """A CNN actor-critic trained with PPO on a list of environments: the learner.

    This process collects with a :class:`FlatCollector` of ``envs`` (environments
    ``first_env`` onwards of the run, sampling from stream ``stream``).
    ``remote(collect_share)`` builds the collectors of the run's other shares (Ray
    actors, :mod:`kix_cli.learning.ray_rollouts`), which collect beside this one;
    ``rollouts`` collects every environment elsewhere (overlapped actors) and ``envs``
    is then empty. :meth:`collect` merges the shares, :meth:`update` is PPO. Call
    :meth:`close` when done to stop the collectors.
    """

    def __init__(
        self,
        envs: list[gym.Env],
        policy: nn.Module,
        config: PPOConfig,
        rollout_steps: int,
        seed: int,
        optimizer: torch.optim.Optimizer | None = None,
        first_env: int = 0,
        stream: int = 0,
        remote: Callable[[Callable[[], Share]], Rollouts] | None = None,
        rollouts: Rollouts | None = None,
        engine: Callable[[list[gym.Env]], Any] | None = None,
    ) -> None:
        if rollouts is not None and (envs or remote is not None):
            raise ValueError("a FlatPPO collects with its environments or its rollouts, not both")
        self.policy = policy
        self.config = config
        self.optimizer = optimizer or adam(policy.parameters(), config.lr)
        # One generator for this process's action draws and the update's shuffles, in
        # the order they happen (a seed reproduces the run).
        self.generator = stream_generator(seed, stream)
        self.stats = RunStats()
        self.frames = 0
        self.updates = 0
        self.collector: FlatCollector | None = None
        self.rollouts: Rollouts
        if rollouts is not None:
            self.rollouts = rollouts
            return
        self.collector = FlatCollector(
            envs, policy, config, rollout_steps, seed, self.generator, first_env, engine
        )
        if remote is not None:
            self.rollouts = remote(self.collector.collect_share)
        else:
            self.rollouts = LocalRollouts(self.collector.collect_share)

    def close(self) -> None:
        """Stop the collectors that are not this process (a no-op in-process)."""
        self.rollouts.close()

    def collect(self) -> dict[str, torch.Tensor]:
        """One rollout of ``rollout_steps`` steps from every environment (all shares).

        With overlapped rollouts it is the rollout collected during the last update,
        and the next one starts with the current weights."""
        parts = []
        for arrays, events, frames in self.rollouts.collect():
            # An actor's arrays arrive read-only (Ray maps them from its object
            # store): those are copied, this process's own are used as they are.
            parts.append(
                {k: torch.from_numpy(np.require(v, requirements="W")) for k, v in arrays.items()}
            )
            self.stats.replay(events)
            self.frames += frames
        self.stats.drain()
        if len(parts) == 1:
            return parts[0]
        return {key: torch.cat([part[key] for part in parts]) for key in parts[0]}

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """The PPO update on one collected batch."""
        evaluate = categorical_evaluate(self.policy, batch["obs"], batch["actions"])
        logs = ppo_update(
            evaluate,
            self.optimizer,
            self.policy.parameters(),
            batch["logprobs"],
            batch["advantages"],
            batch["returns"],
            self.config,
            self.generator,
        )
        self.updates += 1
        return logs

    def train_iteration(self) -> dict[str, float]:
        """collect() then update(); returns the update's logs plus episode statistics."""
        logs = self.update(self.collect())
        logs.update({f"charts/{k}": v for k, v in self.stats.summary().items()})
        return logs


def _sample(logits: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Sample from categorical logits with an explicit generator (reproducible runs)."""
    probs = torch.softmax(logits, dim=-1)
    return torch.multinomial(probs, 1, generator=generator).squeeze(-1)
