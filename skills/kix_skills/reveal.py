"""``reveal``: open a box so that its content is exposed."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kix_registry import InteractionState, Skill, hookimpl


class Reveal(Skill):
    name = "reveal"
    description = "Toggle the target box so it is replaced by its content."
    applies_to = ("box",)
    step_budget = 8
    order = 40

    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        # MiniGrid replaces a toggled box by its content: the box has left the grid and
        # its cell now holds what the box held (nothing, for an empty box).
        if not before.target_present or after.target_present or after.target_carried:
            return False
        return after.cell_pos == before.target_pos and after.cell == before.target.contains


@hookimpl
def register_skills(register: Callable[[Skill], None]) -> None:
    register(Reveal())
