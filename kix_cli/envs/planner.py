"""A privileged planner: the upper bound every evaluation table shows.

It reads the full grid (what the learned agents never see: box contents, the whole
maze), plans over object interactions and acts with minigrid's low-level actions.

Planning works backwards from the goal. A weighted shortest path over cells runs from
the agent to the target through anything that could be cleared (closed and locked
doors, movable objects); the first obstruction on that path becomes the next
interaction:

* a closed door is opened;
* a locked door is opened with a key of its colour, which first becomes the target
  (fetched from the floor, or revealed from the box that hides it);
* a ball, box or key in the way is picked up and dropped where it blocks nothing.

Each interaction is turned into low-level actions by breadth-first search over the
agent's (x, y, direction) poses. The planner replans after every interaction, and
also as soon as its target moves (Task 3's goal) or an action has an unexpected
effect, so it solves the dynamic task too.
"""

from __future__ import annotations

import heapq
import itertools
import random
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from minigrid.core.actions import Actions
from minigrid.core.constants import DIR_TO_VEC
from minigrid.core.world_object import Box, Door, Key, WorldObj
from minigrid.minigrid_env import MiniGridEnv

Pos = tuple[int, int]
Pose = tuple[int, int, int]

# Extra cost of passing through a cell that needs an interaction first. Going round
# an object is cheaper than moving it; a locked door is the most expensive.
_CLOSED_DOOR_COST = 3
_MOVABLE_COST = 8
_LOCKED_DOOR_COST = 12


class PlannerError(RuntimeError):
    """The planner found no way to reach its target (a layout kix claims is solvable)."""


@dataclass
class Interaction:
    """One planned interaction: what it does, on which cell, as low-level actions."""

    kind: str
    target: Pos
    actions: list[int] = field(default_factory=list)


def _passable(cell: WorldObj | None) -> bool:
    return cell is None or (isinstance(cell, Door) and cell.is_open)


def _neighbours(pos: Pos) -> list[Pos]:
    x, y = pos
    return [(x + 1, y), (x, y + 1), (x - 1, y), (x, y - 1)]


class PrivilegedPlanner:
    """Plans on the full state of a (possibly wrapped) ObstructedMaze environment.

    Use it as an agent: ``action = planner.act()`` before each ``env.step(action)``,
    and ``planner.reset()`` after each ``env.reset()``.
    """

    def __init__(self, env: MiniGridEnv) -> None:
        self.env: MiniGridEnv = env.unwrapped
        self.interactions: list[Interaction] = []
        self._plan: deque[int] = deque()
        self._expected: tuple[Pos | None, int, object] | None = None
        self._watch: tuple[object, Pos | None] | None = None
        self._committed: list[Door] = []
        self._committed_for: tuple[Pos, bool] | None = None
        # Cells obstructions were cleared from: nothing is set down there again, which
        # rules out carrying two objects back and forth between two routes.
        self._cleared: set[Pos] = set()
        # States seen at interaction boundaries. Seeing one again means the greedy plan
        # is going round in a circle; from then on drop spots are picked at random
        # (from the planner's own seeded generator), which breaks the circle.
        self._seen_states: set[bytes] = set()
        self._rng = random.Random(0)
        self._randomise_drops = False

    # ------------------------------------------------------------------ agent API
    def reset(self) -> None:
        self.interactions.clear()
        self._plan.clear()
        self._expected = None
        self._watch = None
        self._committed.clear()
        self._committed_for = None
        self._cleared.clear()
        self._seen_states.clear()
        self._rng.seed(0)
        self._randomise_drops = False

    def act(self) -> int:
        """The next low-level action."""
        if self._plan and self._must_replan():
            self._plan.clear()
        if not self._plan:
            self._note_state()
            interaction = self._next_interaction()
            self.interactions.append(interaction)
            self._plan.extend(interaction.actions)
        action = self._plan.popleft()
        self._expected = self._predict(action)
        return action

    def _note_state(self) -> None:
        carried = self.env.carrying
        key = b"".join(
            [
                self._grid.encode().tobytes(),
                np.asarray(self._agent_pose(), dtype=np.int64).tobytes(),
                np.asarray(carried.encode() if carried else (0, 0, 0), dtype=np.int64).tobytes(),
            ]
        )
        if key in self._seen_states:
            self._randomise_drops = True
        self._seen_states.add(key)

    # --------------------------------------------------------------- state access
    @property
    def _grid(self):
        return self.env.grid

    def _cell(self, pos: Pos) -> WorldObj | None:
        x, y = pos
        if 0 <= x < self._grid.width and 0 <= y < self._grid.height:
            return self._grid.get(x, y)
        return None

    def _agent_pose(self) -> Pose:
        x, y = self.env.agent_pos
        return int(x), int(y), int(self.env.agent_dir)

    def _find(self, obj: WorldObj) -> tuple[Pos, bool] | None:
        """Position of ``obj`` and whether it is hidden in a box there."""
        width = self._grid.width
        for index, cell in enumerate(self._grid.grid):
            if cell is obj:
                return (index % width, index // width), False
            if isinstance(cell, Box) and cell.contains is obj:
                return (index % width, index // width), True
        return None

    def _objects(self, kind: type, color: str | None = None) -> list[tuple[WorldObj, Pos, bool]]:
        """Every object of a kind (and colour) on the grid, including inside boxes."""
        found = []
        width = self._grid.width
        for index, cell in enumerate(self._grid.grid):
            pos = (index % width, index // width)
            for obj, hidden in ((cell, False), (getattr(cell, "contains", None), True)):
                if isinstance(obj, kind) and (color is None or obj.color == color):
                    found.append((obj, pos, hidden and isinstance(cell, Box)))
        return found

    # ------------------------------------------------------------ replan triggers
    def _predict(self, action: int) -> tuple[Pos | None, int, object]:
        x, y, d = self._agent_pose()
        if action == Actions.forward:
            dx, dy = DIR_TO_VEC[d]
            front = (x + dx, y + dy)
            pos = front if _passable(self._cell(front)) else (x, y)
            return pos, d, self.env.carrying
        if action == Actions.left:
            return (x, y), (d - 1) % 4, self.env.carrying
        if action == Actions.right:
            return (x, y), (d + 1) % 4, self.env.carrying
        return None, d, None  # pickup / drop / toggle: checked by the next plan

    def _must_replan(self) -> bool:
        if self._expected is not None:
            pos, d, carrying = self._expected
            x, y, cur_d = self._agent_pose()
            if pos is not None and (
                (x, y) != pos or cur_d != d or self.env.carrying is not carrying
            ):
                return True
        if self._watch is not None:
            obj, where = self._watch
            found = self._find(obj)
            if (found[0] if found else None) != where:
                return True
        return False

    # ------------------------------------------------------------------- planning
    def _goal(self) -> WorldObj:
        goal = getattr(self.env, "obj", None)
        if goal is None:
            raise PlannerError("environment has no goal object (env.obj)")
        return goal

    def _next_interaction(self) -> Interaction:
        goal = self._goal()
        if self.env.carrying is goal:
            raise PlannerError("the goal is already carried; the episode should have ended")
        # Finish opening the locked doors already committed to (innermost first), so
        # a freed cell cannot flip the plan to a rival route half-way through. A goal
        # that moved (Task 3) cancels the commitments.
        where = self._find(goal)
        if where != self._committed_for:
            self._committed.clear()
        while self._committed:
            door = self._committed[-1]
            pos = self._find(door)
            if pos is not None and door.is_locked:
                self._watch = (goal, where[0] if where else None)
                return self._open_locked(pos[0], frozenset())
            self._committed.pop()
        self._committed_for = where
        return self._interaction_towards(goal, frozenset())

    def _open_locked(self, door_pos: Pos, opening: frozenset[Pos]) -> Interaction:
        """The next interaction towards opening the locked door at ``door_pos``."""
        path = self._route(door_pos, opening)
        if path is None:
            raise PlannerError(f"no route to the locked door at {door_pos}")
        for pos in path[1:-1]:
            if not _passable(self._cell(pos)):
                return self._clear(pos, set(path), opening)
        door = self._cell(door_pos)
        carrying = self.env.carrying
        if isinstance(carrying, Key) and carrying.color == door.color:
            return self._face_and(door_pos, Actions.toggle, "open-with-key")
        key = self._nearest_key(door.color, opening | {door_pos})
        return self._interaction_towards(key, opening | {door_pos})

    def _interaction_towards(self, obj: WorldObj, opening: frozenset[Pos]) -> Interaction:
        """The next interaction on the way to picking up ``obj``.

        ``opening`` holds the locked doors whose keys are being fetched: a route to one
        of their keys may not pass through them, which rules out circular plans.
        """
        if len(opening) > 8:
            raise PlannerError("interaction chain too deep; layout looks unsolvable")
        found = self._find(obj)
        if found is None:
            raise PlannerError(f"target {obj.type} is not on the grid")
        target, hidden = found
        self._watch = (obj, target)
        path = self._route(target, opening)
        if path is None:
            raise PlannerError(f"no route to the {obj.color} {obj.type} at {target}")
        avoid = set(path)
        for pos in path[1:-1]:
            if not _passable(self._cell(pos)):
                return self._clear(pos, avoid, opening)
        if hidden:
            return self._face_and(target, Actions.toggle, "reveal")
        if self.env.carrying is not None:
            return self._drop(avoid)
        return self._face_and(target, Actions.pickup, "pickup")

    def _clear(self, pos: Pos, avoid: set[Pos], opening: frozenset[Pos]) -> Interaction:
        """The next interaction that removes the obstruction at ``pos``."""
        cell = self._cell(pos)
        if isinstance(cell, Door) and not cell.is_locked:
            return self._face_and(pos, Actions.toggle, "open")
        if isinstance(cell, Door):
            if cell not in self._committed:
                self._committed.append(cell)
            return self._open_locked(pos, opening)
        if cell is not None and cell.can_pickup():
            return self._move_aside(pos, avoid)
        raise PlannerError(f"cannot clear {cell} at {pos}")

    def _nearest_key(self, color: str, forbidden: frozenset[Pos]) -> WorldObj:
        best: tuple[float, WorldObj] | None = None
        for key, pos, _hidden in self._objects(Key, color):
            path = self._route(pos, forbidden)
            if path is not None:
                cost = self._path_cost(path)
                if best is None or cost < best[0]:
                    best = (cost, key)
        if best is None:
            raise PlannerError(f"no reachable {color} key")
        return best[1]

    # ---------------------------------------------------------- interaction forms
    def _face_and(self, target: Pos, action: int, kind: str) -> Interaction:
        moves = self._face(self._agent_pose(), {target}, {})
        if moves is None:
            raise PlannerError(f"cannot face {target} for {kind}")
        return Interaction(kind, target, [*moves, action])

    def _drop(self, avoid: set[Pos]) -> Interaction:
        """Put down what is carried where it blocks nothing."""
        moves, cell = self._drop_moves(self._agent_pose(), avoid, {})
        return Interaction("drop", cell, [*moves, Actions.drop])

    def _move_aside(self, pos: Pos, avoid: set[Pos]) -> Interaction:
        """Pick up the obstruction at ``pos`` and put it down out of the way.

        Whatever the agent carries is set down first and picked up again afterwards,
        all in one interaction, so a fetched key is not forgotten on the way. Where to
        set it down is searched too: the nearest spot can wall the agent in.
        """
        pose = self._agent_pose()
        if self.env.carrying is None:
            plan = self._pick_and_drop(pose, pos, avoid, {}, None)
            if plan is None:
                raise PlannerError(f"nowhere to put the obstruction at {pos}")
            return Interaction("move", pos, plan)
        fallback = None
        for tries, (moves, held_at) in enumerate(self._drop_options(pose, avoid | {pos}, {})):
            rest = self._pick_and_drop(
                self._simulate(pose, moves), pos, avoid, {held_at: False}, held_at
            )
            if rest is not None:
                plan = [*moves, Actions.drop, *rest]
                if held_at not in avoid:
                    return Interaction("move", pos, plan)
                fallback = fallback or plan
            if tries > 64:
                break
        if fallback is None:
            raise PlannerError(f"no way to move the obstruction at {pos}")
        return Interaction("move", pos, fallback)

    def _pick_and_drop(
        self,
        pose: Pose,
        pos: Pos,
        avoid: set[Pos],
        changes: dict[Pos, bool],
        held_at: Pos | None,
    ) -> list[int] | None:
        """Actions that pick up ``pos``, drop it off the route (never back on ``pos``)
        and, if something was set down at ``held_at``, pick that up again."""
        moves = self._face(pose, {pos}, changes)
        if moves is None:
            return None
        actions = [*moves, Actions.pickup]
        pose = self._simulate(pose, moves)
        changes = {**changes, pos: True}
        for moves, dropped_at in self._drop_options(pose, avoid | {pos}, changes):
            if dropped_at == pos:
                continue
            after = self._simulate(pose, moves)
            tail = [*moves, Actions.drop]
            if held_at is not None:
                back = self._face(after, {held_at}, {**changes, dropped_at: False})
                if back is None:
                    continue
                tail += [*back, Actions.pickup]
            self._cleared.add(pos)
            return actions + tail
        return None

    def _simulate(self, pose: Pose, actions: list[int]) -> Pose:
        x, y, d = pose
        for action in actions:
            if action == Actions.left:
                d = (d - 1) % 4
            elif action == Actions.right:
                d = (d + 1) % 4
            elif action == Actions.forward:
                dx, dy = DIR_TO_VEC[d]
                x, y = x + dx, y + dy
        return x, y, d

    # ------------------------------------------------------------------- searches
    def _cost(self, cell: WorldObj | None) -> float:
        if _passable(cell):
            return 1
        if isinstance(cell, Door):
            if not cell.is_locked:
                return 1 + _CLOSED_DOOR_COST
            carried = self.env.carrying
            if isinstance(carried, Key) and carried.color == cell.color:
                # Holding its key makes the door almost free. The discount must exceed
                # _MOVABLE_COST: fetching the key may have freed a cell that opens a
                # rival route, and the plan must stay with the door the key was for.
                return 1
            if not self._objects(Key, cell.color):
                return float("inf")
            if isinstance(carried, Key):
                # Using another door would mean leaving the held key behind: committing
                # to the door it opens avoids flip-flopping between two routes.
                return 1 + 3 * _LOCKED_DOOR_COST
            return 1 + _LOCKED_DOOR_COST
        if cell.can_pickup():
            return 1 + _MOVABLE_COST
        return float("inf")  # walls

    def _in_grid(self, pos: Pos) -> bool:
        return 0 <= pos[0] < self._grid.width and 0 <= pos[1] < self._grid.height

    def _route(self, target: Pos, forbidden: frozenset[Pos] = frozenset()) -> list[Pos] | None:
        """Cheapest cell path from the agent to ``target`` (Dijkstra, both ends included)."""
        x, y, _ = self._agent_pose()
        start = (x, y)
        dist = {start: 0.0}
        parent: dict[Pos, Pos] = {}
        heap = [(0.0, start)]
        while heap:
            d, pos = heapq.heappop(heap)
            if pos == target:
                path = [pos]
                while pos in parent:
                    pos = parent[pos]
                    path.append(pos)
                return path[::-1]
            if d > dist[pos]:
                continue
            for nxt in _neighbours(pos):
                if not self._in_grid(nxt) or nxt in forbidden:
                    continue
                cost = 1 if nxt == target else self._cost(self._cell(nxt))
                if cost == float("inf"):
                    continue
                nd = d + cost
                if nd < dist.get(nxt, float("inf")):
                    dist[nxt] = nd
                    parent[nxt] = pos
                    heapq.heappush(heap, (nd, nxt))
        return None

    def _path_cost(self, path: list[Pos]) -> float:
        return sum(self._cost(self._cell(p)) for p in path[1:-1]) + 1

    def _free(self, pos: Pos, changes: dict[Pos, bool]) -> bool:
        """Whether ``pos`` is an empty floor cell once the planned ``changes`` are made."""
        if pos in changes:
            return changes[pos]
        return self._in_grid(pos) and self._cell(pos) is None

    def _walkable(self, pos: Pos, changes: dict[Pos, bool]) -> bool:
        if pos in changes:
            return changes[pos]
        return self._in_grid(pos) and _passable(self._cell(pos))

    def _pose_search(
        self, start: Pose, is_goal: Callable[[Pose], bool], changes: dict[Pos, bool]
    ) -> Iterator[tuple[list[int], Pose]]:
        """BFS over poses with left/right/forward: yields (actions, pose) for each goal
        pose, shortest first."""
        parent: dict[Pose, tuple[Pose, int] | None] = {start: None}
        queue = deque([start])
        while queue:
            pose = queue.popleft()
            if is_goal(pose):
                goal_pose, actions = pose, []
                while (step := parent[pose]) is not None:
                    pose, action = step
                    actions.append(action)
                yield actions[::-1], goal_pose
                pose = goal_pose
            x, y, d = pose
            dx, dy = DIR_TO_VEC[d]
            successors = [((x, y, (d - 1) % 4), Actions.left), ((x, y, (d + 1) % 4), Actions.right)]
            if self._walkable((x + dx, y + dy), changes):
                successors.append(((x + dx, y + dy, d), Actions.forward))
            for nxt, action in successors:
                if nxt not in parent:
                    parent[nxt] = (pose, action)
                    queue.append(nxt)

    def _face(self, start: Pose, targets: set[Pos], changes: dict[Pos, bool]) -> list[int] | None:
        def facing(pose: Pose) -> bool:
            return _front(pose) in targets

        found = next(self._pose_search(start, facing, changes), None)
        return None if found is None else found[0]

    def _drop_options(
        self, start: Pose, avoid: set[Pos], changes: dict[Pos, bool]
    ) -> Iterator[tuple[list[int], Pos]]:
        """(moves, cell) for putting down what is carried, nearest first.

        Best are cells off the route, not beside a doorway and not cleared before;
        then any cell off the route; then any free cell.
        """
        width = self._grid.width
        door_side = {
            n
            for index, cell in enumerate(self._grid.grid)
            if isinstance(cell, Door)
            for n in _neighbours((index % width, index // width))
        }

        def good_drop(pose: Pose) -> bool:
            front = _front(pose)
            return (
                self._free(front, changes)
                and front not in avoid
                and front not in door_side
                and front not in self._cleared
            )

        def off_route(pose: Pose) -> bool:
            front = _front(pose)
            return self._free(front, changes) and front not in avoid

        def any_drop(pose: Pose) -> bool:
            return self._free(_front(pose), changes)

        for goal in (good_drop, off_route, any_drop):
            options = self._pose_search(start, goal, changes)
            if self._randomise_drops:
                options = list(itertools.islice(options, 64))
                self._rng.shuffle(options)
            for actions, pose in options:
                yield actions, _front(pose)

    def _drop_moves(
        self, start: Pose, avoid: set[Pos], changes: dict[Pos, bool]
    ) -> tuple[list[int], Pos]:
        found = next(self._drop_options(start, avoid, changes), None)
        if found is None:
            raise PlannerError("nowhere to drop the carried object")
        return found


def _front(pose: Pose) -> Pos:
    dx, dy = DIR_TO_VEC[pose[2]]
    return pose[0] + dx, pose[1] + dy


@dataclass
class PlannedEpisode:
    seed: int
    success: bool
    steps: int
    episode_return: float
    interactions: list[str]
    goal_moved: bool = False


def run_planner_episode(env, seed: int, max_steps: int | None = None) -> PlannedEpisode:
    """Play one episode with the privileged planner; returns what happened."""
    env.reset(seed=seed)
    planner = PrivilegedPlanner(env)
    total, steps, moved = 0.0, 0, False
    limit = max_steps or env.unwrapped.max_steps
    while steps < limit:
        _obs, reward, terminated, truncated, info = env.step(planner.act())
        total += float(reward)
        steps += 1
        moved = moved or bool(info.get("goal_moved", False))
        if terminated or truncated:
            break
    success = bool(terminated) and total > 0
    kinds = [i.kind for i in planner.interactions]
    return PlannedEpisode(seed, success, steps, total, kinds, moved)


__all__ = [
    "Interaction",
    "PlannedEpisode",
    "PlannerError",
    "PrivilegedPlanner",
    "run_planner_episode",
]
