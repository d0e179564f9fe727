"""The agent's own map of where it has been and what it has seen (beyond the paper).

:class:`EgoMap` is built from two things only: the agent's 7x7 observations and the
low-level actions it took. Its pose is dead-reckoned in its own frame (it starts at
the map's centre facing "east" of that frame, whatever minigrid's true direction
is): a turn changes the heading, and ``forward`` moves one cell exactly when the cell
in front, which every observation shows, could be entered. Each observation is then
written into the map at that pose. The hidden grid is never read.

The map answers one question for the explore option: the shortest sequence of
low-level actions (left, right, forward over cells it knows to be free) that ends
facing a cell it has never seen (:meth:`EgoMap.plan_frontier`). That is a frontier in
the sense of frontier-based exploration, the idea behind the "explore" subgoal of
minigrid's ``baby_ai_bot``: walk to the nearest edge of what is known. Once nothing
reachable is unseen, :meth:`EgoMap.plan_revisit` walks to the known free cell that
was last in view longest ago.

Observing, dead reckoning, reachability and the plans run compiled
(:mod:`~kix_cli.knowledge.egomap_kernels`); :class:`ReferenceEgoMap` keeps the
Python they replace, which the tests compare them with bit for bit.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator

import numpy as np
from minigrid.core.constants import DIR_TO_VEC, OBJECT_TO_IDX, STATE_TO_IDX

from kix_cli.knowledge import egomap_kernels as kernels
from kix_cli.knowledge.view import AGENT_VIEW_POS, VIEW_SIZE, view_to_world

LEFT, RIGHT, FORWARD = 0, 1, 2

_UNSEEN = OBJECT_TO_IDX["unseen"]
_DOOR = OBJECT_TO_IDX["door"]
_KEY = OBJECT_TO_IDX["key"]
_OPEN = STATE_TO_IDX["open"]
_LOCKED = STATE_TO_IDX["locked"]
# Cells the agent can walk onto (minigrid: empty, or an object that can_overlap).
# Lava can be entered but ends the episode, so planning never walks onto it.
_ENTERABLE = frozenset(OBJECT_TO_IDX[t] for t in ("empty", "floor", "goal", "lava"))
_WALKABLE = frozenset(OBJECT_TO_IDX[t] for t in ("empty", "floor", "goal"))
_FRONT = (AGENT_VIEW_POS[0], AGENT_VIEW_POS[1] - 1)  # the view cell in front of the agent

Pose = tuple[int, int, int]  # x, y, heading on the map
Step = tuple[Pose, int]  # the pose before, and the action that left it


def _actions_to(parents: dict[Pose, Step | None], pose: Pose) -> list[int]:
    """The actions from the search's start to ``pose``, following its parent links."""
    actions = []
    link = parents[pose]
    while link is not None:
        pose, action = link
        actions.append(action)
        link = parents[pose]
    return actions[::-1]


# View cells (i, j) in a fixed order, and their offsets from the agent per heading.
_VI, _VJ = np.meshgrid(np.arange(VIEW_SIZE), np.arange(VIEW_SIZE), indexing="ij")
_VI, _VJ = _VI.ravel(), _VJ.ravel()
_OFFSETS = [view_to_world((0, 0), d, _VI, _VJ) for d in range(4)]
_AGENT_CELL = AGENT_VIEW_POS[0] * VIEW_SIZE + AGENT_VIEW_POS[1]
_HEADINGS = [(int(v[0]), int(v[1])) for v in DIR_TO_VEC]  # plain ints for the searches
_WALKABLE_KIND = np.zeros(256, dtype=bool)
_WALKABLE_KIND[list(_WALKABLE)] = True


def enterable(cell: np.ndarray) -> bool:
    """Would minigrid's ``forward`` move the agent onto this encoded cell?"""
    kind = int(cell[0])
    return kind in _ENTERABLE or (kind == _DOOR and int(cell[2]) == _OPEN)


class EgoMap:
    """An agent-centred occupancy map, dead-reckoned from the agent's own moves.

    ``radius`` bounds how far the agent can get from where it started (the grid's
    larger side is enough); cells are stored as minigrid encodings, ``unseen`` until
    observed.
    """

    def __init__(self, radius: int) -> None:
        self.size = 2 * int(radius) + 1
        self.cells = np.zeros((self.size, self.size, 3), dtype=np.uint8)
        # Scratch grid (the reference searches' free cells), one cell of border (always
        # False) around the map.
        self._walkable = np.zeros((self.size + 2, self.size + 2), dtype=bool)
        # When each cell was last in view (observations since the episode began; 0:
        # never), for the revisiting walk.
        self.seen_at = np.zeros((self.size, self.size), dtype=np.int64)
        self.clock = 0
        self.reset_pose()

    def reset_pose(self) -> None:
        self.cells[:] = 0  # 0 is minigrid's "unseen"
        self.seen_at[:] = 0
        self.clock = 0
        self.x = self.y = self.size // 2
        self.dir = 0

    def reset(self, image: np.ndarray) -> None:
        """Start a new episode from its first observation."""
        self.reset_pose()
        self.observe(image)

    def observe(self, image: np.ndarray) -> None:
        """Write the visible cells of one 7x7x3 observation at the current pose."""
        self.clock += 1
        kernels.observe(self.cells, self.seen_at, image, self.x, self.y, self.dir, self.clock)

    def step(self, image_before: np.ndarray, action: int, image_after: np.ndarray) -> None:
        """Dead-reckon one low-level action, then observe its result."""
        self.clock += 1
        self.x, self.y, self.dir = kernels.step(
            self.cells, self.seen_at, image_before, int(action), image_after, self.x, self.y,
            self.dir, self.clock,
        )  # fmt: skip

    def walkable(self, x: int, y: int) -> bool:
        if not (0 <= x < self.size and 0 <= y < self.size):
            return False
        kind = int(self.cells[x, y, 0])
        return kind in _WALKABLE or (kind == _DOOR and int(self.cells[x, y, 2]) == _OPEN)

    def unseen(self, x: int, y: int) -> bool:
        inside = 0 <= x < self.size and 0 <= y < self.size
        return inside and int(self.cells[x, y, 0]) == _UNSEEN

    def seen_fraction(self) -> float:
        """Share of the map's cells observed at least once (for tests and traces)."""
        return float((self.cells[:, :, 0] != _UNSEEN).mean())

    def to_map(self, right: int, forward: int) -> tuple[int, int]:
        """Map cell of an egocentric position (right, forward) of the current view."""
        fx, fy = (int(v) for v in DIR_TO_VEC[self.dir])
        return self.x + forward * fx - right * fy, self.y + forward * fy + right * fx

    def reachable(self) -> set[tuple[int, int]]:
        """Cells the agent can walk to over cells it knows to be free (its own too)."""
        order = kernels.reachable(self.cells, self.x, self.y)
        # Inserted in the search's order, as the Python search does: the same set,
        # iteration order included.
        return set(zip(order[:, 0].tolist(), order[:, 1].tolist()))

    def approachable(self, x: int, y: int, reachable: set[tuple[int, int]] | None = None) -> bool:
        """Can the agent walk, over cells it knows to be free, to a cell beside (x, y)?

        False for an object walled in by what the agent has seen: a door whose only
        near-side cell holds a ball, a key behind another object. ``reachable``
        (from :meth:`reachable`) saves the search when many targets are checked.
        """
        cells = self.reachable() if reachable is None else reachable
        return any((x + dx, y + dy) in cells for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)))

    def within_reach(self, positions: np.ndarray, nodes: np.ndarray, carried: int) -> np.ndarray:
        """(K,) bool: each of the current view's ``nodes`` (``positions``: every node's
        (right, forward), as an instance graph holds them) is the agent (node 0), the
        ``carried`` node, in front, or :meth:`approachable`, from one search."""
        return kernels.within_reach(
            self.cells, self.x, self.y, self.dir,
            np.ascontiguousarray(positions, dtype=np.int64),
            np.ascontiguousarray(nodes, dtype=np.int64), int(carried),
        )  # fmt: skip

    # Targets of the plans are marked on (size + 2, size + 2) bool grids with a border
    # of False around the map, so cell (x, y) is ``[x + 1, y + 1]``.
    def _plan_to_face(self, wanted: np.ndarray, max_actions: int) -> list[int]:
        """The fewest actions that end facing a cell ``wanted`` marks (padded grid)."""
        return kernels.plan_to_face(
            self.cells, self.x, self.y, self.dir, wanted, max_actions
        ).tolist()

    def plan_frontier(self, max_actions: int = 64) -> list[int]:
        """The fewest actions that end facing an unseen cell, over known free cells.

        Empty when no frontier is in reach within ``max_actions`` (everything
        reachable is known, e.g. behind closed doors).
        """
        return kernels.plan_frontier(self.cells, self.x, self.y, self.dir, max_actions).tolist()

    def plan_revisit(self, max_actions: int = 64) -> list[int]:
        """The fewest actions that end on the known free cell seen longest ago.

        For when nothing reachable is unseen (:meth:`plan_frontier` is empty): the
        agent goes back to the part of its map it has not looked at for longest, so
        that what it saw there (a locked door, a key) comes back into view. Ties go to
        the nearest; empty when the agent already stands on the stalest cell.
        """
        return kernels.plan_revisit(
            self.cells, self.x, self.y, self.dir, self.seen_at, max_actions
        ).tolist()

    def plan_to_face(self, cell: tuple[int, int, int], max_actions: int = 256) -> list[int]:
        """The fewest actions, over known free cells, that end facing a cell of the map
        encoded ``cell`` (type, colour, state); empty if none is in reach or the agent
        already faces one."""
        kind, colour, state = (int(v) for v in cell)
        return kernels.plan_to_face_encoded(
            self.cells, self.x, self.y, self.dir, kind, colour, state, max_actions
        ).tolist()

    def plan_to_face_cell(self, x: int, y: int, max_actions: int = 256) -> list[int]:
        """The fewest actions, over known free cells, that end facing map cell (x, y)
        (a remembered object's); empty if it is out of reach or already faced."""
        if not (0 <= x < self.size and 0 <= y < self.size):
            return []
        wanted = np.zeros((self.size + 2, self.size + 2), dtype=bool)
        wanted[x + 1, y + 1] = True
        return self._plan_to_face(wanted, max_actions)

    def plan_to_unlock(self, image: np.ndarray) -> list[int]:
        """With a key in hand (the agent's own cell of its view shows what it carries),
        the walk to face a locked door of the key's colour that the map holds; empty
        when it carries no key, knows no such door, or already faces it."""
        kind, colour, _ = image[AGENT_VIEW_POS[0], AGENT_VIEW_POS[1]].tolist()
        if kind != _KEY:
            return []
        return self.plan_to_face((_DOOR, colour, _LOCKED))


class ReferenceEgoMap(EgoMap):
    """:class:`EgoMap` with its compiled parts in plain Python: the reference that
    ``tests/test_egomap_kernels.py`` compares the kernels with."""

    def observe(self, image: np.ndarray) -> None:
        dx, dy = _OFFSETS[self.dir]
        xs, ys = dx + self.x, dy + self.y
        cells = image.reshape(-1, 3)
        seen = cells[:, 0] != _UNSEEN
        # The agent's own cell shows what it carries; the cell itself is free.
        seen[_AGENT_CELL] = False
        inside = seen & (xs >= 0) & (xs < self.size) & (ys >= 0) & (ys < self.size)
        self.cells[xs[inside], ys[inside]] = cells[inside]
        self.cells[self.x, self.y] = (OBJECT_TO_IDX["empty"], 0, 0)
        self.clock += 1
        self.seen_at[xs[inside], ys[inside]] = self.clock
        self.seen_at[self.x, self.y] = self.clock

    def step(self, image_before: np.ndarray, action: int, image_after: np.ndarray) -> None:
        if action == LEFT:
            self.dir = (self.dir - 1) % 4
        elif action == RIGHT:
            self.dir = (self.dir + 1) % 4
        elif action == FORWARD and enterable(image_before[_FRONT]):
            fx, fy = DIR_TO_VEC[self.dir]
            self.x = min(max(self.x + int(fx), 0), self.size - 1)
            self.y = min(max(self.y + int(fy), 0), self.size - 1)
        self.observe(image_after)

    # The searches read cells thousands of times, and a list lookup costs a fraction
    # of a numpy scalar read: they take nested lists of the padded grids.
    def _walkable_lists(self) -> list[list[bool]]:
        kind, state = self.cells[:, :, 0], self.cells[:, :, 2]
        inner = slice(1, self.size + 1)
        self._walkable[inner, inner] = _WALKABLE_KIND[kind] | ((kind == _DOOR) & (state == _OPEN))
        return self._walkable.tolist()

    def reachable(self) -> set[tuple[int, int]]:
        walkable = self._walkable_lists()
        start = (self.x, self.y)
        seen = {start}
        queue = deque([start])
        while queue:
            cx, cy = queue.popleft()
            for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                nxt = (cx + dx, cy + dy)
                if nxt not in seen and walkable[nxt[0] + 1][nxt[1] + 1]:
                    seen.add(nxt)
                    queue.append(nxt)
        return seen

    def _poses(self, max_actions: int) -> Iterator[tuple[Pose, dict[Pose, Step | None]]]:
        """Breadth-first over poses (x, y, heading) the agent can take by turning and
        walking over known free cells, nearest first, up to ``max_actions`` actions
        away; each comes with the search's parent links (:func:`_actions_to`)."""
        walkable = self._walkable_lists()
        start = (self.x, self.y, self.dir)
        parents: dict[Pose, Step | None] = {start: None}
        queue = deque([(start, 0)])
        while queue:
            state, depth = queue.popleft()
            yield state, parents
            if depth >= max_actions:
                continue
            x, y, d = state
            fx, fy = _HEADINGS[d]
            successors = [((x, y, (d - 1) % 4), LEFT), ((x, y, (d + 1) % 4), RIGHT)]
            # The padded grid's border stands for "off the map": never free.
            if walkable[x + fx + 1][y + fy + 1]:
                successors.append(((x + fx, y + fy, d), FORWARD))
            for nxt, action in successors:
                if nxt not in parents:
                    parents[nxt] = (state, action)
                    queue.append((nxt, depth + 1))

    def plan_frontier(self, max_actions: int = 64) -> list[int]:
        unseen = np.zeros((self.size + 2, self.size + 2), dtype=bool)
        unseen[1:-1, 1:-1] = self.cells[:, :, 0] == _UNSEEN
        return self._plan_to_face(unseen, max_actions)

    def plan_to_face(self, cell: tuple[int, int, int], max_actions: int = 256) -> list[int]:
        wanted = np.all(self.cells == np.array(cell, dtype=np.uint8), axis=-1)
        if not wanted.any():
            return []
        padded = np.zeros((self.size + 2, self.size + 2), dtype=bool)
        padded[1:-1, 1:-1] = wanted
        return self._plan_to_face(padded, max_actions)

    def _plan_to_face(self, wanted: np.ndarray, max_actions: int) -> list[int]:
        marked = wanted.tolist()
        for (x, y, d), parents in self._poses(max_actions):
            fx, fy = _HEADINGS[d]
            if marked[x + fx + 1][y + fy + 1]:
                return _actions_to(parents, (x, y, d))
        return []

    def within_reach(self, positions: np.ndarray, nodes: np.ndarray, carried: int) -> np.ndarray:
        reachable = self.reachable()
        out = []
        for node in np.asarray(nodes).tolist():
            right, forward = (int(v) for v in positions[node])
            given = node in (0, carried) or (right, forward) == (0, 1)
            out.append(given or self.approachable(*self.to_map(right, forward), reachable))
        return np.array(out, dtype=bool)

    def plan_revisit(self, max_actions: int = 64) -> list[int]:
        stamps = self.seen_at.tolist()
        best, oldest, links = (self.x, self.y, self.dir), stamps[self.x][self.y], None
        for (x, y, d), parents in self._poses(max_actions):
            if stamps[x][y] < oldest:
                best, oldest, links = (x, y, d), stamps[x][y], parents
        return [] if links is None else _actions_to(links, best)
