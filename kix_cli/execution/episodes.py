"""Whole episodes of a flat policy on a batch of environments, one seed each.

BASE's evaluation (:mod:`kix_cli.evaluate`) and each skill's evaluation on fresh
scenes (:func:`kix_cli.training.stages.evaluate_skill`) both play "N environments in
lockstep, one batched forward pass per step, sample, step every environment, start
the next seed where an episode ends". :func:`play_episodes` is that loop. Training's
collection (:meth:`kix_cli.learning.flat.FlatPPO.collect_share`) is the other kind:
a fixed number of steps whose every step is recorded for PPO, with episodes running
on across rollouts, so it keeps its own loop.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch


@dataclass
class PlayedEpisode:
    """How one episode ended."""

    seed: int
    episode_return: float
    length: int
    terminated: bool
    last_reward: float
    info: dict[str, Any]


def play_episodes(
    envs: Sequence[Any],
    logits_of: Callable[[np.ndarray], np.ndarray],
    seeds: Iterable[int],
    on_end: Callable[[PlayedEpisode], None],
    generator: torch.Generator | None = None,
) -> None:
    """Play one episode per seed of ``seeds``, ``len(envs)`` at a time.

    ``logits_of`` maps a batch of observations to action logits. With ``generator``
    every action of the batch is sampled from it in one call; without, each episode
    samples from its own generator seeded with the episode's seed, so an episode
    plays the same whichever environment (or process) runs it. ``on_end`` gets each
    finished episode, in the order they finish."""
    pending = iter(seeds)
    own = [torch.Generator() for _ in envs] if generator is None else []
    slots: list[int | None] = []
    obs: list[Any] = []
    for i, env in enumerate(envs):
        seed = next(pending, None)
        slots.append(seed)
        obs.append(env.reset(seed=seed)[0] if seed is not None else None)
        if seed is not None and own:
            own[i].manual_seed(seed)
    episode_return = [0.0] * len(envs)
    length = [0] * len(envs)
    while True:
        active = [i for i, seed in enumerate(slots) if seed is not None]
        if not active:
            return
        logits = logits_of(np.stack([obs[i] for i in active]))
        probs = torch.as_tensor(logits).softmax(-1)
        if generator is not None:
            actions = torch.multinomial(probs, 1, generator=generator).squeeze(-1)
        else:
            actions = torch.cat(
                [torch.multinomial(probs[row], 1, generator=own[i]) for row, i in enumerate(active)]
            )
        for row, i in enumerate(active):
            o, reward, terminated, truncated, info = envs[i].step(int(actions[row]))
            obs[i] = o
            episode_return[i] += reward
            length[i] += 1
            if not (terminated or truncated):
                continue
            on_end(
                PlayedEpisode(
                    int(slots[i]),  # type: ignore[arg-type]
                    episode_return[i],
                    length[i],
                    bool(terminated),
                    float(reward),
                    info,
                )
            )
            episode_return[i], length[i] = 0.0, 0
            slots[i] = next(pending, None)
            if slots[i] is not None:
                obs[i] = envs[i].reset(seed=slots[i])[0]
                if own:
                    own[i].manual_seed(slots[i])


__all__ = ["PlayedEpisode", "play_episodes"]
