"""The Skill contract every interaction skill, built-in or third-party, implements.

A skill is how the agent carries out one interaction type on one target object. It
declares what it applies to, when it has succeeded or failed, how many steps it may
take, which network acts for it, and where that network's weights are found.

Agent variants: in ``kix-r`` a separate ``reach`` skill brings the agent next to the
target and every other skill acts from there; in ``kix-a`` each interaction includes
its own reaching. The contract is the same for both: a skill lists the ``variants`` it
serves, its weights are kept per variant, and :meth:`Skill.budget` adds
:attr:`Skill.reach_budget` in ``kix-a``.
"""

from __future__ import annotations

import os
import re
import sys
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal

from kix_registry.errors import UserError
from kix_registry.policy import PolicySpec
from kix_registry.state import OBJECT_TYPES, InteractionState

VARIANTS: tuple[str, ...] = ("kix-a", "kix-r")
CARRIED_RULES: tuple[str, ...] = ("no", "only", "any")
#: Preconditions a skill may declare, which the recommender can check on what the agent
#: sees: "empty-hands" (the agent carries nothing), "matching-key" (it carries a key
#: of the target's colour), "closed-door" (the target is a closed, unlocked door) and
#: "locked-door" (the target is a locked door).
PRECONDITIONS: tuple[str, ...] = ("empty-hands", "matching-key", "closed-door", "locked-door")
WeightsSource = Literal["bundled", "path", "untrained"]
# Folders (os.pathsep-separated) searched for exported weights before bundled ones.
WEIGHTS_PATH_ENV = "KIX_SKILL_WEIGHTS"
_NAME = re.compile(r"^[a-z][a-z0-9]*(-[a-z0-9]+)*$")


def weights_filename(skill: str, variant: str) -> str:
    """The file name of a skill's weights for one variant: ``open.kix-r.safetensors``."""
    return f"{skill}.{variant}.safetensors"


@dataclass(frozen=True)
class WeightsRef:
    """Where a skill's weights for one variant come from; ``path`` is None if untrained."""

    source: WeightsSource
    path: Path | None = None


class SkillContractError(UserError, ValueError):
    """A skill object that does not satisfy the contract."""


class Skill(ABC):
    """Base class of interaction skills. Subclasses set the class attributes and
    implement :meth:`succeeded`; everything else has a default.
    """

    #: Unique lowercase name, words joined by hyphens (``open-with-key``).
    name: ClassVar[str] = ""
    #: The skill's own version; stored with its weights.
    version: ClassVar[str] = "0.1.0"
    #: One line for ``kix skills list``.
    description: ClassVar[str] = ""
    #: Object types (from :data:`~kix_registry.state.OBJECT_TYPES`) it can target.
    applies_to: ClassVar[tuple[str, ...]] = ()
    #: Steps allowed when acting from next to the target.
    step_budget: ClassVar[int] = 32
    #: Extra steps when the interaction includes its own reaching (``kix-a``).
    reach_budget: ClassVar[int] = 64
    #: Agent variants that use this skill.
    variants: ClassVar[tuple[str, ...]] = VARIANTS
    #: Whether the target may be the carried object: "no" (only objects in the grid),
    #: "only" (only the carried object, like ``drop``) or "any". The recommender masks
    #: interactions whose target rule a candidate breaks.
    carried: ClassVar[str] = "no"
    #: Preconditions from :data:`PRECONDITIONS` without which the interaction cannot
    #: succeed; the recommender masks the interaction when they visibly do not hold
    #: (unless preconditions masking is switched off).
    requires: ClassVar[tuple[str, ...]] = ()
    #: Sort key of the interaction set (then the name); a stable action index.
    order: ClassVar[int] = 100
    #: The network that acts for the skill.
    policy: ClassVar[PolicySpec] = PolicySpec()
    #: A folder holding ``<name>.<variant>.safetensors`` files (source ``path``).
    weights_dir: ClassVar[str | Path | None] = None

    @abstractmethod
    def succeeded(self, before: InteractionState, after: InteractionState, target: Any) -> bool:
        """Did the interaction with ``target`` (a MiniGrid ``WorldObj``) succeed?"""

    def failed(
        self,
        before: InteractionState,
        after: InteractionState,
        target: Any,
        steps: int,
        budget: int | None = None,
    ) -> bool:
        """Has the attempt failed: the target gone or the step budget exhausted?

        ``budget`` defaults to :attr:`step_budget`; an executor passes
        :meth:`budget` for its variant. Success is never failure.
        """
        if self.succeeded(before, after, target):
            return False
        limit = self.step_budget if budget is None else budget
        return after.target_gone or steps >= limit

    def budget(self, variant: str) -> int:
        """Step budget of one attempt for an agent variant."""
        if variant not in VARIANTS:
            raise ValueError(f"unknown agent variant {variant!r} (known: {', '.join(VARIANTS)})")
        return self.step_budget + (self.reach_budget if variant == "kix-a" else 0)

    def weights(self, variant: str) -> WeightsRef:
        """Find the weights for ``variant``: ``$KIX_SKILL_WEIGHTS`` folders, then
        :attr:`weights_dir`, then package data ``weights/`` beside the skill's module.
        """
        filename = weights_filename(self.name, variant)
        folders = [Path(p) for p in os.environ.get(WEIGHTS_PATH_ENV, "").split(os.pathsep) if p]
        if self.weights_dir is not None:
            folders.append(Path(self.weights_dir))
        for folder in folders:
            if (folder / filename).is_file():
                return WeightsRef("path", folder / filename)
        # Package data beside the module that defines the skill class (works for a
        # package or a single-module plugin alike).
        module = sys.modules.get(type(self).__module__)
        if getattr(module, "__file__", None):
            bundled = Path(module.__file__).parent / "weights" / filename
            if bundled.is_file():
                return WeightsRef("bundled", bundled)
        return WeightsRef("untrained")


def check_skill(skill: Any) -> None:
    """Raise :class:`SkillContractError` if ``skill`` does not satisfy the contract."""
    if not isinstance(skill, Skill):
        raise SkillContractError(f"{skill!r} is not a kix_registry.Skill instance")
    label = f"skill {skill.name!r}"
    if not isinstance(skill.name, str) or not _NAME.match(skill.name):
        raise SkillContractError(f"{label}: name must be lowercase words joined by '-'")
    if not skill.description or "\n" in skill.description:
        raise SkillContractError(f"{label}: description must be one non-empty line")
    if not skill.applies_to or not set(skill.applies_to) <= set(OBJECT_TYPES):
        raise SkillContractError(
            f"{label}: applies_to {tuple(skill.applies_to)} must be drawn from {OBJECT_TYPES}"
        )
    if not skill.variants or not set(skill.variants) <= set(VARIANTS):
        raise SkillContractError(f"{label}: variants must be drawn from {VARIANTS}")
    if not set(skill.requires) <= set(PRECONDITIONS):
        raise SkillContractError(f"{label}: requires must be drawn from {PRECONDITIONS}")
    if skill.carried not in CARRIED_RULES:
        raise SkillContractError(f"{label}: carried must be one of {CARRIED_RULES}")
    if int(skill.step_budget) <= 0 or int(skill.reach_budget) < 0:
        raise SkillContractError(f"{label}: step budgets must be positive")
    if not isinstance(skill.policy, PolicySpec):
        raise SkillContractError(f"{label}: policy must be a kix_registry.PolicySpec")
