"""``drop``: put the carried target down in the cell in front."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kix_registry import InteractionState, Skill, hookimpl


class Drop(Skill):
    name = "drop"
    description = "Put the carried object down in front of the agent, blocking no doorway."
    applies_to = ("key", "ball", "box")
    step_budget = 8
    carried = "only"
    order = 60

    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        if before.carrying is None or after.carrying is not None:
            return False
        # Dropped next to a door, an object can block the way through it (as the balls
        # of ObstructedMaze do); that is not the clean drop an interaction asks for.
        if after.front_next_to_door:
            return False
        if before.target_carried:
            # The target is the carried object: it must be the very object now in front.
            return after.target_in_front
        return after.front == before.carrying


@hookimpl
def register_skills(register: Callable[[Skill], None]) -> None:
    register(Drop())
