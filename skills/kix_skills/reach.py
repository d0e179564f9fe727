"""``reach``: bring the agent next to the target, facing it (KIX-R only)."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kix_registry import InteractionState, Skill, hookimpl


class Reach(Skill):
    name = "reach"
    description = "Walk to the target object and stop adjacent to it, facing it."
    applies_to = ("door", "key", "ball", "box")
    step_budget = 64
    reach_budget = 0
    # In KIX-A every interaction does its own reaching, so this skill is KIX-R's alone.
    variants = ("kix-r",)
    order = 10

    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        # Adjacent and facing is exactly "the target is the object in front".
        return after.target_in_front


@hookimpl
def register_skills(register: Callable[[Skill], None]) -> None:
    register(Reach())
