"""The fixed choices of a run's text settings, and the defaults the command line
shows, in a module that imports nothing, so ``--help`` lists them without importing
torch."""

from __future__ import annotations

AGENTS: tuple[str, ...] = ("kix-r", "kix-a", "base")
STAGES: tuple[str, ...] = ("all", "skills", "meta")
#: The presets; the first is the default. ``declared`` was called ``default`` before
#: ``learned`` became the default (checkpoints that say ``default`` mean ``declared``).
PRESETS: tuple[str, ...] = ("learned", "declared", "paper")
DEFAULT_PRESET = PRESETS[0]
#: Former preset names, and what they are called now.
RENAMED_PRESETS: dict[str, str] = {"default": "declared"}
META_DISCOUNTS: tuple[str, ...] = ("steps", "decision")
EXPLORE_MODES: tuple[str, ...] = ("step", "frontier", "revisit", "directed")
#: What decides at the meta level when acting: the trained network, or the uniform
#: control (every decision uniform among the pairs the masks allow).
META_POLICIES: tuple[str, ...] = ("trained", "uniform")
#: Environments in lockstep per evaluation process (``kix eval --envs``). A tick's
#: work is a few batched calls whose fixed cost the environments share: 128 took 0.93x
#: the CPU of 64 for the same 1,200 Task 0 episodes, and 256 no less than 128
#: (docs/performance.md).
EVAL_ENVS = 128

#: The settings that take one of a few names, and those names.
CHOICES: dict[str, tuple[str, ...]] = {
    "agent": AGENTS,
    "stage": STAGES,
    "preset": PRESETS,
    "meta_discount": META_DISCOUNTS,
    "explore_mode": EXPLORE_MODES,
}


def current_preset_name(name: object) -> object:
    """A preset's name now: a stored config or file written before a rename means the
    preset it named then (``default`` is ``declared``); any other value as it is."""
    return RENAMED_PRESETS.get(name, name) if isinstance(name, str) else name


def renamed_hint(setting: str, value: object) -> str:
    """What to add to the complaint about a value outside a setting's choices when it
    is a former name (``--preset default``): its name now."""
    if setting == "preset" and isinstance(value, str) and value in RENAMED_PRESETS:
        return (
            f" (the preset {value!r} is now called {RENAMED_PRESETS[value]!r}; "
            f"the default is now {DEFAULT_PRESET!r})"
        )
    return ""
