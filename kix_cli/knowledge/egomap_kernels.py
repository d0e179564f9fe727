"""The agent map's hot paths in numba: observing, dead reckoning and its searches.

:class:`~kix_cli.knowledge.egomap.EgoMap` calls these; its subclass
:class:`~kix_cli.knowledge.egomap.ReferenceEgoMap` keeps the Python they replace, and
``tests/test_egomap_kernels.py`` checks the two bit for bit over random play (the
same map arrays, the same reachable cells in the same order, the same plans).

Every search visits in the Python's order: cells and poses breadth first, a pose's
successors left, right, forward, a cell's neighbours east, west, south, north, so
ties break the same way. Poses are numbered ``(x * size + y) * 4 + heading``.
"""

from __future__ import annotations

import numba
import numpy as np
from minigrid.core.constants import DIR_TO_VEC, OBJECT_TO_IDX, STATE_TO_IDX

from kix_cli.knowledge.view import AGENT_VIEW_POS, VIEW_SIZE, view_to_world

# Globals are frozen into the compiled code, the tables below too (numba compiles a
# global array as a constant): passing them cost some 0.2 us an argument a call.
_LEFT, _RIGHT, _FORWARD = 0, 1, 2
_UNSEEN = OBJECT_TO_IDX["unseen"]
_EMPTY = OBJECT_TO_IDX["empty"]
_DOOR = OBJECT_TO_IDX["door"]
_OPEN = STATE_TO_IDX["open"]
_FRONT_I, _FRONT_J = AGENT_VIEW_POS[0], AGENT_VIEW_POS[1] - 1
_AGENT_I, _AGENT_J = AGENT_VIEW_POS

HEADINGS = np.asarray(DIR_TO_VEC, dtype=np.int64)  # (4, 2): east, south, west, north
# (4, 7, 7, 2): the map offset of view cell (i, j) from the agent, per heading.
VIEW_OFFSETS = np.zeros((4, VIEW_SIZE, VIEW_SIZE, 2), dtype=np.int64)
for _d in range(4):
    _i, _j = np.meshgrid(np.arange(VIEW_SIZE), np.arange(VIEW_SIZE), indexing="ij")
    _dx, _dy = view_to_world((0, 0), _d, _i, _j)
    VIEW_OFFSETS[_d, :, :, 0], VIEW_OFFSETS[_d, :, :, 1] = _dx, _dy
# By encoded type: can ``forward`` enter it (lava too), may a plan walk onto it (not
# lava). An open door is both, whatever this table says.
ENTERABLE_KIND = np.zeros(256, dtype=np.bool_)
ENTERABLE_KIND[[OBJECT_TO_IDX[t] for t in ("empty", "floor", "goal", "lava")]] = True
WALKABLE_KIND = np.zeros(256, dtype=np.bool_)
WALKABLE_KIND[[OBJECT_TO_IDX[t] for t in ("empty", "floor", "goal")]] = True
for _table in (HEADINGS, VIEW_OFFSETS, ENTERABLE_KIND, WALKABLE_KIND):
    _table.flags.writeable = False  # constants of the compiled code: never to change


@numba.njit(cache=True, nogil=True)
def observe(cells, seen_at, image, x, y, heading, clock) -> None:
    """Write the visible cells of ``image`` at pose (x, y, heading), stamped ``clock``;
    the agent's own cell (which shows what it carries) is written as empty."""
    size = cells.shape[0]
    for i in range(image.shape[0]):
        for j in range(image.shape[1]):
            if (i == _AGENT_I and j == _AGENT_J) or image[i, j, 0] == _UNSEEN:
                continue
            cx = x + VIEW_OFFSETS[heading, i, j, 0]
            cy = y + VIEW_OFFSETS[heading, i, j, 1]
            if 0 <= cx < size and 0 <= cy < size:
                cells[cx, cy, 0] = image[i, j, 0]
                cells[cx, cy, 1] = image[i, j, 1]
                cells[cx, cy, 2] = image[i, j, 2]
                seen_at[cx, cy] = clock
    cells[x, y, 0] = _EMPTY
    cells[x, y, 1] = 0
    cells[x, y, 2] = 0
    seen_at[x, y] = clock


@numba.njit(cache=True, nogil=True)
def step(cells, seen_at, image_before, action, image_after, x, y, heading, clock):
    """Dead-reckon ``action`` from pose (x, y, heading), observe ``image_after`` there
    stamped ``clock``; the new pose."""
    if action == _LEFT:
        heading = (heading - 1) % 4
    elif action == _RIGHT:
        heading = (heading + 1) % 4
    elif action == _FORWARD:
        kind = image_before[_FRONT_I, _FRONT_J, 0]
        if ENTERABLE_KIND[kind] or (kind == _DOOR and image_before[_FRONT_I, _FRONT_J, 2] == _OPEN):
            last = cells.shape[0] - 1
            x = min(max(x + HEADINGS[heading, 0], 0), last)
            y = min(max(y + HEADINGS[heading, 1], 0), last)
    observe(cells, seen_at, image_after, x, y, heading, clock)
    return x, y, heading


@numba.njit(cache=True, nogil=True)
def reachable(cells, x, y):
    """(n, 2): the cells reachable from (x, y) over walkable cells, its own first, in
    the order a breadth-first search finds them. A cell is tested as the search
    reaches it, not the whole map first: a search finds some 40 cells of a 33 x 33
    map (1.0 us, against 3.2 with the map's grid built first; 200 saved Task 0 maps).
    The test is written out here and in :func:`_search_poses`: as a function, even
    inlined, it took 2.3 us."""
    size = cells.shape[0]
    found = np.zeros((size, size), dtype=np.bool_)
    order = np.empty((size * size, 2), dtype=np.int64)
    order[0, 0], order[0, 1] = x, y
    found[x, y] = True
    head, tail = 0, 1
    while head < tail:
        cx, cy = order[head, 0], order[head, 1]
        head += 1
        for k in range(4):
            # East, west, south, north: the order of the Python search.
            nx = cx + (1 if k == 0 else -1 if k == 1 else 0)
            ny = cy + (1 if k == 2 else -1 if k == 3 else 0)
            if 0 <= nx < size and 0 <= ny < size and not found[nx, ny]:
                kind = cells[nx, ny, 0]  # walkable: a walkable kind, or an open door
                if WALKABLE_KIND[kind] or (kind == _DOOR and cells[nx, ny, 2] == _OPEN):
                    found[nx, ny] = True
                    order[tail, 0], order[tail, 1] = nx, ny
                    tail += 1
    return order[:tail]


@numba.njit(cache=True, nogil=True)
def within_reach(cells, x, y, heading, positions, nodes, carried):
    """(K,) bool: each of the view's ``nodes`` (rows of ``positions``: right, forward)
    is the agent (node 0), ``carried``, in front, or has a cell beside it that
    :func:`reachable` finds, the agent at (x, y) facing ``heading``. The search runs only
    when some node needs it."""
    fx, fy = HEADINGS[heading, 0], HEADINGS[heading, 1]
    out = np.zeros(nodes.shape[0], dtype=np.bool_)
    targets = np.empty((nodes.shape[0], 2), dtype=np.int64)
    rows = np.empty(nodes.shape[0], dtype=np.int64)
    wanted = 0
    for k in range(nodes.shape[0]):
        node = nodes[k]
        right, forward = positions[node, 0], positions[node, 1]
        if node == 0 or node == carried or (right == 0 and forward == 1):
            out[k] = True
        else:
            targets[wanted, 0] = x + forward * fx - right * fy
            targets[wanted, 1] = y + forward * fy + right * fx
            rows[wanted] = k
            wanted += 1
    if wanted:
        found = approachable(cells, x, y, targets[:wanted])
        for j in range(wanted):
            out[rows[j]] = found[j]
    return out


@numba.njit(cache=True, nogil=True)
def approachable(cells, x, y, targets):
    """(T,) bool: for each target cell (a row of ``targets``, map coordinates), is a
    cell beside it among those :func:`reachable` finds from (x, y)? (Cells off the
    map are never reachable.)"""
    order = reachable(cells, x, y)
    size = cells.shape[0]
    found = np.zeros((size, size), dtype=np.bool_)
    for k in range(order.shape[0]):
        found[order[k, 0], order[k, 1]] = True
    out = np.zeros(targets.shape[0], dtype=np.bool_)
    for t in range(targets.shape[0]):
        tx, ty = targets[t, 0], targets[t, 1]
        for k in range(4):
            nx = tx + (1 if k == 0 else -1 if k == 1 else 0)
            ny = ty + (1 if k == 2 else -1 if k == 3 else 0)
            if 0 <= nx < size and 0 <= ny < size and found[nx, ny]:
                out[t] = True
                break
    return out


@numba.njit(cache=True, nogil=True)
def _search_poses(cells, x, y, heading, max_actions, wanted):
    """Breadth first over poses reachable by turning and walking over walkable cells,
    up to ``max_actions`` actions, stopping at the first pose taken from the queue
    that faces a cell ``wanted`` marks (a (size + 2, size + 2) grid with a border of
    False around the map, so that cell (x, y) is ``[x + 1, y + 1]``). Returns the
    poses taken from the queue, in order (the stopping pose last), whether it
    stopped, and each pose's parent (-1: the start; -2: not reached) and action.
    A pose's action and depth are written when it is reached, the only time they
    are read."""
    size = cells.shape[0]
    count = size * size * 4
    parent = np.full(count, -2, dtype=np.int64)
    action = np.empty(count, dtype=np.int64)
    depth = np.empty(count, dtype=np.int64)
    queue = np.empty(count, dtype=np.int64)
    start = (x * size + y) * 4 + heading
    parent[start] = -1
    depth[start] = 0
    queue[0] = start
    head, tail = 0, 1
    while head < tail:
        pose = queue[head]
        head += 1
        d = pose % 4
        cell = pose // 4
        px, py = cell // size, cell % size
        fx, fy = px + HEADINGS[d, 0], py + HEADINGS[d, 1]
        if wanted[fx + 1, fy + 1]:
            return queue[:head], True, parent, action
        if depth[pose] >= max_actions:
            continue
        for move in range(3):
            if move == _LEFT:
                nxt = cell * 4 + (d - 1) % 4
            elif move == _RIGHT:
                nxt = cell * 4 + (d + 1) % 4
            else:
                if not (0 <= fx < size and 0 <= fy < size):
                    continue
                kind = cells[fx, fy, 0]  # walkable: a walkable kind, or an open door
                if not (WALKABLE_KIND[kind] or (kind == _DOOR and cells[fx, fy, 2] == _OPEN)):
                    continue
                nxt = (fx * size + fy) * 4 + d
            if parent[nxt] == -2:
                parent[nxt] = pose
                action[nxt] = move
                depth[nxt] = depth[pose] + 1
                queue[tail] = nxt
                tail += 1
    return queue[:tail], False, parent, action


@numba.njit(cache=True, nogil=True)
def _actions_to(pose, parent, action):
    """The actions from the search's start to ``pose``, following the parent links."""
    length = 0
    at = pose
    while parent[at] >= 0:
        length += 1
        at = parent[at]
    out = np.empty(length, dtype=np.int64)
    at = pose
    for k in range(length - 1, -1, -1):
        out[k] = action[at]
        at = parent[at]
    return out


@numba.njit(cache=True, nogil=True)
def plan_to_face(cells, x, y, heading, wanted, max_actions):
    """The fewest actions that end facing a cell ``wanted`` marks (padded as
    :func:`_search_poses`), nearest pose first; empty if none is in reach."""
    poses, found, parent, action = _search_poses(cells, x, y, heading, max_actions, wanted)
    if not found:
        return np.empty(0, dtype=np.int64)
    return _actions_to(poses[-1], parent, action)


@numba.njit(cache=True, nogil=True)
def plan_frontier(cells, x, y, heading, max_actions):
    """:func:`plan_to_face` of the cells not yet seen, marked here rather
    than on a grid built in numpy for every plan."""
    size = cells.shape[0]
    wanted = np.zeros((size + 2, size + 2), dtype=np.bool_)
    for gx in range(size):
        for gy in range(size):
            wanted[gx + 1, gy + 1] = cells[gx, gy, 0] == _UNSEEN
    return plan_to_face(cells, x, y, heading, wanted, max_actions)


@numba.njit(cache=True, nogil=True)
def plan_to_face_encoded(cells, x, y, heading, kind, colour, state, max_actions):
    """:func:`plan_to_face` of the cells encoded (``kind``, ``colour``, ``state``);
    empty, without a search, when the map holds none."""
    size = cells.shape[0]
    wanted = np.zeros((size + 2, size + 2), dtype=np.bool_)
    any_wanted = False
    for gx in range(size):
        for gy in range(size):
            match = cells[gx, gy, 0] == kind and cells[gx, gy, 1] == colour
            match = match and cells[gx, gy, 2] == state
            wanted[gx + 1, gy + 1] = match
            any_wanted = any_wanted or match
    if not any_wanted:
        return np.empty(0, dtype=np.int64)
    return plan_to_face(cells, x, y, heading, wanted, max_actions)


@numba.njit(cache=True, nogil=True)
def plan_revisit(cells, x, y, heading, seen_at, max_actions):
    """The fewest actions that end on the reachable cell with the oldest ``seen_at``
    (the first such pose found breaks ties); empty if that is where the agent stands."""
    size = cells.shape[0]
    nothing = np.zeros((size + 2, size + 2), dtype=np.bool_)  # no pose ends the search early
    poses, _, parent, action = _search_poses(cells, x, y, heading, max_actions, nothing)
    best = -1
    oldest = seen_at[x, y]
    for pose in poses:
        cell = pose // 4
        stamp = seen_at[cell // size, cell % size]
        if stamp < oldest:
            best, oldest = pose, stamp
    if best < 0:
        return np.empty(0, dtype=np.int64)
    return _actions_to(best, parent, action)
