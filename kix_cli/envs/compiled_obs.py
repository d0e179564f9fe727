"""The agent's observation dict and the skills' interaction snapshot, compiled.

The third kernel of the compiled collection engine (docs/performance.md), on the
arrays of :class:`~kix_cli.envs.compiled_step.CompiledGrids`:

* :func:`observe` gives, for a whole batch in one numba call, what
  :meth:`FastObservationWrapper.observation()
  <kix_cli.envs.fast_view.FastObservationWrapper.observation>` gives per environment:
  the image, ``object_ids`` and ``carried_id``. Identities are the wrapper's: 1, 2,
  ... per episode in the order objects (doors, keys, balls, boxes) are first seen,
  the view's new ones in ``np.nonzero`` order of its (column, row) cells, then the
  carried object. Each environment keeps, per object id, the identity given to it
  (-1 until seen) and the next identity to give.
* :func:`snapshot` gives, for many (environment, target id) pairs in one call, the
  fields of :class:`~kix_registry.state.InteractionState` as integers, one row per
  pair (the columns of :data:`SNAPSHOT_FIELDS`); :func:`interaction_states` turns
  rows into the dataclass itself, equal field for field to
  ``InteractionState.from_env(env, target, previous)``. Objects are described by an
  integer code (type, colour and state, 12 bits, then the box's content's code
  above them), which :func:`describe` turns into an
  :class:`~kix_registry.state.ObjectInfo`, one per code.

``tests/test_compiled_obs.py`` compares both with the wrapper and with
``InteractionState.from_env`` after every step of random and planned play.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from types import SimpleNamespace

import numba
import numpy as np
from kix_registry.state import InteractionState, ObjectInfo
from minigrid.core.constants import IDX_TO_COLOR, IDX_TO_OBJECT, OBJECT_TO_IDX

from kix_cli.envs.compiled_view import _view, _view_buffers
from kix_cli.envs.fast_view import PAD

_DOOR = OBJECT_TO_IDX["door"]
_KEY = OBJECT_TO_IDX["key"]
_BALL = OBJECT_TO_IDX["ball"]
_BOX = OBJECT_TO_IDX["box"]
_CODE_BITS = 12  # per object of a description: type, colour, state, 4 bits each
MAX_NESTING = 5  # boxes within boxes a description code holds (5 x 12 bits < 63)

# Columns of a snapshot row; positions are -1, -1 where InteractionState has None.
SNAPSHOT_FIELDS: tuple[str, ...] = (
    "agent_x",
    "agent_y",
    "agent_dir",
    "front_x",
    "front_y",
    "front",  # description code, 0 for nothing
    "carrying",
    "target",
    "target_x",
    "target_y",
    "target_carried",
    "target_in_front",
    "cell_x",
    "cell_y",
    "cell",
    "front_next_to_door",
)


# ------------------------------------------------------------------ observation
@numba.njit(cache=True, nogil=True, inline="always")
def _identity(ident, next_identity, n, obj) -> np.int32:
    """The identity of object ``obj``, given now if it is seen for the first time."""
    identity = ident[n, obj]
    if identity < 0:
        identity = next_identity[n]
        next_identity[n] = identity + 1
        ident[n, obj] = identity
    return identity


@numba.njit(cache=True, nogil=True)
def observe(
    active,
    cells,
    enc,
    opaque,
    heights,
    agent,
    carrying,
    carried_enc,
    obj_enc,
    ident,
    next_identity,
    see_through,
    dirs,
    image,
    object_ids,
    carried_id,
) -> None:
    """Image, object identities and carried identity of every ``active`` environment."""
    size = image.shape[1]
    ax, ay = size // 2, size - 1
    index, opaque_view, mask = _view_buffers(size)
    for n in range(image.shape[0]):
        if not active[n]:
            continue
        x, y, d = agent[n, 0], agent[n, 1], agent[n, 2]
        _view(opaque[n], heights[n], x, y, d, see_through[n], dirs, index, opaque_view, mask)
        # (column, row) order: the order np.nonzero gives the wrapper's new identities.
        for i in range(size):
            for j in range(size):
                identity = 0
                if mask[i, j]:
                    k = index[i, j]
                    for c in range(3):
                        image[n, i, j, c] = enc[n, k, c]
                    obj = cells[n, k]
                    if obj != 0 and not (i == ax and j == ay):
                        t = obj_enc[n, obj, 0]
                        if t in (_DOOR, _KEY, _BALL, _BOX):
                            identity = _identity(ident, next_identity, n, obj)
                else:
                    for c in range(3):
                        image[n, i, j, c] = 0
                object_ids[n, i, j] = identity
        for c in range(3):
            image[n, ax, ay, c] = carried_enc[n, c]
        held = carrying[n]
        carried_id[n] = 0 if held == 0 else _identity(ident, next_identity, n, held)


# --------------------------------------------------------------------- snapshot
@numba.njit(cache=True, nogil=True, inline="always")
def _code(obj_enc, contains, n, obj) -> np.int64:
    """The description code of object ``obj`` (0: nothing), its box's content above."""
    code = np.int64(0)
    shift = 0
    while obj != 0 and shift < MAX_NESTING * _CODE_BITS:
        t = np.int64(obj_enc[n, obj, 0])
        level = t | (np.int64(obj_enc[n, obj, 1]) << 4) | (np.int64(obj_enc[n, obj, 2]) << 8)
        code |= level << shift
        if t != _BOX:
            break
        obj = contains[n, obj]
        shift += _CODE_BITS
    return code


@numba.njit(cache=True, nogil=True)
def snapshot(
    envs,
    targets,
    previous,
    cells,
    widths,
    heights,
    agent,
    carrying,
    obj_enc,
    contains,
    dirs,
    out,
) -> None:
    """One row of :data:`SNAPSHOT_FIELDS` per (environment, target id) pair;
    ``previous`` holds the last known cell of each target (-1, -1: none)."""
    for q in range(envs.shape[0]):
        n = envs[q]
        target = targets[q]
        hp = heights[n]
        w = widths[n]
        h = hp - 2 * PAD
        x, y, d = agent[n, 0], agent[n, 1], agent[n, 2]
        fx, fy = x + dirs[d, 0], y + dirs[d, 1]
        # Cells outside the grid hold nothing in the padded layout, as from_env's
        # bounds checks read them.
        front = cells[n, (fx + PAD) * hp + fy + PAD]
        held = carrying[n]
        tx, ty = -1, -1
        for gx in range(w):
            base = (gx + PAD) * hp + PAD
            for gy in range(h):
                if cells[n, base + gy] == target:
                    tx, ty = gx, gy
                    break
            if tx >= 0:
                break
        if tx >= 0:
            cx, cy = tx, ty
        else:
            cx, cy = previous[q, 0], previous[q, 1]
        cell = 0
        if cx >= 0:
            cell = _code(obj_enc, contains, n, cells[n, (cx + PAD) * hp + cy + PAD])
        next_to_door = 0
        for e in range(4):
            neighbour = cells[n, (fx + dirs[e, 0] + PAD) * hp + fy + dirs[e, 1] + PAD]
            if neighbour != 0 and obj_enc[n, neighbour, 0] == _DOOR:
                next_to_door = 1
                break
        row = out[q]
        row[0], row[1], row[2] = x, y, d
        row[3], row[4] = fx, fy
        row[5] = _code(obj_enc, contains, n, front)
        row[6] = _code(obj_enc, contains, n, held)
        row[7] = _code(obj_enc, contains, n, target)
        row[8], row[9] = tx, ty
        row[10] = held == target
        row[11] = front == target
        row[12], row[13] = cx, cy
        row[14] = cell
        row[15] = next_to_door


# ------------------------------------------------------------------ conversion
_INFOS: dict[int, ObjectInfo | None] = {0: None}
_MAX_INFOS = 4096  # far more than minigrid's types x colours x states x contents
_MASK = (1 << _CODE_BITS) - 1


def _stand_in(code: int) -> SimpleNamespace | None:
    """An object with the attributes ObjectInfo.of reads, for a description code."""
    if code == 0:
        return None
    t, c, s = code & 0xF, (code >> 4) & 0xF, (code >> 8) & 0xF
    kind = IDX_TO_OBJECT[t]
    inner = _stand_in(code >> _CODE_BITS) if kind == "box" else None
    # Door.encode: state 0 open, 1 closed, 2 locked
    return SimpleNamespace(
        type=kind, color=IDX_TO_COLOR[c], is_open=s == 0, is_locked=s == 2, contains=inner
    )


def describe(code: int) -> ObjectInfo | None:
    """The :class:`ObjectInfo` of a description code (``None`` for 0)."""
    info = _INFOS.get(code)
    if info is None and code != 0:
        if len(_INFOS) >= _MAX_INFOS:
            _INFOS.clear()
            _INFOS[0] = None
        # ObjectInfo.of itself, so the description is the one from_env would build.
        info = _INFOS[code] = ObjectInfo.of(_stand_in(code))
    return info


_NONE = (-1, -1)


def previous_cells(previous: Sequence[InteractionState | None]) -> np.ndarray:
    """(Q, 2) int64: each previous snapshot's ``cell_pos`` (-1, -1 for None)."""
    cells = [_NONE if s is None or s.cell_pos is None else s.cell_pos for s in previous]
    return np.array(cells, dtype=np.int64).reshape(len(cells), 2)


_FIELDS = (
    "agent_pos",
    "agent_dir",
    "front_pos",
    "front",
    "carrying",
    "target",
    "target_pos",
    "target_carried",
    "target_in_front",
    "cell_pos",
    "cell",
    "front_next_to_door",
)
# A frozen dataclass's __init__ sets each field through object.__setattr__, which is
# most of a snapshot's cost; filling the instance's __dict__ gives the same object
# (fields, equality, hash, repr) in 40% of the time. Only where that holds: a
# dataclass with exactly these fields in its __dict__ and nothing run after __init__.
_FILL = (
    dataclasses.is_dataclass(InteractionState)
    and tuple(f.name for f in dataclasses.fields(InteractionState)) == _FIELDS
    and not hasattr(InteractionState, "__post_init__")
    and not hasattr(InteractionState, "__slots__")
)


def interaction_states(rows: np.ndarray) -> list[InteractionState]:
    """Snapshot rows as :class:`InteractionState`, field for field (lossless)."""
    info = _INFOS.get
    new = object.__new__
    states = []
    for row in rows.tolist():
        ax, ay, d, fx, fy, front, held, target, tx, ty, tc, tf, cx, cy, cell, door = row
        fields = {
            "agent_pos": (ax, ay),
            "agent_dir": d,
            "front_pos": (fx, fy),
            "front": info(front) or describe(front),
            "carrying": info(held) or describe(held),
            "target": info(target) or describe(target),
            "target_pos": None if tx < 0 else (tx, ty),
            "target_carried": tc == 1,
            "target_in_front": tf == 1,
            "cell_pos": None if cx < 0 else (cx, cy),
            "cell": (info(cell) or describe(cell)) if cx >= 0 else None,
            "front_next_to_door": door == 1,
        }
        if _FILL:
            state = new(InteractionState)
            state.__dict__.update(fields)
        else:
            state = InteractionState(**fields)
        states.append(state)
    return states


def nesting(contains: Sequence[int] | np.ndarray, obj: int) -> int:
    """How many objects deep ``obj``'s chain of box contents goes (``obj`` counts)."""
    depth = 0
    while obj != 0:
        depth += 1
        obj = int(contains[obj])
    return depth


__all__ = [
    "MAX_NESTING",
    "SNAPSHOT_FIELDS",
    "describe",
    "interaction_states",
    "observe",
    "previous_cells",
    "snapshot",
]
