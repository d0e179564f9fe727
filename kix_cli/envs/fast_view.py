"""The fast twin of minigrid's observation plus ObjectViewWrapper's identities.

:class:`FastObservationWrapper` returns the same observation dict as
:class:`~kix_cli.knowledge.view.ObjectViewWrapper` around minigrid's ``gen_obs`` (the
7x7x3 ``image``, ``object_ids``, ``carried_id``, ...), bit for bit, without building a
7x7 ``Grid`` of Python objects per step: it keeps the grid's encoding as a numpy array
padded with walls, gathers the rotated view with one fancy-index and computes
``process_vis`` with a per-row table (:func:`visibility`). ``tests/test_fastobs.py``
checks every observation against the reference wrapper.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np
from minigrid.core.constants import COLOR_TO_IDX, DIR_TO_VEC, OBJECT_TO_IDX

from kix_cli.knowledge.view import AGENT_VIEW_POS, OBJECT_TYPE_IDS, VIEW_SIZE

PAD = VIEW_SIZE - 1  # enough wall padding for any 7x7 window around an in-grid agent
_WALL = (OBJECT_TO_IDX["wall"], COLOR_TO_IDX["grey"], 0)
_EMPTY = (OBJECT_TO_IDX["empty"], 0, 0)


# ---------------------------------------------------------------- visibility table
def _row_sweep(mask: int, opaque: int) -> tuple[int, int]:
    """One row of ``Grid.process_vis``: (final mask of the row, cells it opens above).

    Bit ``i`` is view column ``i``. This is minigrid's loop body verbatim (left-to-right
    sweep, then right-to-left sweep on the updated mask), so its diagonal leaks are
    reproduced too.
    """
    row = [(mask >> i) & 1 for i in range(VIEW_SIZE)]
    up = [0] * VIEW_SIZE
    for i in range(VIEW_SIZE - 1):
        if row[i] and not (opaque >> i) & 1:
            row[i + 1] = 1
            up[i + 1] = 1
            up[i] = 1
    for i in reversed(range(1, VIEW_SIZE)):
        if row[i] and not (opaque >> i) & 1:
            row[i - 1] = 1
            up[i - 1] = 1
            up[i] = 1
    return (
        sum(b << i for i, b in enumerate(row)),
        sum(b << i for i, b in enumerate(up)),
    )


def _build_vis_table() -> list[tuple[int, int]]:
    n = 1 << VIEW_SIZE
    return [_row_sweep(m, o) for m in range(n) for o in range(n)]


_VIS_TABLE = _build_vis_table()  # index (mask << 7) | opaque
# Bit i of a row mask -> boolean column i.
_BITS_TO_ROW = ((np.arange(1 << VIEW_SIZE)[:, None] >> np.arange(VIEW_SIZE)) & 1).astype(bool)
_COLUMN_WEIGHTS = (1 << np.arange(VIEW_SIZE, dtype=np.int64))[:, None]  # (7, 1): view column i


def visibility(opaque: np.ndarray) -> np.ndarray:
    """``Grid.process_vis`` for a 7x7 view given which cells block sight.

    ``opaque[i, j]`` (column, row) is True for cells that do not ``see_behind()``.
    Returns the (7, 7) bool mask, indexed like minigrid's.
    """
    row_bits = (opaque.astype(np.int64) * _COLUMN_WEIGHTS).sum(axis=0).tolist()
    rows = [0] * VIEW_SIZE
    mask = 1 << AGENT_VIEW_POS[0]
    for j in range(VIEW_SIZE - 1, -1, -1):
        final, up = _VIS_TABLE[(mask << VIEW_SIZE) | row_bits[j]]
        rows[j] = final
        mask = up
    # rows[j] gives view row j; minigrid's mask is indexed [column, row].
    return _BITS_TO_ROW[rows].T


# ------------------------------------------------------------------ view geometry
@functools.cache
def _view_offsets(padded_height: int) -> np.ndarray:
    """(4, 7, 7) flat offsets, relative to the agent's cell, of each view cell
    (read-only: one array per grid height, shared by every episode).

    Reproduces ``get_view_exts`` + ``slice`` + ``(dir + 1) x rotate_left``: view cell
    (i, j) lies ``6 - j`` cells ahead of the agent and ``i - 3`` cells to its right.
    """
    i, j = np.meshgrid(np.arange(VIEW_SIZE), np.arange(VIEW_SIZE), indexing="ij")
    forward = AGENT_VIEW_POS[1] - j
    right = i - AGENT_VIEW_POS[0]
    out = np.empty((4, VIEW_SIZE, VIEW_SIZE), dtype=np.intp)
    for d in range(4):
        fx, fy = (int(v) for v in DIR_TO_VEC[d])
        rx, ry = -fy, fx
        dx = forward * fx + right * rx
        dy = forward * fy + right * ry
        out[d] = dx * padded_height + dy
    out.setflags(write=False)
    return out


def _encode(cell: Any) -> tuple[int, int, int]:
    return _EMPTY if cell is None else cell.encode()


def _opaque(cell: Any) -> bool:
    return cell is not None and not cell.see_behind()


def _placeholder_obs(env: Any) -> dict[str, Any]:
    """Stands in for ``gen_obs()`` inside the wrapped ``step``/``reset``.

    Its image is never used (the wrapper computes the real observation afterwards);
    it only has to satisfy gymnasium's passive checker on the first call, which also
    wants a fresh array each time.
    """
    image = np.zeros((VIEW_SIZE, VIEW_SIZE, 3), dtype=np.uint8)
    return {"image": image, "direction": env.agent_dir, "mission": env.mission}


# Actions that can change the cell in front of the agent (pickup, drop, toggle).
_CHANGING_ACTIONS = frozenset({3, 4, 5})


class FastObservationWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """``ObjectViewWrapper``'s observations without calling minigrid's ``gen_obs``.

    The observation dict has the same keys and values: ``image`` (bit-identical to
    ``gen_obs()["image"]``), ``direction``, ``mission``, ``object_ids``, ``carried_id``.

    State kept per episode, all as flat numpy arrays over the grid padded with walls
    (plus one all-zero slot that invisible view cells read from):

    * the encoding and opacity of every cell;
    * which object sits in each cell (a per-episode object number) and the identity
      each object number has been given (-1 until first seen);
    * per agent pose, the 49 view cells' flat indices with invisible ones redirected to
      the zero slot. Visibility depends only on the pose and on which cells are
      opaque, so this is valid until a door opens or closes, which clears it.

    Keeping it in sync: a step changes the grid only in the cell in front of the agent,
    and only through pickup, drop or toggle (a door's state, a box replaced by its
    contents), so that one cell is re-read after those actions. Anything else that
    rewrites the grid must call :meth:`resync`; the wrapper does so itself after
    ``reset`` and when a step reports ``info["goal_moved"]`` (Task 3 moves the ball).
    """

    def __init__(self, env: gym.Env) -> None:
        # Recorded so gymnasium can rebuild the wrapped env from its spec (check_env).
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if getattr(base, "agent_view_size", VIEW_SIZE) != VIEW_SIZE:
            raise ValueError(f"only agent_view_size={VIEW_SIZE} is supported")
        spaces = dict(env.observation_space.spaces)
        spaces["object_ids"] = gym.spaces.Box(0, 2**31 - 1, (VIEW_SIZE, VIEW_SIZE), np.int32)
        spaces["carried_id"] = gym.spaces.Box(0, 2**31 - 1, (), np.int32)
        self.observation_space = gym.spaces.Dict(spaces)
        self._base = base
        self._grid: Any = None
        self._forget_objects()
        self._placeholder = lambda: _placeholder_obs(base)

    # ---------------------------------------------------------------- gym API
    def reset(self, **kwargs: Any) -> tuple[dict[str, Any], dict[str, Any]]:
        info = self._reset_inner(**kwargs)
        self.resync()
        return self.observation(), info

    def reset_unobserved(self, **kwargs: Any) -> None:
        """minigrid's reset alone, for a caller that observes the new episode itself
        (a compiled engine): nothing is read or observed here. This wrapper then
        knows nothing of the episode; a step would re-read the grid and number the
        objects afresh."""
        self._reset_inner(**kwargs)
        self._grid = None

    def _reset_inner(self, **kwargs: Any) -> dict[str, Any]:
        """The inner environment's reset, its observation left out (see step()); a
        new episode's identities start from 1."""
        base = self._base
        base.gen_obs = self._placeholder
        try:
            _, info = self.env.reset(**kwargs)
        finally:
            del base.gen_obs
        self._forget_objects()
        return info

    def step(self, action: int) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        base = self._base
        # minigrid's step ends with ``obs = self.gen_obs()`` (and MovingGoalTask calls
        # it again after moving the goal). Those observations are thrown away, so an
        # instance attribute shadows gen_obs with a cheap placeholder while the inner
        # step runs; the real observation is computed below from the synced arrays.
        base.gen_obs = self._placeholder
        try:
            _, reward, terminated, truncated, info = self.env.step(action)
        finally:
            del base.gen_obs
        if base.grid is not self._grid or info.get("goal_moved"):
            self.resync()
        elif action in _CHANGING_ACTIONS:
            fx, fy = base.front_pos
            self._update_cell(int(fx), int(fy))
        return self.observation(), reward, terminated, truncated, info

    # ------------------------------------------------------------ grid cache
    def _forget_objects(self) -> None:
        """A new episode: identities restart from 1."""
        self._numbers: dict[int, int] = {}  # id(object) -> object number
        self._objects: list[Any] = [None]  # object number -> object (keeps id() unique)
        self._ident = np.full(64, -1, dtype=np.int32)  # object number -> identity
        self._ident[0] = 0
        self._next_identity = 1

    def resync(self) -> None:
        """Re-read the whole grid (after reset or any change outside the front cell).

        Identities given so far in the episode are kept.
        """
        base = self._base
        grid = base.grid
        w, h = grid.width, grid.height
        self._grid = grid
        self._height = hp = h + 2 * PAD
        size = (w + 2 * PAD) * hp
        self._zero = size  # the extra slot invisible cells read
        enc = np.empty((size + 1, 3), dtype=np.uint8)
        enc[:size] = _WALL
        enc[size] = 0
        opaque = np.ones(size + 1, dtype=bool)
        self._objcode = np.zeros(size + 1, dtype=np.intp)
        self._enc, self._opaque = enc, opaque
        # minigrid's cells row by row (y, then x): the order object numbers are given
        # in. Read per cell in Python, written into the padded arrays at once, where
        # cell (x, y) sits at (x + PAD) * hp + y + PAD.
        cells = grid.grid
        inner = (slice(PAD, PAD + w), slice(PAD, PAD + h))
        codes = np.array([_encode(cell) for cell in cells], dtype=np.uint8).reshape(h, w, 3)
        enc[:size].reshape(w + 2 * PAD, hp, 3)[inner] = codes.transpose(1, 0, 2)
        blocked = np.array([_opaque(cell) for cell in cells], dtype=bool).reshape(h, w)
        opaque[:size].reshape(w + 2 * PAD, hp)[inner] = blocked.T
        numbers = np.array([self._number(cell) for cell in cells], dtype=np.intp)
        self._objcode[:size].reshape(w + 2 * PAD, hp)[inner] = numbers.reshape(h, w).T
        self._offsets = _view_offsets(hp)
        self._views: dict[tuple[int, int, int], np.ndarray] = {}

    def _number(self, cell: Any) -> int:
        """The object number of ``cell`` (0 for cells that are not view objects)."""
        if cell is None or OBJECT_TO_IDX[cell.type] not in OBJECT_TYPE_IDS:
            return 0
        number = self._numbers.get(id(cell))
        if number is None:
            number = len(self._objects)
            self._numbers[id(cell)] = number
            self._objects.append(cell)
            if number >= len(self._ident):
                grown = np.full(2 * len(self._ident), -1, dtype=np.int32)
                grown[: len(self._ident)] = self._ident
                self._ident = grown
        return number

    def _identity(self, number: int) -> int:
        """The identity of object ``number``, given now if it is seen for the first time."""
        identity = int(self._ident[number])
        if identity < 0:
            identity = self._next_identity
            self._next_identity += 1
            self._ident[number] = identity
        return identity

    def identity_of(self, obj: Any) -> int:
        """The identity ``obj`` has been given this episode (0 if never seen)."""
        number = self._numbers.get(id(obj))
        return 0 if number is None else max(int(self._ident[number]), 0)

    def object_of(self, identity: int) -> Any:
        """The MiniGrid object behind an identity of this episode, or ``None``."""
        if identity <= 0:
            return None
        found = np.flatnonzero(self._ident[: len(self._objects)] == identity)
        return self._objects[int(found[0])] if found.size else None

    def _update_cell(self, x: int, y: int) -> None:
        grid = self._grid
        if not (0 <= x < grid.width and 0 <= y < grid.height):
            return
        cell = grid.grid[y * grid.width + x]
        k = (x + PAD) * self._height + (y + PAD)
        self._enc[k] = _encode(cell)
        self._objcode[k] = self._number(cell)
        opaque = _opaque(cell)
        if opaque != self._opaque[k]:
            self._opaque[k] = opaque
            self._views.clear()

    def _view(self, x: int, y: int, d: int) -> np.ndarray:
        """Flat indices of the 7x7 view; invisible cells and the agent's cell read zeros."""
        index = self._offsets[d] + ((x + PAD) * self._height + y + PAD)
        if not self._base.see_through_walls:
            index[~visibility(self._opaque[index])] = self._zero
        index[AGENT_VIEW_POS] = self._zero
        self._views[(x, y, d)] = index
        return index

    # ---------------------------------------------------------- observation
    def observation(self) -> dict[str, Any]:  # type: ignore[override]
        """The observation for the current state (the grid cache must be in sync)."""
        base = self._base
        x, y = base.agent_pos
        x, y, d = int(x), int(y), base.agent_dir
        index = self._views.get((x, y, d))
        if index is None:
            index = self._view(x, y, d)
        image = self._enc[index]  # (7, 7, 3), a fresh array
        carried = base.carrying
        image[AGENT_VIEW_POS] = _EMPTY if carried is None else carried.encode()
        numbers = self._objcode[index]
        ids = self._ident[numbers]
        if ids.min() < 0:
            # First sight of some objects: identities in np.nonzero order, as
            # ObjectViewWrapper gives them.
            for i, j in zip(*np.nonzero(ids < 0)):
                ids[i, j] = self._identity(int(numbers[i, j]))
        carried_id = self._identity(self._number(carried)) if carried is not None else 0
        return {
            "image": image,
            "direction": d,
            "mission": base.mission,
            "object_ids": ids,
            "carried_id": np.int32(carried_id),
        }


__all__ = ["FastObservationWrapper", "visibility"]
