"""The hooks a kix plugin may implement.

Hooks receive a ``register`` callback instead of returning values, so the host owns
duplicate detection and can say which distribution registered what.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import pluggy

PROJECT_NAME = "kix"
ENTRY_POINT_GROUP = "kix.skills"

hookspec = pluggy.HookspecMarker(PROJECT_NAME)
hookimpl = pluggy.HookimplMarker(PROJECT_NAME)


@hookspec
def register_skills(register: Callable[[Any], None]) -> None:
    """Call ``register(skill)`` once for each :class:`~kix_registry.skill.Skill` instance."""


@hookspec
def register_architectures(register: Callable[[str, Callable[[dict], Any]], None]) -> None:
    """Call ``register(name, builder)``; ``builder(config)`` returns a torch policy module."""
