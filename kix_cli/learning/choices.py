"""The fixed choices of a run's text settings, in a module that imports nothing, so
the command line can list them in ``--help`` without importing torch."""

from __future__ import annotations

AGENTS: tuple[str, ...] = ("kix-r", "kix-a", "base")
STAGES: tuple[str, ...] = ("all", "skills", "meta")
PRESETS: tuple[str, ...] = ("default", "paper", "learned")
META_DISCOUNTS: tuple[str, ...] = ("steps", "decision")
EXPLORE_MODES: tuple[str, ...] = ("step", "frontier", "revisit", "directed")
#: What decides at the meta level when acting: the trained network, or the uniform
#: control (every decision uniform among the pairs the masks allow).
META_POLICIES: tuple[str, ...] = ("trained", "uniform")

#: The settings that take one of a few names, and those names.
CHOICES: dict[str, tuple[str, ...]] = {
    "agent": AGENTS,
    "stage": STAGES,
    "preset": PRESETS,
    "meta_discount": META_DISCOUNTS,
    "explore_mode": EXPLORE_MODES,
}
