"""The unblock skill on a hand-built doorway: a ball in front of a closed door."""

from __future__ import annotations

import pytest
from kix_registry import InteractionState
from kix_registry.manager import discover
from kix_registry.skill import check_skill
from kix_skill_unblock import Unblock
from minigrid.core.actions import Actions
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Door
from minigrid.minigrid_env import MiniGridEnv

BALL, DOOR = (4, 3), (5, 3)


class Doorway(MiniGridEnv):
    """A walled room, the agent at (3, 3) facing east, a ball at (4, 3), a door behind it."""

    def __init__(self) -> None:
        super().__init__(
            mission_space=MissionSpace(mission_func=lambda: "unblock"),
            width=8,
            height=7,
            max_steps=50,
            agent_view_size=7,
        )

    def _gen_grid(self, width: int, height: int) -> None:
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        self.grid.set(*BALL, Ball("blue"))
        self.grid.set(*DOOR, Door("yellow"))
        self.agent_pos, self.agent_dir = (3, 3), 0
        self.mission = "unblock"


def run(actions: list[int]) -> tuple[InteractionState, InteractionState, object]:
    env = Doorway()
    env.reset(seed=0)
    ball = env.grid.get(*BALL)
    before = InteractionState.from_env(env, ball)
    for action in actions:
        env.step(action)
    return before, InteractionState.from_env(env, ball, previous=before), ball


def test_contract_is_valid():
    check_skill(Unblock())
    assert Unblock().applies_to == ("ball",)


def test_pick_turn_drop_clears_the_doorway():
    before, after, ball = run([Actions.pickup, Actions.left, Actions.drop])
    assert after.target_pos == (3, 2) and after.carrying is None
    assert Unblock().succeeded(before, after, ball)


@pytest.mark.parametrize(
    "actions",
    [[], [Actions.pickup], [Actions.pickup, Actions.left], [Actions.toggle]],
    ids=["nothing", "still-carried", "turned-but-carried", "toggle"],
)
def test_not_done_until_the_ball_is_put_down_elsewhere(actions):
    assert not Unblock().succeeded(*run(actions))


def test_fails_when_the_budget_runs_out():
    before, after, ball = run([Actions.pickup])
    assert Unblock().failed(before, after, ball, steps=Unblock.step_budget)


def test_discovered_through_its_entry_point():
    registry = discover(only=["kix-skill-unblock"])
    entry = registry.get("unblock")
    assert entry.distribution == "kix-skill-unblock" and registry.problems == []
