"""The everyday settings: the table of which settings have a flag of their own on
``kix train`` and which ones ``kix ckpt info`` shows.

Each row names one setting (a :class:`~kix_cli.learning.config.TrainConfig` field,
or ``meta_ppo.lr`` and the like) and says how it appears: its flag's spelling, help
panel and one-line help, and whether the model card highlights it (for BASE runs
too, or only for the KIX agents, whose meta level the others are about). The flag's
type, default, range and choices are not written here: they are the field's, as
:mod:`kix_cli.learning.config` declares them and ``CHOICES`` lists them.

``kix train`` (and ``kix transfer``, for the rows it shares) builds its everyday
options from this table and maps what was typed into settings by it
(:func:`kix_cli.cli.options.setting_flags`); the model card's highlights
(:mod:`kix_cli.modelcard`) and ``--resume``'s option-to-setting names
(:mod:`kix_cli.cli.guards`) are read from it. Every other setting is
``--set KEY=VALUE`` or ``--config`` only. A new everyday flag is one row here.

This module and the config it reads import nothing heavy: the command line reads
them to build ``--help``.
"""

from __future__ import annotations

import typing
from dataclasses import MISSING, dataclass, fields
from typing import Any

from kix_cli.learning.ranges import Range, declared_range

# Help panels of kix train --help; a row without one is under typer's "Options".
RUN = "Run"
LEARNING = "Learning"


class _ConfigDefault:
    def __repr__(self) -> str:
        return "CONFIG_DEFAULT"


#: A flag whose default is its field's (shown in ``--help``). Other rows' flags
#: default to None, "not typed": the preset, ``--config`` or the checkpoint decides.
CONFIG_DEFAULT: Any = _ConfigDefault()


@dataclass(frozen=True)
class Everyday:
    """One everyday setting."""

    setting: str
    """The setting's name (``TrainConfig`` field, or ``meta_ppo.<field>`` etc.)."""
    flag: str | None = None
    """kix train's spelling (``--seed``; ``--on/--off`` for a switch); None: no flag."""
    help: str = ""
    panel: str | None = None
    default: Any = None
    """What the flag gives when not typed: None, or :data:`CONFIG_DEFAULT`, or a value
    in the flag's own form (``--env``'s short name)."""
    flag_range: bool = True
    """The flag refuses values outside the field's range itself (False: the command
    checks them, in its own words)."""
    highlight: bool = False
    """``kix ckpt info`` shows it (every setting is in its ``--json``)."""
    base: bool = False
    """...for BASE runs too (the highlights without it are the meta level's)."""

    @property
    def option(self) -> str:
        """The flag's first spelling (``--finetune-skills`` of a switch's two)."""
        if self.flag is None:
            raise ValueError(f"{self.setting} has no flag")
        return self.flag.split("/")[0]

    @property
    def param(self) -> str:
        """The option's Python name, as typer's context and ``--resume``'s check know it."""
        return self.option.removeprefix("--").replace("-", "_")


# The rows' order is kix ckpt info's order, and kix train --help's within each panel.
EVERYDAY: tuple[Everyday, ...] = (
    Everyday("agent", "--agent", "kix-r, kix-a or base.", RUN, default=CONFIG_DEFAULT),
    # The flag takes a short name (1dlhb, task2); the setting is its gymnasium ID.
    Everyday("env", "--env", "Task: full, task1-3, 1dlhb or a gym ID.", RUN, default="1dlhb"),
    Everyday(
        "preset",
        "--preset",
        "learned (no knowledge of what works on what is written in), declared "
        "(declared preconditions and directed walks; once called default) or paper "
        "(Table 2).",
        LEARNING,
        default=CONFIG_DEFAULT,
        highlight=True,
        base=True,
    ),
    Everyday(
        "stage",
        "--stage",
        "all, skills (pretraining only) or meta.",
        LEARNING,
        default=CONFIG_DEFAULT,
        highlight=True,
        base=True,
    ),
    # guards.check_seed refuses a bad seed in the words every command's --seed uses.
    Everyday(
        "seed",
        "--seed",
        "Run seed.",
        RUN,
        default=CONFIG_DEFAULT,
        flag_range=False,
        highlight=True,
        base=True,
    ),
    # Not typed is not the default here: a resumed run keeps its own length.
    Everyday(
        "frames",
        "--frames",
        "Environment frames of the meta stage (BASE: the whole run), what --json's "
        "frames counts. Default 1,000,000.",
        RUN,
        highlight=True,
        base=True,
    ),
    Everyday(
        "pretrain_frames",
        "--pretrain-frames",
        "Most pretraining frames per skill (stops at 97% success). Default 1,000,000.",
        LEARNING,
        highlight=True,
    ),
    Everyday(
        "pretrain_eval_episodes",
        "--skill-eval-episodes",
        "Scene episodes measuring each skill after pretraining.",
        LEARNING,
        default=CONFIG_DEFAULT,
    ),
    Everyday(
        "pretrain_only",
        "--skill",
        "Pretrain only this skill (repeatable); the others keep the weights they start "
        "with. With --stage skills, a plugin's skill alone.",
        LEARNING,
    ),
    Everyday(
        "envs",
        "--envs",
        "Parallel environments.",
        RUN,
        default=CONFIG_DEFAULT,
        highlight=True,
        base=True,
    ),
    Everyday(
        "rollout_workers",
        "--rollout-workers",
        "Collectors, each with a share of the environments (default 1: this process "
        "alone). N > 1: this process and N - 1 Ray actors, on this machine's cores unless "
        "--backend ray --ray-address (needs the ray extra).",
        highlight=True,
        base=True,
    ),
    Everyday(
        "overlap_rollouts",
        "--overlap-rollouts/--no-overlap-rollouts",
        "Ray actors collect the next batch while this process updates on the last "
        "(asynchronous PPO, one update of policy lag; needs the ray extra; default off).",
    ),
    Everyday(
        "reference_obs",
        "--reference-obs",
        "Use minigrid's own observations (slow).",
        default=CONFIG_DEFAULT,
    ),
    Everyday(
        "finetune_skills",
        "--finetune-skills/--freeze-skills",
        "Keep training the skills in the meta stage.",
        LEARNING,
        default=CONFIG_DEFAULT,
        highlight=True,
    ),
    Everyday(
        "meta_discount",
        "--meta-discount",
        "steps (gamma per low-level step, the declared preset) or decision (gamma per "
        "recommendation, the paper's).",
        LEARNING,
        highlight=True,
    ),
    Everyday(
        "explore_mode",
        "--explore-mode",
        "How exploring moves: step (one random step, the paper-era default), frontier "
        "(walk to the nearest cell never seen, on the agent's own map) or revisit "
        "(frontier, then, with nothing left unseen, walk back to the cell seen longest "
        "ago).",
        LEARNING,
        highlight=True,
    ),
    Everyday(
        "explore_option",
        "--explore-option/--no-explore-option",
        "Let the meta level choose an exploration step while objects are visible.",
        LEARNING,
        highlight=True,
    ),
    Everyday(
        "fail_fast",
        "--fail-fast/--no-fail-fast",
        "End an interaction whose preconditions visibly fail after one step.",
        LEARNING,
        highlight=True,
    ),
    Everyday("fail_fast_preconditions", highlight=True),
    Everyday(
        "mask_preconditions",
        "--mask-preconditions/--no-mask-preconditions",
        "Mask interactions whose declared preconditions visibly fail.",
        LEARNING,
        highlight=True,
    ),
    Everyday(
        "mask_unreachable",
        "--mask-unreachable/--no-mask-unreachable",
        "Do not offer targets the agent's own map knows no way to.",
        LEARNING,
        highlight=True,
    ),
    Everyday(
        "relation_features",
        "--relation-features/--no-relation-features",
        "Give the meta-policy's nodes counts of their relations by type.",
        LEARNING,
        highlight=True,
    ),
    Everyday(
        "history_features",
        "--history-features/--no-history-features",
        "Give the meta-policy each object's failed and successful interactions so far in "
        "the episode (its own decisions).",
        LEARNING,
        highlight=True,
    ),
    Everyday("focus_readout", highlight=True),
    Everyday("feasibility_head", highlight=True),
    Everyday("feasibility_fail_fast", highlight=True),
    Everyday("feasibility_object_bias", highlight=True),
    Everyday("object_memory", highlight=True),
    Everyday("colour_relation", highlight=True),
    Everyday("curriculum", highlight=True),
    Everyday(
        "interaction_reward",
        "--interaction-reward",
        "Meta reward of a successful interaction (the paper's 0.1).",
        LEARNING,
        highlight=True,
    ),
    Everyday(
        "interaction_cost",
        "--interaction-cost",
        "Meta reward subtracted per recommendation (default 0).",
        LEARNING,
    ),
    Everyday(
        "failure_cost",
        "--failure-cost",
        "Meta reward subtracted per failed interaction (default 0).",
        LEARNING,
        highlight=True,
    ),
    Everyday("exp_size", highlight=True, base=True),
    Everyday("meta_exp_size", highlight=True),
    Everyday("meta_ppo.lr", highlight=True),
    # BASE's PPO is skill_ppo's.
    Everyday("skill_ppo.lr", highlight=True, base=True),
)

#: The rows with a kix train flag, in the table's order (the order of ``--help``).
FLAGS: tuple[Everyday, ...] = tuple(row for row in EVERYDAY if row.flag is not None)
#: The settings ``kix ckpt info`` shows, in its order.
HIGHLIGHTS: tuple[str, ...] = tuple(row.setting for row in EVERYDAY if row.highlight)
#: The highlights a BASE run has.
BASE_HIGHLIGHTS: tuple[str, ...] = tuple(row.setting for row in EVERYDAY if row.base)
#: Option name -> setting, where they differ (``skill_eval_episodes`` ->
#: ``pretrain_eval_episodes``).
OPTION_SETTINGS: dict[str, str] = {
    row.param: row.setting for row in FLAGS if row.param != row.setting
}


def row(setting: str) -> Everyday:
    """The table's row of ``setting``."""
    for candidate in EVERYDAY:
        if candidate.setting == setting:
            return candidate
    raise KeyError(setting)


@dataclass(frozen=True)
class Declared:
    """A ``TrainConfig`` field as it declares itself."""

    kind: Any
    """``int``, ``float``, ``bool``, ``str`` or ``list[str]``."""
    valid: Range | None
    default: Any


def declared(setting: str) -> Declared:
    """Field ``setting`` of ``TrainConfig``: its type, range and default (the config
    imports no torch, so ``--help`` may read it)."""
    from kix_cli.learning.config import TrainConfig

    (f,) = (f for f in fields(TrainConfig) if f.name == setting)
    kind, valid = declared_range(typing.get_type_hints(TrainConfig, include_extras=True)[setting])
    default = f.default_factory() if f.default_factory is not MISSING else f.default
    return Declared(kind, valid, default)


__all__ = [
    "BASE_HIGHLIGHTS",
    "CONFIG_DEFAULT",
    "EVERYDAY",
    "FLAGS",
    "HIGHLIGHTS",
    "LEARNING",
    "OPTION_SETTINGS",
    "RUN",
    "Declared",
    "Everyday",
    "declared",
    "row",
]
