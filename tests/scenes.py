"""Hand-built MiniGrid scenes for exact knowledge-graph tests."""

from __future__ import annotations

from collections.abc import Callable

import torch
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import WorldObj
from minigrid.minigrid_env import MiniGridEnv

from kix_cli.knowledge import ObjectViewWrapper


class Scene(MiniGridEnv):
    """A walled room; ``build(env)`` places objects and the agent."""

    def __init__(self, build: Callable[[Scene], None], size: int = 11) -> None:
        self._build = build
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: "scene"),
            width=size,
            height=size,
            max_steps=100,
            see_through_walls=False,
            agent_view_size=7,
        )

    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        self.mission = "scene"
        self._build(self)


def scene(
    build: Callable[[Scene], None], carrying: WorldObj | None = None, size: int = 11
) -> tuple[ObjectViewWrapper, dict]:
    """The wrapped scene and its first observation (with ``carrying`` in hand)."""
    env = ObjectViewWrapper(Scene(build, size))
    obs, _ = env.reset(seed=0)
    if carrying is not None:
        # minigrid's reset() empties the agent's hands after _gen_grid, so hand it over
        # now and observe again through the wrapper.
        env.unwrapped.carrying = carrying
        obs = env._add_ids(env.unwrapped.gen_obs())
    return env, obs


class FixedAction(torch.nn.Module):
    """A stand-in skill policy that always takes one MiniGrid action."""

    def __init__(self, action: int) -> None:
        super().__init__()
        self.action = action

    def forward(self, obs: torch.Tensor):
        logits = torch.full((obs.shape[0], 7), -30.0)
        logits[:, self.action] = 30.0
        return logits, torch.zeros(obs.shape[0])
