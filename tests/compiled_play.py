"""The play that the compiled-kernel tests compare against minigrid.

One batch holds every environment of the catalogue twice (:func:`catalogue`): one
copy plays random actions biased toward forward, pickup and toggle, the other follows
the privileged planner with some random actions mixed in. :class:`Play` keeps the
planners and the episode seeds, draws each step's actions and counts and resets the
episodes that end.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Callable, Sequence
from typing import Any

import gymnasium as gym
import numpy as np

from kix_cli.envs.catalog import ENVS
from kix_cli.envs.planner import PlannerError, PrivilegedPlanner

# left, right, forward, pickup, drop, toggle, done
BIAS = np.array([0.12, 0.12, 0.3, 0.16, 0.08, 0.2, 0.02])
_PLANNER_NOISE = 0.1  # share of random actions in the planned episodes


def tick_stepwise(runner: Any) -> tuple[Any, list[tuple[int, int]]]:
    """One ``runner.steps()`` tick driven by ``runner.envs[i].step``, as ``tick``
    drives it: its ``TickResult`` and the ``(environment, action)`` steps asked for."""
    pairs: list[tuple[int, int]] = []
    stepping = runner.steps()
    try:
        i, action = next(stepping)
        while True:
            pairs.append((i, action))
            i, action = stepping.send(runner.envs[i].step(action))
    except StopIteration as done:
        return done.value, pairs


def catalogue() -> list[str]:
    """Every environment of the catalogue twice: random, then planned play."""
    return [spec.name for spec in ENVS for _ in range(2)]


class Play:
    """Random play for the even environments, planned play for the odd ones; the
    episodes are seeded from ``seed * 10_000`` on, one seed each."""

    def __init__(self, envs: Sequence[gym.Env], seed: int) -> None:
        self.envs = list(envs)
        self.planners: list[PrivilegedPlanner | None] = [
            PrivilegedPlanner(env) if i % 2 else None for i, env in enumerate(self.envs)
        ]
        self.episode = seed * 10_000

    def reset(self, n: int) -> Any:
        """Environment ``n`` reset with the next episode's seed; its observation."""
        obs, _ = self.envs[n].reset(seed=self.episode)
        self.episode += 1
        return obs

    def actions(self, rng: np.random.Generator) -> np.ndarray:
        """One step's actions: random, the planner's where it plays (but for noise)."""
        actions = rng.choice(7, size=len(self.envs), p=BIAS)
        for i, planner in enumerate(self.planners):
            if planner is not None and rng.random() >= _PLANNER_NOISE:
                # A random action may have left a layout the planner cannot solve.
                with contextlib.suppress(PlannerError):
                    actions[i] = planner.act()
        return actions

    def end(
        self,
        n: int,
        reward: float,
        terminated: bool,
        truncated: bool,
        goal_moved: bool,
        seen: Counter[str],
    ) -> Any:
        """Count environment ``n``'s step in ``seen``; if its episode ended, reset it
        (and its planner) and return the new observation, else ``None``."""
        seen["goal moved"] += int(goal_moved)
        if terminated:
            seen["success" if reward > 0 else "terminated"] += 1
        if truncated:
            seen["truncated"] += 1
        if not (terminated or truncated):
            return None
        obs = self.reset(n)
        planner = self.planners[n]
        if planner is not None:
            planner.reset()
        return obs


def assert_seen(seen: Counter[str], events: Sequence[str]) -> None:
    """Each of ``events`` happened at least once."""
    for event in events:
        assert seen[event] > 0, (event, dict(seen))


def long_play(play: Callable[[int, int], Counter[str]]) -> Counter[str]:
    """The events of ``play(ticks, seed)`` over seeds 1 to 4, 2,600 ticks each (for
    the :func:`catalogue` batch, 104,000 steps in all)."""
    seen: Counter[str] = Counter()
    for seed in (1, 2, 3, 4):
        seen += play(2600, seed)
    return seen
