"""kix-skill-unblock: move an obstructing ball out of the way.

In MiniGrid's ObstructedMaze a ball often sits in the cell in front of a door, so the
door cannot be opened or walked through until the ball is moved. ``unblock`` is done
when the ball has left the cell it blocked and lies in the grid again, so the agent's
hands are free for the key or the door. Written only against ``kix_registry``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kix_registry import InteractionState, Skill, hookimpl

__version__ = "0.1.0"


class Unblock(Skill):
    name = "unblock"
    version = __version__
    description = "Move the target ball off the cell it blocks and put it down elsewhere."
    applies_to = ("ball",)
    # pick up, turn, drop, and a few steps of manoeuvring when the sides are walls
    step_budget = 16
    order = 70

    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        if not before.target_present or not after.target_present:
            return False  # it must start on the cell it blocks and end back in the grid
        return after.target_pos != before.target_pos


@hookimpl
def register_skills(register: Callable[[Skill], None]) -> None:
    register(Unblock())
