"""minigrid's observation image for many environments in one compiled call.

The first kernel of the compiled collection engine (docs/performance.md):
:func:`observe_images` computes ``gen_obs()["image"]`` for every environment of a
batch at once, in numba, from the grid arrays each environment's
:class:`~kix_cli.envs.fast_view.FastObservationWrapper` already keeps in sync (the
wall-padded encoding and opacity of every cell). The view's geometry is
``get_view_exts`` + ``slice`` + ``rotate_left``, its visibility ``Grid.process_vis``
verbatim (both sweeps, diagonal leaks included), the agent's cell what it carries.
``tests/test_compiled_view.py`` checks it bit for bit against minigrid's own
``gen_obs`` over random play on every task; the compiled grid step
(:mod:`~kix_cli.envs.compiled_step`) observes with its ``_observe``.
:func:`sees_cell` asks the same view, for many poses at once, whether one cell is in
sight (the pretraining scenes' start poses).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numba
import numpy as np
from minigrid.core.constants import DIR_TO_VEC
from numba.typed import List

from kix_cli.envs.fast_view import PAD, FastObservationWrapper
from kix_cli.knowledge.view import AGENT_VIEW_POS, VIEW_SIZE

_DIRS = np.asarray(DIR_TO_VEC, dtype=np.int64)  # (4, 2): east, south, west, north
_EMPTY = np.array([1, 0, 0], dtype=np.uint8)  # OBJECT_TO_IDX["empty"]


@numba.njit(cache=True, nogil=True)
def _process_vis(opaque: np.ndarray, mask: np.ndarray) -> None:
    """``Grid.process_vis`` on a (7, 7) [column, row] opacity array, into ``mask``."""
    size = opaque.shape[0]
    mask[:, :] = False
    mask[size // 2, size - 1] = True
    for j in range(size - 1, -1, -1):
        for i in range(0, size - 1):
            if not mask[i, j] or opaque[i, j]:
                continue
            mask[i + 1, j] = True
            if j > 0:
                mask[i + 1, j - 1] = True
                mask[i, j - 1] = True
        for i in range(size - 1, 0, -1):
            if not mask[i, j] or opaque[i, j]:
                continue
            mask[i - 1, j] = True
            if j > 0:
                mask[i - 1, j - 1] = True
                mask[i, j - 1] = True


@numba.njit(cache=True, nogil=True)
def _view_buffers(size):
    """The arrays :func:`_view` fills for a ``size`` x ``size`` view: index, opaque, mask."""
    index = np.empty((size, size), dtype=np.int64)
    opaque = np.empty((size, size), dtype=np.bool_)
    mask = np.empty((size, size), dtype=np.bool_)
    return index, opaque, mask


@numba.njit(cache=True, nogil=True)
def _view(opacity, hp, x, y, d, see_through, dirs, index, opaque, mask) -> None:
    """The (7, 7) [column, row] view of the agent at ``x, y`` facing ``d`` in one
    environment's padded cells (``hp`` rows a column, ``opacity`` per cell): each view
    cell's padded cell into ``index``, its opacity into ``opaque``, whether it is
    visible into ``mask`` (minigrid's slice, rotation and ``process_vis``)."""
    size = index.shape[0]
    ax, ay = size // 2, size - 1
    fx, fy = dirs[d, 0], dirs[d, 1]
    rx, ry = -fy, fx
    for i in range(size):
        for j in range(size):
            forward = ay - j
            right = i - ax
            cx = x + PAD + forward * fx + right * rx
            cy = y + PAD + forward * fy + right * ry
            k = cx * hp + cy
            index[i, j] = k
            opaque[i, j] = opacity[k]
    if see_through:
        mask[:, :] = True
    else:
        _process_vis(opaque, mask)


@numba.njit(cache=True, nogil=True)
def _observe(encodings, opacities, heights, poses, carried, see_through, dirs, out) -> None:
    """Every environment's image into ``out`` (N, 7, 7, 3)."""
    size = out.shape[1]
    ax, ay = size // 2, size - 1
    index, opaque, mask = _view_buffers(size)
    for n in range(out.shape[0]):
        enc = encodings[n]
        x, y, d = poses[n, 0], poses[n, 1], poses[n, 2]
        _view(opacities[n], heights[n], x, y, d, see_through[n], dirs, index, opaque, mask)
        for i in range(size):
            for j in range(size):
                if mask[i, j]:
                    for c in range(3):
                        out[n, i, j, c] = enc[index[i, j], c]
                else:
                    for c in range(3):
                        out[n, i, j, c] = 0
        for c in range(3):
            out[n, ax, ay, c] = carried[n, c]


@numba.njit(cache=True, nogil=True)
def _sees_cell(opacity, hp, poses, target, dirs, out) -> None:
    """For each pose (x, y, d) of ``poses``, whether padded cell ``target`` is a
    visible cell of its view other than the agent's own, into ``out``."""
    size = VIEW_SIZE
    ax, ay = size // 2, size - 1
    index, opaque, mask = _view_buffers(size)
    for m in range(poses.shape[0]):
        _view(opacity, hp, poses[m, 0], poses[m, 1], poses[m, 2], False, dirs, index, opaque, mask)
        seen = False
        for i in range(size):
            for j in range(size):
                if index[i, j] == target and mask[i, j] and not (i == ax and j == ay):
                    seen = True
        out[m] = seen


def sees_cell(opaque: np.ndarray, poses: np.ndarray, cell: tuple[int, int]) -> np.ndarray:
    """(M,) bool: whether ``cell`` is in the observation from each agent pose of
    ``poses`` (M, 3: x, y, direction) on a grid whose (width, height) ``opaque`` says
    which cells block sight, as minigrid's ``gen_obs`` would show it (cells outside
    the grid are walls, the agent's own cell does not count). One compiled call for
    every pose; poses must lie inside the grid."""
    width, height = opaque.shape
    padded = np.ones((width + 2 * PAD, height + 2 * PAD), dtype=np.bool_)
    padded[PAD : PAD + width, PAD : PAD + height] = opaque
    hp = height + 2 * PAD
    target = (cell[0] + PAD) * hp + cell[1] + PAD
    out = np.empty(len(poses), dtype=np.bool_)
    _sees_cell(padded.ravel(), hp, np.ascontiguousarray(poses, dtype=np.int64), target, _DIRS, out)
    return out


@numba.njit(cache=True, nogil=True)
def _reaching(passable, tx, ty, dirs, out) -> None:
    """Breadth-first from (tx, ty) through passable cells, marking each cell reached
    (the start itself only if it is passable and reached back from a neighbour)."""
    width, height = passable.shape
    queue = np.empty(width * height + 1, dtype=np.int64)
    queue[0] = tx * height + ty
    head, tail = 0, 1
    while head < tail:
        x, y = queue[head] // height, queue[head] % height
        head += 1
        for d in range(4):
            nx, ny = x + dirs[d, 0], y + dirs[d, 1]
            if 0 <= nx < width and 0 <= ny < height and passable[nx, ny] and not out[nx, ny]:
                out[nx, ny] = True
                queue[tail] = nx * height + ny
                tail += 1


def cells_reaching(passable: np.ndarray, cell: tuple[int, int]) -> np.ndarray:
    """(width, height) bool: the cells from which an agent can walk next to ``cell``
    (turns are free), on a grid whose (width, height) ``passable`` says where it can
    stand; ``cell`` must lie inside the grid. One compiled search (in Python it was
    two fifths of placing a reach scene's agent)."""
    out = np.zeros(passable.shape, dtype=np.bool_)
    _reaching(np.ascontiguousarray(passable, dtype=np.bool_), cell[0], cell[1], _DIRS, out)
    return out


class CompiledViews:
    """The images of a fixed set of :class:`FastObservationWrapper` environments,
    one compiled call for all of them (:meth:`images`)."""

    def __init__(self, envs: Sequence[FastObservationWrapper]) -> None:
        self.envs = list(envs)
        self._bases = [env.unwrapped for env in self.envs]
        self._encodings: Any = List()
        self._opacities: Any = List()
        self._held: list[tuple[np.ndarray, np.ndarray]] = []
        for env in self.envs:
            self._encodings.append(env._enc)
            self._opacities.append(env._opaque)
            self._held.append((env._enc, env._opaque))
        n = len(self.envs)
        self._heights = np.zeros(n, dtype=np.int64)
        self._poses = np.zeros((n, 3), dtype=np.int64)
        self._carried = np.zeros((n, 3), dtype=np.uint8)
        self._see_through = np.zeros(n, dtype=np.bool_)

    def images(self) -> np.ndarray:
        """(N, 7, 7, 3) uint8: each environment's ``gen_obs()["image"]`` now."""
        for n, (env, base) in enumerate(zip(self.envs, self._bases)):
            enc, opaque = env._enc, env._opaque
            held = self._held[n]
            if enc is not held[0] or opaque is not held[1]:  # resynced: new arrays
                self._encodings[n] = enc
                self._opacities[n] = opaque
                self._held[n] = (enc, opaque)
            self._heights[n] = env._height
            x, y = base.agent_pos
            self._poses[n, 0], self._poses[n, 1], self._poses[n, 2] = x, y, base.agent_dir
            carried = base.carrying
            self._carried[n] = _EMPTY if carried is None else carried.encode()
            self._see_through[n] = base.see_through_walls
        out = np.empty((len(self.envs), VIEW_SIZE, VIEW_SIZE, 3), dtype=np.uint8)
        _observe(
            self._encodings,
            self._opacities,
            self._heights,
            self._poses,
            self._carried,
            self._see_through,
            _DIRS,
            out,
        )
        return out


assert AGENT_VIEW_POS == (VIEW_SIZE // 2, VIEW_SIZE - 1)

__all__ = ["CompiledViews", "sees_cell"]
