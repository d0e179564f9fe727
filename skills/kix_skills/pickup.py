"""``pickup``: pick the target up."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kix_registry import InteractionState, Skill, hookimpl


class Pickup(Skill):
    name = "pickup"
    description = "Pick up the target object so the agent carries it."
    applies_to = ("key", "ball", "box")
    step_budget = 8
    requires = ("empty-hands",)  # MiniGrid picks up only with empty hands
    order = 50

    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        # Newly carried: holding it already is not a pickup (and must earn no reward).
        return after.target_carried and not before.target_carried


@hookimpl
def register_skills(register: Callable[[Skill], None]) -> None:
    register(Pickup())
