"""``open-with-key``: unlock and open a locked door with the key in hand."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kix_registry import InteractionState, Skill, hookimpl


class OpenWithKey(Skill):
    name = "open-with-key"
    description = "Open a locked target door with a key of its colour."
    applies_to = ("door",)
    step_budget = 8
    requires = ("locked-door", "matching-key")  # a locked door opens only for its key
    order = 30

    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        return before.target.state == "locked" and after.target.state == "open"


@hookimpl
def register_skills(register: Callable[[Skill], None]) -> None:
    register(OpenWithKey())
