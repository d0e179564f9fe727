"""minigrid's step for many environments in one compiled call, on array state.

The second kernel of the compiled collection engine (docs/performance.md).
:class:`CompiledGrids` loads a batch of reset minigrid environments into arrays and
:meth:`CompiledGrids.step` advances all of them by one action each in one numba call
(``cache=True, nogil=True``): ``MiniGridEnv.step`` (turns, forward through what
``can_overlap``, goal and lava, pickup of what ``can_pickup`` into empty hands, drop
onto an empty cell, toggle of doors and boxes), ``ObstructedMazeEnv.step`` (success
on picking up ``env.obj``), Task 3's moving goal (``MovingGoalTask.step``), skill
pretraining's scenes (``SkillScene.step``: minigrid's, without reward or termination)
and the ``TimeLimit`` wrapper's truncation, with reward, terminated and truncated as
minigrid computes them. Tasks 1 and 2 only change the layout, so they step as Task 0.

State, per environment, in the wall-padded layout of
:class:`~kix_cli.envs.fast_view.FastObservationWrapper` (cell ``(x, y)`` at flat index
``(x + PAD) * (height + 2 * PAD) + y + PAD``), so that the observation kernel of
:mod:`kix_cli.envs.compiled_view` reads it as it is (:meth:`CompiledGrids.images`):

* every object gets an integer id at load (1, 2, ... in the grid's order, then what
  the agent carries, then box contents; 0 is nothing), kept for the episode, and
  ``objects(n)[id]`` is the minigrid object behind it, so callers can map back;
* per cell: the id of the object there, its encoding (type, colour, state) and whether
  it blocks sight; per object: its encoding and the id of what it contains;
* the agent's (x, y, direction), the id it carries, the step count and limits, the id
  whose pickup ends the episode, and for Task 3 the cells of the goal's room and the
  random draws of its one move.

Task 3's move is random (``_rand_elem`` and ``place_obj`` on the environment's
generator). Nothing else in an episode draws from that generator, so the draws are
made at load on a copy of it, as minigrid would make them: the room, then the 1,001
candidate cells ``place_obj(max_tries=1000)`` can try; the kernel takes the first one
that is free when the move happens. A copy of the generator kept per environment is
advanced by the draws the move used (:meth:`CompiledGrids.rng_state`), so a later
unseeded reset can start where minigrid's would.

:meth:`CompiledGrids.observations` and :meth:`CompiledGrids.interaction_states` give
the agent's observation dict (object identities included) and the skills'
``InteractionState`` from the same arrays (:mod:`kix_cli.envs.compiled_obs`).

minigrid stays the reference and keeps doing resets: reset it, then :meth:`load` the
environment again. :func:`grid_state` reads a minigrid environment into the form
:meth:`CompiledGrids.state` gives, which ``tests/test_compiled_step.py`` compares
after every step of random and planned play on every task. Collection does not use
it yet.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numba
import numpy as np
from kix_registry.state import InteractionState
from minigrid.core.constants import DIR_TO_VEC, OBJECT_TO_IDX
from minigrid.core.world_object import Ball, Box, Door, Floor, Goal, Key, Lava, Wall
from minigrid.envs.obstructedmaze import ObstructedMazeEnv
from minigrid.minigrid_env import MiniGridEnv

from kix_cli.envs import compiled_judge, compiled_obs
from kix_cli.envs.compiled_view import _observe
from kix_cli.envs.fast_view import PAD, FastObservationWrapper
from kix_cli.envs.scenes import SkillScene
from kix_cli.envs.tasks import MovingGoalTask
from kix_cli.knowledge.view import VIEW_SIZE, ObjectViewWrapper

_DIRS = np.asarray(DIR_TO_VEC, dtype=np.int64)  # (4, 2): east, south, west, north
_EMPTY = OBJECT_TO_IDX["empty"]
_WALL = OBJECT_TO_IDX["wall"]
_FLOOR = OBJECT_TO_IDX["floor"]
_DOOR = OBJECT_TO_IDX["door"]
_KEY = OBJECT_TO_IDX["key"]
_BALL = OBJECT_TO_IDX["ball"]
_BOX = OBJECT_TO_IDX["box"]
_GOAL = OBJECT_TO_IDX["goal"]
_LAVA = OBJECT_TO_IDX["lava"]
_OPEN, _CLOSED, _LOCKED = 0, 1, 2  # a door's state byte, as Door.encode gives it
_WALL_ENCODING = Wall().encode()
# Exactly these classes: a subclass could change what can_overlap/toggle/... do.
_KNOWN_OBJECTS = frozenset((Wall, Floor, Door, Key, Ball, Box, Goal, Lava))
_MOVE_TRIES = 1001  # place_obj(max_tries=1000) draws up to 1,001 cells, then raises
_ERRORS = {
    1: "the goal is not on the grid when it must move (minigrid asserts)",
    2: "no free cell for the moving goal in 1,001 tries (minigrid raises RecursionError)",
}


@numba.njit(cache=True, nogil=True, inline="always")
def _put(cells, enc, opaque, obj_enc, n, k, obj) -> None:
    """Object ``obj`` (0: nothing) into flat cell ``k`` of environment ``n``."""
    cells[n, k] = obj
    if obj == 0:
        enc[n, k, 0] = _EMPTY
        enc[n, k, 1] = 0
        enc[n, k, 2] = 0
        opaque[n, k] = False
    else:
        t = obj_enc[n, obj, 0]
        for c in range(3):
            enc[n, k, c] = obj_enc[n, obj, c]
        opaque[n, k] = t == _WALL or (t == _DOOR and obj_enc[n, obj, 2] != _OPEN)


@numba.njit(cache=True, nogil=True)
def _step(
    actions,
    cells,
    enc,
    opaque,
    heights,
    obj_enc,
    contains,
    agent,
    carrying,
    carried_enc,
    step_count,
    max_steps,
    limit,
    target,
    moving,
    goal_room,
    draws,
    dirs,
    reward,
    terminated,
    truncated,
    goal_moved,
    used,
    status,
) -> None:
    """One step of every environment whose action is not -1 (those are left as
    they are); the order of minigrid's checks is kept."""
    for n in range(actions.shape[0]):
        a = actions[n]
        if a < 0:
            reward[n] = 0.0
            terminated[n] = False
            truncated[n] = False
            goal_moved[n] = False
            continue
        step_count[n] += 1
        count = step_count[n]
        r = 0.0
        term = False
        hp = heights[n]
        x, y, d = agent[n, 0], agent[n, 1], agent[n, 2]
        fx = x + dirs[d, 0]
        fy = y + dirs[d, 1]
        k = (fx + PAD) * hp + fy + PAD
        front = cells[n, k]
        ftype = obj_enc[n, front, 0]  # row 0 is all zeros: nothing there
        if a == 0:
            agent[n, 2] = d + 3 if d == 0 else d - 1
        elif a == 1:
            agent[n, 2] = (d + 1) % 4
        elif a == 2:
            # can_overlap: nothing there, goal, floor, lava, an open door
            overlap = ftype in (_GOAL, _FLOOR, _LAVA)
            if front == 0 or overlap or (ftype == _DOOR and obj_enc[n, front, 2] == _OPEN):
                agent[n, 0] = fx
                agent[n, 1] = fy
            if ftype == _GOAL:
                term = True
                r = 1 - 0.9 * (count / max_steps[n])
            if ftype == _LAVA:
                term = True
        elif a == 3:
            if ftype in (_KEY, _BALL, _BOX) and carrying[n] == 0:  # can_pickup
                carrying[n] = front
                _put(cells, enc, opaque, obj_enc, n, k, 0)
        elif a == 4:
            if front == 0 and carrying[n] != 0:
                _put(cells, enc, opaque, obj_enc, n, k, carrying[n])
                carrying[n] = 0
        elif a == 5:
            if ftype == _DOOR:
                state = obj_enc[n, front, 2]
                if state == _LOCKED:
                    held = carrying[n]
                    if (
                        held != 0
                        and obj_enc[n, held, 0] == _KEY
                        and obj_enc[n, held, 1] == obj_enc[n, front, 1]
                    ):
                        obj_enc[n, front, 2] = _OPEN
                else:
                    obj_enc[n, front, 2] = _CLOSED if state == _OPEN else _OPEN
                _put(cells, enc, opaque, obj_enc, n, k, front)
            elif ftype == _BOX:  # Box.toggle: the box becomes its contents
                _put(cells, enc, opaque, obj_enc, n, k, contains[n, front])
        # a == 6 (done) changes nothing
        trunc = count >= limit[n]
        # ObstructedMazeEnv.step: picking up (holding, after a pickup) the goal wins.
        if a == 3 and target[n] != 0 and carrying[n] == target[n]:
            r = 1 - 0.9 * (count / max_steps[n])
            term = True
        moved = False
        # MovingGoalTask.step: once, on first entering the goal's room, unless won.
        # Its checks are kept as they are, though in Task 3's layouts neither bites:
        # the agent enters by moving, not by a winning pickup, and a cell of the
        # neighbouring room can hold the agent only in a doorway, which its door fills.
        if moving[n] and not term:
            ax, ay = agent[n, 0], agent[n, 1]
            if goal_room[n, (ax + PAD) * hp + ay + PAD]:
                moving[n] = False
                moved = True
                old = -1
                for kk in range(cells.shape[1]):
                    if cells[n, kk] == target[n]:
                        old = kk
                        break
                if old < 0:
                    status[n] = 1
                else:
                    _put(cells, enc, opaque, obj_enc, n, old, 0)
                    used[n] = draws.shape[1]
                    status[n] = 2
                    for t in range(draws.shape[1]):
                        px, py = draws[n, t, 0], draws[n, t, 1]
                        kk = (px + PAD) * hp + py + PAD
                        if cells[n, kk] != 0 or (px == ax and py == ay):
                            continue
                        _put(cells, enc, opaque, obj_enc, n, kk, target[n])
                        used[n] = t + 1
                        status[n] = 0
                        break
        held = carrying[n]
        if held == 0:
            carried_enc[n, 0] = _EMPTY
            carried_enc[n, 1] = 0
            carried_enc[n, 2] = 0
        else:
            for c in range(3):
                carried_enc[n, c] = obj_enc[n, held, c]
        reward[n] = r
        terminated[n] = term
        truncated[n] = trunc
        goal_moved[n] = moved


class Observations(NamedTuple):
    """What :meth:`CompiledGrids.observations` returns: ``FastObservationWrapper``'s
    observation dict for every environment, as batch arrays."""

    image: np.ndarray  # (N, 7, 7, 3) uint8
    direction: np.ndarray  # (N,) int64
    object_ids: np.ndarray  # (N, 7, 7) int32
    carried_id: np.ndarray  # (N,) int32
    mission: list[str]


class StepResult(NamedTuple):
    """What one :meth:`CompiledGrids.step` returns, one entry per environment."""

    reward: np.ndarray  # float64
    terminated: np.ndarray  # bool
    truncated: np.ndarray  # bool
    goal_moved: np.ndarray  # bool: Task 3's info["goal_moved"] (False elsewhere)


class _Loaded(NamedTuple):
    """One environment read into arrays (not yet in the batch's)."""

    width: int
    height: int
    cells: np.ndarray  # (padded cells,) int32
    obj_enc: np.ndarray  # (objects + 1, 3) uint8
    contains: np.ndarray  # (objects + 1,) int32
    objects: list[Any]
    agent: tuple[int, int, int]
    carrying: int
    step_count: int
    max_steps: int
    limit: int
    target: int
    moving: bool
    silent: bool  # SkillScene's step: no reward, no termination
    goal_room: np.ndarray  # (padded cells,) bool
    draws: np.ndarray  # (_MOVE_TRIES, 2) int64
    room_choices: int  # how many rooms the move chose from
    ranges: tuple[int, int, int, int]  # the chosen room's x and y draw ranges
    rng: np.random.Generator | None
    see_through: bool
    view_size: int
    mission: str
    identities: np.ndarray  # (objects + 1,) int32: identity given so far, -1 for none
    next_identity: int


def _base(env: gym.Env) -> tuple[MiniGridEnv, int | None]:
    """The minigrid environment under the wrappers, and the TimeLimit's limit if any.

    Wrappers that change actions or rewards are refused: the kernel would not
    reproduce them. Observation wrappers change nothing the step computes.
    """
    limit = None
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, gym.RewardWrapper | gym.ActionWrapper):
            raise ValueError(
                f"{type(layer).__name__} changes rewards or actions; the compiled step "
                "reproduces minigrid's"
            )
        if isinstance(layer, gym.wrappers.TimeLimit):
            elapsed = layer._elapsed_steps
            if elapsed is not None and elapsed != layer.unwrapped.step_count:
                raise ValueError("the TimeLimit counts other steps than minigrid's step_count")
            wrapped = layer._max_episode_steps
            limit = wrapped if limit is None else min(limit, wrapped)
        layer = layer.env
    if not isinstance(layer, MiniGridEnv):
        raise ValueError(f"{type(layer).__name__} is not a minigrid environment")
    return layer, limit


def _rules(base: MiniGridEnv) -> tuple[bool, bool, bool]:
    """(wins on picking up env.obj, has Task 3's moving goal, never rewards nor
    terminates), or refused."""
    step = type(base).step
    if step is MiniGridEnv.step:
        return False, False, False
    if step is ObstructedMazeEnv.step:
        return True, False, False
    if step is MovingGoalTask.step:
        return True, True, False
    if step is SkillScene.step:  # minigrid's step, its reward and termination dropped
        return False, False, True
    raise ValueError(
        f"{type(base).__name__} has its own step rules; the compiled step reproduces "
        "MiniGridEnv's, ObstructedMazeEnv's, MovingGoalTask's and SkillScene's"
    )


def _identities(
    env: gym.Env, objects: list[Any], numbers: dict[int, int]
) -> tuple[np.ndarray, int]:
    """The identities an observation wrapper in ``env`` has given ``objects`` (ids by
    ``numbers``, from ``id()``) this episode (-1 for none) and the next one it would
    give; none given without one."""
    given = np.full(len(objects), -1, dtype=np.int32)
    given[0] = 0
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, FastObservationWrapper):
            # Its own few numbered objects, not every wall: identity_of of each
            for number, obj in enumerate(layer._objects[1:], start=1):
                found = numbers.get(id(obj))
                if found is not None:
                    given[found] = max(int(layer._ident[number]), 0) or -1
            return given, layer._next_identity
        if isinstance(layer, ObjectViewWrapper):
            for i, obj in enumerate(objects[1:], start=1):
                given[i] = layer.identity_of(obj) or -1
            return given, len(layer.identities._ids) + 1
        layer = layer.env
    return given, 1


def _read(env: gym.Env) -> _Loaded:
    base, time_limit = _base(env)
    wins, moves, silent = _rules(base)
    grid = base.grid
    w, h = grid.width, grid.height
    hp = h + 2 * PAD
    size = (w + 2 * PAD) * hp
    numbers: dict[int, int] = {}
    objects: list[Any] = [None]

    def number(obj: Any) -> int:
        if obj is None:
            return 0
        kind = type(obj)
        if kind not in _KNOWN_OBJECTS:
            raise ValueError(f"the compiled step does not know {kind.__name__} objects")
        if kind is Wall:
            # Stateless, so one wall object may fill many cells (the skill scenes'
            # walls do); each cell still gets a number of its own.
            objects.append(obj)
            return len(objects) - 1
        key = id(obj)
        if key in numbers:
            raise ValueError(f"one {obj.type} object is in two places")
        if kind is Door and obj.is_open and obj.is_locked:
            raise ValueError("a door both open and locked has no state byte of its own")
        numbers[key] = found = len(objects)
        objects.append(obj)
        return found

    cells = np.zeros(size, dtype=np.int32)
    # minigrid's cells row by row (y, then x), the order the ids are given in, written
    # into the padded layout at once: cell (x, y) at (x + PAD) * hp + y + PAD
    ids = np.array([number(cell) for cell in grid.grid], dtype=np.int32).reshape(h, w)
    cells.reshape(w + 2 * PAD, hp)[PAD : PAD + w, PAD : PAD + h] = ids.T
    carrying = number(base.carrying)
    contains = [0] * len(objects)
    # Box contents (and theirs) last: they are numbered as the boxes are met.
    i = 1
    while i < len(objects):
        obj = objects[i]
        if isinstance(obj, Box) and obj.contains is not None:
            contains[i] = number(obj.contains)
            contains.extend([0] * (len(objects) - len(contains)))
        i += 1
    obj_enc = np.zeros((len(objects), 3), dtype=np.uint8)
    if len(objects) > 1:
        obj_enc[1:] = [obj.encode() for obj in objects[1:]]
    for i in range(1, len(objects)):
        if contains[i] and compiled_obs.nesting(contains, i) > compiled_obs.MAX_NESTING:
            deep = compiled_obs.MAX_NESTING
            raise ValueError(f"boxes nested more than {deep} deep have no description code")
    identities, next_identity = _identities(env, objects, numbers)
    max_steps = int(base.max_steps)
    limit = max_steps if time_limit is None else min(max_steps, int(time_limit))
    target = 0
    if wins:
        target = numbers.get(id(base.obj), 0)
    goal_room = np.zeros(size, dtype=np.bool_)
    draws = np.zeros((_MOVE_TRIES, 2), dtype=np.int64)
    choices, ranges, rng = 0, (0, 0, 0, 0), None
    moving = moves and base.goal_move is None
    if moving:
        room = base.goal_room
        left, top = room.top
        rw, rh = room.size
        for x in range(left + 1, left + rw - 1):
            for y in range(top + 1, top + rh - 1):
                goal_room[(x + PAD) * hp + y + PAD] = True
        for pos, door in zip(room.door_pos, room.doors):
            if door is not None:
                goal_room[(int(pos[0]) + PAD) * hp + int(pos[1]) + PAD] = True
        neighbours = [
            other
            for other, door in zip(room.neighbors, room.doors)
            if other is not None and door is not None
        ]
        rng = copy.deepcopy(base.np_random)
        ahead = copy.deepcopy(rng)
        # MovingGoalTask._move_goal's calls, in its order: _rand_elem, then place_obj.
        choices = len(neighbours)
        chosen = neighbours[int(ahead.integers(0, choices))]
        x0, y0 = max(chosen.top[0], 0), max(chosen.top[1], 0)
        ranges = (x0, min(x0 + chosen.size[0], w), y0, min(y0 + chosen.size[1], h))
        for t in range(_MOVE_TRIES):
            draws[t, 0] = ahead.integers(ranges[0], ranges[1])
            draws[t, 1] = ahead.integers(ranges[2], ranges[3])
    x, y = base.agent_pos
    return _Loaded(
        width=w,
        height=h,
        cells=cells,
        obj_enc=obj_enc,
        contains=np.asarray(contains, dtype=np.int32),
        objects=objects,
        agent=(int(x), int(y), int(base.agent_dir)),
        carrying=carrying,
        step_count=int(base.step_count),
        max_steps=max_steps,
        limit=limit,
        target=target,
        moving=moving,
        silent=silent,
        goal_room=goal_room,
        draws=draws,
        room_choices=choices,
        ranges=ranges,
        rng=rng,
        see_through=bool(base.see_through_walls),
        view_size=int(base.agent_view_size),
        mission=base.mission,
        identities=identities,
        next_identity=next_identity,
    )


@numba.njit(cache=True, nogil=True)
def _pairs_problem(envs, targets, object_counts) -> int:
    """0 when every pair names an environment and one of its object ids; 1: an
    environment index out of range; 2: a target that is no object of its environment
    (id 0 is no object). One compiled pass, where five numpy checks cost more than the
    snapshot itself."""
    for q in range(envs.shape[0]):
        if envs[q] < 0 or envs[q] >= object_counts.shape[0]:
            return 1
        if targets[q] < 1 or targets[q] >= object_counts[envs[q]]:
            return 2
    return 0


class CompiledGrids:
    """A batch of minigrid environments as arrays, stepped by one compiled call.

    ``CompiledGrids(envs)`` loads every environment as it is now (reset them first);
    :meth:`load` reloads one after minigrid has reset it. The compiled state is a copy:
    :meth:`step` does not touch the minigrid environments.

    Object identities (:meth:`observations`) are given as ``FastObservationWrapper``
    gives them when it observes every state: a state :meth:`step` leaves behind
    without an :meth:`observations` call is observed before the next step, so the
    numbering does not depend on which states the caller looked at. With
    ``observe_every_state=False`` that is left out (a caller that only steps pays no
    observation): identities are then given over the states :meth:`observations`
    is called on, as a wrapper observing only those would give them. A load starts
    the numbering afresh, or goes on with the one of an observation wrapper
    (``FastObservationWrapper``, ``ObjectViewWrapper``) found in the environment.
    Observations are for 7x7 views only; environments with other view sizes step
    and give snapshots, without identities.
    """

    def __init__(self, envs: Sequence[gym.Env], observe_every_state: bool = True) -> None:
        self.observe_every_state = observe_every_state
        n = len(envs)
        self._size = 0
        self._capacity = 0
        self._allocate(n, 1, 1)
        self._objects: list[list[Any]] = [[None] for _ in range(n)]
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._moves: list[tuple[int, tuple[int, int, int, int]]] = [(0, (0, 0, 0, 0))] * n
        for i, env in enumerate(envs):
            self.load(i, env)

    def __len__(self) -> int:
        return len(self.agent)

    # ------------------------------------------------------------------ arrays
    def _allocate(self, n: int, size: int, capacity: int) -> None:
        """Batch arrays for ``size`` padded cells and ``capacity`` object rows,
        keeping what is already loaded."""
        old = self.__dict__.copy()
        self.cells = np.zeros((n, size), dtype=np.int32)
        self.enc = np.zeros((n, size, 3), dtype=np.uint8)
        self.enc[:] = _WALL_ENCODING
        self.opaque = np.ones((n, size), dtype=np.bool_)
        self.goal_room = np.zeros((n, size), dtype=np.bool_)
        self.obj_enc = np.zeros((n, capacity, 3), dtype=np.uint8)
        self.contains = np.zeros((n, capacity), dtype=np.int32)
        self.ident = np.full((n, capacity), -1, dtype=np.int32)  # per id, -1: not seen
        self.ident[:, 0] = 0
        if self._size:
            s, c = self._size, self._capacity
            for name in ("cells", "enc", "opaque", "goal_room"):
                getattr(self, name)[:, :s] = old[name]
            self.obj_enc[:, :c] = old["obj_enc"]
            self.contains[:, :c] = old["contains"]
            self.ident[:, :c] = old["ident"]
        else:
            self.widths = np.zeros(n, dtype=np.int64)
            self.heights = np.zeros(n, dtype=np.int64)  # padded heights
            self.agent = np.zeros((n, 3), dtype=np.int64)  # x, y, direction
            self.carrying = np.zeros(n, dtype=np.int32)
            self.carried_enc = np.zeros((n, 3), dtype=np.uint8)
            self.step_count = np.zeros(n, dtype=np.int64)
            self.max_steps = np.ones(n, dtype=np.int64)
            self.limit = np.ones(n, dtype=np.int64)
            self.target = np.zeros(n, dtype=np.int32)
            self.moving = np.zeros(n, dtype=np.bool_)
            self.silent = np.zeros(n, dtype=np.bool_)
            self.moved = np.zeros(n, dtype=np.bool_)
            self.draws = np.zeros((n, _MOVE_TRIES, 2), dtype=np.int64)
            self.see_through = np.zeros(n, dtype=np.bool_)
            self.view_sizes = np.zeros(n, dtype=np.int64)
            self.object_counts = np.zeros(n, dtype=np.int64)  # ids 1 .. count - 1
            self.next_identity = np.ones(n, dtype=np.int32)
            self.observed = np.zeros(n, dtype=np.bool_)  # identities given for this state
            self.missions = [""] * n
        self._size, self._capacity = size, capacity

    def load(self, n: int, env: gym.Env) -> None:
        """Read environment ``env`` into slot ``n`` (after minigrid reset it)."""
        loaded = _read(env)
        size, objects = len(loaded.cells), len(loaded.objects)
        if size > self._size or objects > self._capacity:
            self._allocate(len(self), max(size, self._size), max(objects, self._capacity))
        self.cells[n] = 0
        self.cells[n, :size] = loaded.cells
        self.enc[n] = _WALL_ENCODING
        self.opaque[n] = True
        self.obj_enc[n] = 0
        self.obj_enc[n, :objects] = loaded.obj_enc
        self.contains[n] = 0
        self.contains[n, :objects] = loaded.contains
        self.ident[n] = -1
        self.ident[n, :objects] = loaded.identities
        self.next_identity[n] = loaded.next_identity
        self.observed[n] = False
        self.object_counts[n] = objects
        self.missions[n] = loaded.mission
        w, hp = loaded.width, loaded.height + 2 * PAD
        inner = (slice(PAD, PAD + w), slice(PAD, PAD + loaded.height))
        ids = loaded.cells.reshape(w + 2 * PAD, hp)[inner]
        codes = loaded.obj_enc[ids]
        codes[ids == 0] = (_EMPTY, 0, 0)
        self.enc[n, :size].reshape(w + 2 * PAD, hp, 3)[inner] = codes
        types = codes[..., 0]
        self.opaque[n, :size].reshape(w + 2 * PAD, hp)[inner] = (types == _WALL) | (
            (types == _DOOR) & (codes[..., 2] != _OPEN)
        )
        self.goal_room[n] = False
        self.goal_room[n, :size] = loaded.goal_room
        self.widths[n] = loaded.width
        self.heights[n] = hp
        self.agent[n] = loaded.agent
        self.carrying[n] = loaded.carrying
        held = loaded.carrying
        self.carried_enc[n] = loaded.obj_enc[held] if held else (_EMPTY, 0, 0)
        self.step_count[n] = loaded.step_count
        self.max_steps[n] = loaded.max_steps
        self.limit[n] = loaded.limit
        self.target[n] = loaded.target
        self.moving[n] = loaded.moving
        self.silent[n] = loaded.silent
        self.moved[n] = isinstance(env.unwrapped, MovingGoalTask) and not loaded.moving
        self.draws[n] = loaded.draws
        self.see_through[n] = loaded.see_through
        self.view_sizes[n] = loaded.view_size
        self._objects[n] = loaded.objects
        self._rngs[n] = loaded.rng
        self._moves[n] = (loaded.room_choices, loaded.ranges)

    # -------------------------------------------------------------------- step
    def step(self, actions: np.ndarray | Sequence[int]) -> StepResult:
        """Advance every environment by its action (0-6, minigrid's ``Actions``;
        -1 leaves an environment as it is, with no reward and neither flag).

        Bad actions are refused before anything moves. Raises RuntimeError where
        minigrid would raise (Task 3's goal with nowhere to go).
        """
        actions = np.asarray(actions, dtype=np.int64)
        n = len(self)
        if actions.shape != (n,):
            raise ValueError(f"expected {n} actions, got shape {actions.shape}")
        if n and (actions.min() < -1 or actions.max() > 6):
            raise ValueError(
                f"unknown action among {actions.tolist()}: actions are 0 to 6 (-1: no step)"
            )
        result = StepResult(
            np.zeros(n, dtype=np.float64),
            np.zeros(n, dtype=np.bool_),
            np.zeros(n, dtype=np.bool_),
            np.zeros(n, dtype=np.bool_),
        )
        if self.observe_every_state and not self.observed.all():
            # Identities exist for 7x7 views only; other environments just step.
            self._observe(~self.observed & (self.view_sizes == VIEW_SIZE))
        used = np.zeros(n, dtype=np.int64)
        status = np.zeros(n, dtype=np.int8)
        _step(
            actions,
            self.cells,
            self.enc,
            self.opaque,
            self.heights,
            self.obj_enc,
            self.contains,
            self.agent,
            self.carrying,
            self.carried_enc,
            self.step_count,
            self.max_steps,
            self.limit,
            self.target,
            self.moving,
            self.goal_room,
            self.draws,
            _DIRS,
            *result,
            used,
            status,
        )
        self.observed[actions >= 0] = False
        if self.silent.any():  # SkillScene's step keeps only minigrid's truncation
            result.reward[self.silent] = 0.0
            result.terminated[self.silent] = False
        if status.any():
            i = int(np.flatnonzero(status)[0])
            raise RuntimeError(f"environment {i}: {_ERRORS[int(status[i])]}")
        for i in np.flatnonzero(result.goal_moved):
            self.moved[i] = True
            self._advance_rng(int(i), int(used[i]))
        return result

    def _advance_rng(self, n: int, tries: int) -> None:
        """The generator's draws of Task 3's move: the room, then ``tries`` cells."""
        rng = self._rngs[n]
        assert rng is not None
        choices, (x0, x1, y0, y1) = self._moves[n]
        rng.integers(0, choices)
        for _ in range(tries):
            rng.integers(x0, x1)
            rng.integers(y0, y1)

    # ----------------------------------------------------------- observation
    def images(self) -> np.ndarray:
        """(N, 7, 7, 3) uint8: each environment's ``gen_obs()["image"]`` in this state."""
        if np.any(self.view_sizes != VIEW_SIZE):
            raise ValueError(f"only agent_view_size={VIEW_SIZE} is supported")
        out = np.empty((len(self), VIEW_SIZE, VIEW_SIZE, 3), dtype=np.uint8)
        _observe(
            self.enc,
            self.opaque,
            self.heights,
            self.agent,
            self.carried_enc,
            self.see_through,
            _DIRS,
            out,
        )
        return out

    def _observe(self, active: np.ndarray) -> Observations:
        """Run the observation kernel on the ``active`` environments (the others'
        rows of the result are left as allocated)."""
        n = len(self)
        image = np.empty((n, VIEW_SIZE, VIEW_SIZE, 3), dtype=np.uint8)
        object_ids = np.empty((n, VIEW_SIZE, VIEW_SIZE), dtype=np.int32)
        carried_id = np.empty(n, dtype=np.int32)
        compiled_obs.observe(
            active,
            self.cells,
            self.enc,
            self.opaque,
            self.heights,
            self.agent,
            self.carrying,
            self.carried_enc,
            self.obj_enc,
            self.ident,
            self.next_identity,
            self.see_through,
            _DIRS,
            image,
            object_ids,
            carried_id,
        )
        self.observed |= active
        return Observations(image, self.agent[:, 2].copy(), object_ids, carried_id, self.missions)

    def observations(self) -> Observations:
        """Every environment's observation in this state, one compiled call: the image,
        direction, ``object_ids`` and ``carried_id`` of ``FastObservationWrapper``,
        identities given to objects seen for the first time as it gives them."""
        if np.any(self.view_sizes != VIEW_SIZE):
            raise ValueError(f"only agent_view_size={VIEW_SIZE} is supported")
        return self._observe(np.ones(len(self), dtype=np.bool_))

    def observation_dicts(self) -> list[dict[str, Any]]:
        """:meth:`observations` as one ``FastObservationWrapper.observation()`` dict
        per environment (the arrays are views into the batch's)."""
        obs = self.observations()
        # Iterating an array gives its rows (views) and scalars faster than indexing.
        return [
            {
                "image": image,
                "direction": direction,
                "mission": mission,
                "object_ids": ids,
                "carried_id": carried,
            }
            for image, direction, ids, carried, mission in zip(*obs)
        ]

    def observation_dicts_of(self, envs: Sequence[int]) -> list[dict[str, Any]]:
        """:meth:`observation_dicts` of the environments ``envs`` alone (in that
        order), one compiled call; the others are not observed, and give no
        identities."""
        active = np.zeros(len(self), dtype=np.bool_)
        active[list(envs)] = True
        if np.any(self.view_sizes[active] != VIEW_SIZE):
            raise ValueError(f"only agent_view_size={VIEW_SIZE} is supported")
        image, direction, object_ids, carried_id, missions = self._observe(active)
        return [
            {
                "image": image[n],
                "direction": direction[n],
                "mission": missions[n],
                "object_ids": object_ids[n],
                "carried_id": carried_id[n],
            }
            for n in envs
        ]

    def identity(self, n: int, obj: int) -> int:
        """The identity object id ``obj`` of environment ``n`` has been given this
        episode, 0 if it has not been seen (``FastObservationWrapper.identity_of``)."""
        return max(int(self.ident[n, obj]), 0)

    def object_id(self, n: int, identity: int) -> int:
        """The object id behind an identity of environment ``n``'s episode, 0 for none
        (``FastObservationWrapper.object_of``)."""
        if identity <= 0:
            return 0
        found = np.flatnonzero(self.ident[n, : self.object_counts[n]] == identity)
        return int(found[0]) if found.size else 0

    # ----------------------------------------------------------- interaction
    def snapshots(
        self,
        envs: np.ndarray | Sequence[int],
        targets: np.ndarray | Sequence[int],
        previous: np.ndarray | Sequence[InteractionState | None] | None = None,
    ) -> np.ndarray:
        """(Q, 16) int64: one row of ``compiled_obs.SNAPSHOT_FIELDS`` per pair of
        environment ``envs[q]`` and target object id ``targets[q]``, one compiled call.

        ``previous`` gives each pair's last snapshot (or its ``cell_pos`` as a (Q, 2)
        array, -1 for none), whose ``cell_pos`` is kept once the target has left the
        grid. :meth:`interaction_states` converts the rows losslessly.
        """
        envs = np.asarray(envs, dtype=np.int64)
        targets = np.asarray(targets, dtype=np.int32)
        count = len(envs)
        if envs.shape != (count,) or targets.shape != (count,):
            raise ValueError("envs and targets must be one-dimensional and of one length")
        problem = _pairs_problem(envs, targets, self.object_counts)
        if problem == 1:
            raise ValueError(f"environment index out of range among {envs.tolist()}")
        if problem == 2:
            # Id 0 is no object: from_env would take an empty cell for the target.
            raise ValueError(f"targets must be object ids of their environment: {targets}")
        if previous is None:
            cells = np.full((count, 2), -1, dtype=np.int64)
        elif isinstance(previous, np.ndarray):
            cells = np.asarray(previous, dtype=np.int64).reshape(count, 2)
        else:
            cells = compiled_obs.previous_cells(previous)
        out = np.empty((count, len(compiled_obs.SNAPSHOT_FIELDS)), dtype=np.int64)
        compiled_obs.snapshot(
            envs,
            targets,
            cells,
            self.cells,
            self.widths,
            self.heights,
            self.agent,
            self.carrying,
            self.obj_enc,
            self.contains,
            _DIRS,
            out,
        )
        return out

    def interaction_states(
        self,
        envs: np.ndarray | Sequence[int],
        targets: np.ndarray | Sequence[int],
        previous: Sequence[InteractionState | None] | None = None,
    ) -> list[InteractionState]:
        """``InteractionState.from_env(env, target, previous)`` for every pair of
        environment and target object id (see :meth:`snapshots`), from the arrays."""
        return self.states_of(self.snapshots(envs, targets, previous))

    #: The columns of a snapshot row, by name.
    SNAPSHOT_COLUMNS: dict[str, int] = {f: k for k, f in enumerate(compiled_obs.SNAPSHOT_FIELDS)}

    @staticmethod
    def states_of(rows: np.ndarray) -> list[InteractionState]:
        """Snapshot rows (:meth:`snapshots`) as :class:`InteractionState` objects."""
        return compiled_obs.interaction_states(
            np.asarray(rows).reshape(-1, len(compiled_obs.SNAPSHOT_FIELDS))
        )

    @staticmethod
    def judge_kind(skill: Any) -> int:
        """The compiled success test of ``skill`` (0: none, its own methods judge)."""
        return compiled_judge.kind_of(skill)

    @staticmethod
    def judge(
        kinds: np.ndarray | Sequence[int], before: np.ndarray, after: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """(succeeded, target gone) of each pair of snapshot rows under its skill's
        compiled test (:func:`~kix_cli.envs.compiled_judge.judge`)."""
        return compiled_judge.judge(np.asarray(kinds, dtype=np.int64), before, after)

    # ------------------------------------------------------------ read back
    def objects(self, n: int) -> list[Any]:
        """The minigrid objects of environment ``n`` as loaded, indexed by id."""
        return self._objects[n]

    def ids(self, n: int) -> np.ndarray:
        """(width, height) int32: the id of the object in each cell (0: empty)."""
        w = int(self.widths[n])
        hp = int(self.heights[n])
        h = hp - 2 * PAD
        padded = self.cells[n, : (w + 2 * PAD) * hp].reshape(w + 2 * PAD, hp)
        return padded[PAD : PAD + w, PAD : PAD + h].copy()

    def rng_state(self, n: int) -> dict[str, Any] | None:
        """The state minigrid's generator has after the draws made so far (Task 3's
        move is the only step rule that draws); None for environments without it."""
        rng = self._rngs[n]
        return None if rng is None else rng.bit_generator.state

    def state(self, n: int) -> dict[str, Any]:
        """Environment ``n`` in the form :func:`grid_state` reads from minigrid."""
        ids = self.ids(n)
        obj_enc, contains = self.obj_enc[n], self.contains[n]
        held = int(self.carrying[n])
        inner = contains[ids]
        return {
            "grid": np.where((ids == 0)[..., None], _EMPTY_CELL, obj_enc[ids]),
            "contents": np.where((inner == 0)[..., None], 0, obj_enc[inner]).astype(np.uint8),
            "agent": self.agent[n].copy(),
            "carrying": obj_enc[held].copy(),
            "carried_contents": obj_enc[contains[held]].copy(),
            "step_count": int(self.step_count[n]),
            "goal_moved": bool(self.moved[n]),
        }


_EMPTY_CELL = np.array([_EMPTY, 0, 0], dtype=np.uint8)


def grid_state(env: gym.Env) -> dict[str, Any]:
    """A minigrid environment's step state, read from its objects: the grid as
    ``Grid.encode()`` gives it, each box's contents (zeros where there are none), the
    agent's (x, y, direction), what it carries and what that contains (zeros for
    nothing), the step count and whether Task 3's goal has moved."""
    base = env.unwrapped
    grid = base.grid
    contents = np.zeros((grid.width, grid.height, 3), dtype=np.uint8)
    for y in range(grid.height):
        for x in range(grid.width):
            cell = grid.get(x, y)
            if isinstance(cell, Box) and cell.contains is not None:
                contents[x, y] = cell.contains.encode()
    carried = base.carrying
    inner = getattr(carried, "contains", None) if isinstance(carried, Box) else None
    x, y = base.agent_pos
    return {
        "grid": grid.encode(),
        "contents": contents,
        "agent": np.array([x, y, base.agent_dir], dtype=np.int64),
        "carrying": np.array(carried.encode() if carried else (0, 0, 0), dtype=np.uint8),
        "carried_contents": np.array(inner.encode() if inner else (0, 0, 0), dtype=np.uint8),
        "step_count": int(base.step_count),
        "goal_moved": getattr(base, "goal_move", None) is not None,
    }


__all__ = ["CompiledGrids", "Observations", "StepResult", "grid_state"]
