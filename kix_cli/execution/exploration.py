"""How an agent explores: one small class per explore mode, behind one interface.

:class:`~kix_cli.execution.runner.KixRunner` asks its :class:`Explorer` for a walk
when it explores (no visible object has an applicable interaction, or the meta level
chose the explore option) and steps the :class:`Exploration` it gets until the walk
is over; with no walk it takes one :func:`random_step`. The modes
(``explore_mode``, beyond the paper but ``step``) plan on the agent's own
dead-reckoned map (:class:`~kix_cli.knowledge.egomap.EgoMap`):

- ``step``: no walk, one uniformly random turn-or-forward step (the paper);
- ``frontier``: the shortest known-free path to the nearest cell never seen;
- ``revisit``: the frontier walk, else (nothing left unseen) a walk to the known free
  cell seen longest ago, so that what was there comes back into view;
- ``directed``: before those, with a key in hand and a locked door of its colour on
  the map, a walk to face that door (not ended by objects coming into view).

:func:`recall` is the walk to a remembered object's last known cell (object memory).
New ways of exploring are one more class here and one more name in
:data:`~kix_cli.learning.choices.EXPLORE_MODES`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np

from kix_cli.knowledge.egomap import EgoMap
from kix_cli.knowledge.memory import memory_cell

EXPLORE_ACTIONS = (0, 1, 2)  # MiniGrid: left, right, forward


@dataclass
class Exploration:
    """A walk in progress: the planned actions left, and its meta decision (``None``
    when no object was visible and the runner explored on its own)."""

    actions: list[int]
    decision: Any
    known_ids: frozenset[int]
    steps: int = 0
    # False for a walk to a known place (the carried key's door, a remembered
    # object): objects coming into view on the way do not end it.
    interruptible: bool = True
    # known_ids as a lookup table over identities 0..max (0, no object, counts as
    # known): one compiled pass per step instead of np.isin against a list
    _known: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self._known is None and min(self.known_ids, default=0) >= 0:
            known = np.zeros(max(self.known_ids, default=0) + 1, dtype=bool)
            known[0] = True
            known[list(self.known_ids)] = True
            self._known = known

    @classmethod
    def start(
        cls, actions: list[int], decision: Any, object_ids: np.ndarray, interruptible: bool
    ) -> Exploration:
        """A walk of ``actions`` from a view whose visible identities are ``object_ids``."""
        ids = np.asarray(object_ids)
        table = _shown_table(ids) if ids.ndim == 2 and ids.size else None
        if table is None or not len(table):  # not identities: the general test
            known = frozenset(int(v) for v in np.unique(ids))
            return cls(actions, decision, known, interruptible=interruptible)
        known = frozenset(np.flatnonzero(table).tolist())  # np.unique's, from the table
        table[0] = True
        return cls(actions, decision, known, interruptible=interruptible, _known=table)

    def next_action(self) -> int:
        return self.actions.pop(0)

    def stepped(self, object_ids: np.ndarray) -> bool:
        """Count the step just taken; True when the walk is over: no actions left, or
        (interruptible) an object not seen at its start is in view, something the meta
        level may want to act on."""
        self.steps += 1
        return (self.interruptible and self._new_object(object_ids)) or not self.actions

    def _new_object(self, object_ids: np.ndarray) -> bool:
        """Does the view show an identity not known at the walk's start?"""
        known = self._known
        shown = -1 if known is None or object_ids.ndim != 2 else _unknown_shown(known, object_ids)
        if shown < 0:  # not identities: the general test
            return bool(np.any((object_ids != 0) & ~np.isin(object_ids, list(self.known_ids))))
        return bool(shown)


@numba.njit(cache=True, nogil=True)
def _shown_table(object_ids: np.ndarray) -> np.ndarray:
    """(max + 1,) bool: which identities the (H, W) view ``object_ids`` shows; empty
    if some value is negative (not identities)."""
    rows, cols = object_ids.shape
    top = 0
    for i in range(rows):
        for j in range(cols):
            v = object_ids[i, j]
            if v < 0:
                return np.zeros(0, dtype=np.bool_)
            top = max(top, v)
    table = np.zeros(top + 1, dtype=np.bool_)
    for i in range(rows):
        for j in range(cols):
            table[object_ids[i, j]] = True
    return table


@numba.njit(cache=True, nogil=True)
def _unknown_shown(known: np.ndarray, object_ids: np.ndarray) -> int:
    """1 if the (H, W) ``object_ids`` show an identity ``known`` does not mark (past
    its end included), 0 if not, -1 if some value is negative (not identities)."""
    rows, cols = object_ids.shape
    for i in range(rows):
        for j in range(cols):
            if object_ids[i, j] < 0:
                return -1
    for i in range(rows):
        for j in range(cols):
            v = object_ids[i, j]
            if v >= known.shape[0] or not known[v]:
                return 1
    return 0


@dataclass(frozen=True)
class Walk:
    """A planned walk: its actions, and whether new objects in view end it."""

    actions: list[int]
    interruptible: bool = True


class Explorer:
    """The interface of an explore mode: the walk to take from here, if any."""

    name = ""

    def plan(self, ego: EgoMap, image: np.ndarray) -> Walk | None:
        """The walk on ``ego`` (``image`` is the current view), or None: take one
        random step instead."""
        raise NotImplementedError


class StepExplorer(Explorer):
    """The paper's exploration: never a walk, one random step each time."""

    name = "step"

    def plan(self, ego: EgoMap, image: np.ndarray) -> Walk | None:
        return None


class FrontierExplorer(Explorer):
    """The shortest known-free path to the nearest cell never seen."""

    name = "frontier"

    def plan(self, ego: EgoMap, image: np.ndarray) -> Walk | None:
        actions = ego.plan_frontier()
        return Walk(actions) if actions else None


class RevisitExplorer(Explorer):
    """The frontier walk, else a walk to the known free cell seen longest ago."""

    name = "revisit"

    def plan(self, ego: EgoMap, image: np.ndarray) -> Walk | None:
        actions = ego.plan_frontier() or ego.plan_revisit()
        return Walk(actions) if actions else None


class DirectedExplorer(RevisitExplorer):
    """With a key in hand and its locked door on the map, a walk to face that door
    (not interruptible); else as :class:`RevisitExplorer`."""

    name = "directed"

    def plan(self, ego: EgoMap, image: np.ndarray) -> Walk | None:
        actions = ego.plan_to_unlock(image)
        if actions:
            return Walk(actions, interruptible=False)
        return super().plan(ego, image)


EXPLORERS: dict[str, type[Explorer]] = {
    cls.name: cls for cls in (StepExplorer, FrontierExplorer, RevisitExplorer, DirectedExplorer)
}


def explorer(mode: str) -> Explorer:
    """The explorer of ``explore_mode`` ``mode``; an unknown mode is a ValueError."""
    if mode not in EXPLORERS:
        raise ValueError(f"unknown explore mode {mode!r} (known: {', '.join(EXPLORERS)})")
    return EXPLORERS[mode]()


def random_step(rng: np.random.Generator) -> int:
    """One uniformly random turn left, turn right or forward."""
    return int(rng.choice(EXPLORE_ACTIONS))


def recall(ego: EgoMap, instance: Any, node: int) -> Walk | None:
    """The walk to face remembered node ``node``'s last known cell (not ended by what
    comes into view), or None when the map knows no way there."""
    actions = ego.plan_to_face_cell(*memory_cell(ego, instance, node))
    return Walk(actions, interruptible=False) if actions else None


__all__ = [
    "EXPLORERS",
    "Exploration",
    "Explorer",
    "Walk",
    "explorer",
    "random_step",
    "recall",
]
