"""The built-in skills' success and failure tests, compiled on snapshot rows.

A compiled runner takes every executing environment's snapshot in one call
(:meth:`~kix_cli.envs.compiled_step.CompiledGrids.snapshots`, rows of
:data:`~kix_cli.envs.compiled_obs.SNAPSHOT_FIELDS`). Turning each row into an
:class:`~kix_registry.state.InteractionState` for the skill's ``succeeded`` and
``failed`` was about 5% of a Task 0 evaluation. :func:`judge` reads the rows instead:
one call per tick gives, for every executing environment, whether its skill's
``succeeded`` holds and whether the target is gone (``Skill.failed``'s other test,
beside the step budget).

Each test below is its skill's ``succeeded`` (``skills/kix_skills/``) over the row's
columns. Objects are compared by description code: a code is a function of the
object's type, colour, door state and box content, as an ``ObjectInfo`` is, so two
codes are equal exactly when their descriptions are. ``tests/test_compiled_obs.py``
holds every test to the skills' own on random play over every task.

Only the built-in classes are judged here, and only while their ``succeeded`` is
their own and ``failed`` the registry's default: :func:`kind_of` gives 0 for any
other skill (a subclass overriding either, a plugin), whose own methods then run on
``InteractionState`` objects made from the rows.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from kix_registry.skill import Skill
from minigrid.core.constants import OBJECT_TO_IDX

from kix_cli.envs.compiled_obs import _CODE_BITS, SNAPSHOT_FIELDS

#: The kinds of test :func:`judge` knows; 0 is "the skill's own methods".
PYTHON, REACH, OPEN, OPEN_WITH_KEY, PICKUP, DROP, REVEAL = range(7)

# (module, class) of each built-in skill -> its test
_BUILT_IN: dict[tuple[str, str], int] = {
    ("kix_skills.reach", "Reach"): REACH,
    ("kix_skills.open", "Open"): OPEN,
    ("kix_skills.open_with_key", "OpenWithKey"): OPEN_WITH_KEY,
    ("kix_skills.pickup", "Pickup"): PICKUP,
    ("kix_skills.drop", "Drop"): DROP,
    ("kix_skills.reveal", "Reveal"): REVEAL,
}

_COLUMN = {name: k for k, name in enumerate(SNAPSHOT_FIELDS)}
_FRONT, _CARRYING, _TARGET = _COLUMN["front"], _COLUMN["carrying"], _COLUMN["target"]
_TARGET_X, _TARGET_Y = _COLUMN["target_x"], _COLUMN["target_y"]
_TARGET_CARRIED, _TARGET_IN_FRONT = _COLUMN["target_carried"], _COLUMN["target_in_front"]
_CELL_X, _CELL_Y, _CELL = _COLUMN["cell_x"], _COLUMN["cell_y"], _COLUMN["cell"]
_NEXT_TO_DOOR = _COLUMN["front_next_to_door"]
_DOOR, _BOX = OBJECT_TO_IDX["door"], OBJECT_TO_IDX["box"]
_TYPE_MASK = 0xF
# Door.encode's states: 0 open, 1 closed, 2 locked (the code's bits 8-11)
_OPEN, _LOCKED = 0, 2


def kind_of(skill: Any) -> int:
    """The compiled test that is ``skill``'s own ``succeeded`` and ``failed``, or
    :data:`PYTHON` where there is none."""
    cls = type(skill)
    kind = _BUILT_IN.get((cls.__module__, cls.__qualname__), PYTHON)
    if kind == PYTHON or "succeeded" not in cls.__dict__ or cls.failed is not Skill.failed:
        return PYTHON
    return kind


@numba.njit(cache=True, nogil=True, inline="always")
def _door_state(code: np.int64) -> np.int64:
    """A door's state bits; -1 for any other object (``ObjectInfo.state`` "none")."""
    return (code >> 8) & 0xF if code & _TYPE_MASK == _DOOR else -1


@numba.njit(cache=True, nogil=True)
def judge(
    kinds: np.ndarray, before: np.ndarray, after: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(succeeded, target gone), each (Q,) bool, of each row pair under its kind of
    test; :data:`PYTHON` rows get False for both (their skill decides)."""
    count = kinds.shape[0]
    succeeded = np.zeros(count, dtype=np.bool_)
    gone = np.zeros(count, dtype=np.bool_)
    for q in range(count):
        kind = kinds[q]
        if kind == PYTHON:
            continue
        b, a = before[q], after[q]
        if kind == REACH:
            ok = a[_TARGET_IN_FRONT] == 1
        elif kind == OPEN:  # "now open": already open does not count
            ok = _door_state(b[_TARGET]) != _OPEN and _door_state(a[_TARGET]) == _OPEN
        elif kind == OPEN_WITH_KEY:
            ok = _door_state(b[_TARGET]) == _LOCKED and _door_state(a[_TARGET]) == _OPEN
        elif kind == PICKUP:
            ok = a[_TARGET_CARRIED] == 1 and b[_TARGET_CARRIED] != 1
        elif kind == DROP:
            if b[_CARRYING] == 0 or a[_CARRYING] != 0 or a[_NEXT_TO_DOOR] == 1:
                ok = False
            elif b[_TARGET_CARRIED] == 1:
                ok = a[_TARGET_IN_FRONT] == 1
            else:
                ok = a[_FRONT] == b[_CARRYING]
        else:  # REVEAL: the box left the grid and its content lies in its cell
            target = b[_TARGET]
            content = target >> _CODE_BITS if target & _TYPE_MASK == _BOX else 0
            ok = (
                b[_TARGET_X] >= 0
                and a[_TARGET_X] < 0
                and a[_TARGET_CARRIED] != 1
                and a[_CELL_X] >= 0
                and a[_CELL_X] == b[_TARGET_X]
                and a[_CELL_Y] == b[_TARGET_Y]
                and a[_CELL] == content
            )
        succeeded[q] = ok
        gone[q] = a[_TARGET_X] < 0 and a[_TARGET_CARRIED] != 1
    return succeeded, gone
