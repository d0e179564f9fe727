"""``open``: open a closed door."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from kix_registry import InteractionState, Skill, hookimpl


class Open(Skill):
    name = "open"
    description = "Toggle the target door from closed to open."
    applies_to = ("door",)
    step_budget = 8
    requires = ("closed-door",)  # toggling a locked door without its key does nothing
    order = 20

    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        # "Now open": a door that was already open does not count as opened.
        return before.target.state != "open" and after.target.state == "open"


@hookimpl
def register_skills(register: Callable[[Skill], None]) -> None:
    register(Open())
