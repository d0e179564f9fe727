"""Small procedurally generated MiniGrid scenes on which each skill is pretrained.

:class:`SkillScene` builds a scene in the style of ObstructedMaze (rooms of size 6,
4x4 interiors, doors between rooms, a few distractor objects) around one target
object chosen for one skill, and places the agent where an interaction of that skill
starts:

* ``kix-r`` (every skill but ``reach``): next to the target and facing it, which is
  where KIX-R's ``reach`` leaves the agent; ``drop`` starts anywhere instead.
* ``kix-a`` and ``reach``: anywhere in the target's room or in a neighbouring room
  behind an open door, but always with the target in the first observation, since the
  meta level only ever proposes visible objects.

The scene is generated entirely in ``_gen_grid`` (plus the carried object, which
MiniGrid's ``reset`` clears after ``_gen_grid`` and is therefore restored in
:meth:`SkillScene.reset`), so a :class:`~kix_cli.envs.fast_view.FastObservationWrapper`
around it sees the final scene. :class:`SkillSceneEnv` turns a scene into a gymnasium
env whose reward is the paper's interaction reward, judged by the skill's own
``succeeded``/``failed`` predicates.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from kix_registry import OBJECT_TYPES, VARIANTS, InteractionState, Skill, encode_observation
from kix_registry.policy import OBS_CHANNELS
from minigrid.core.constants import COLOR_NAMES, DIR_TO_VEC
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.roomgrid import Room, RoomGrid
from minigrid.core.world_object import Ball, Box, Door, Key, Wall, WorldObj

from kix_cli.envs.compiled_view import cells_reaching, sees_cell
from kix_cli.envs.fast_view import FastObservationWrapper

#: Skills with a dedicated scene builder; any other name gets a generic scene.
SCENE_SKILLS: tuple[str, ...] = ("reach", "open", "open-with-key", "reveal", "pickup", "drop")

ROOM_SIZE = 6  # as in ObstructedMaze: 4x4 room interiors
VIEW_SIZE = 7
N_ACTIONS = 7  # MiniGrid's actions, "done" included
_MAX_ATTEMPTS = 200
_DOOR_STATES = ("open", "closed", "locked")
_DIRECTIONS = np.asarray(DIR_TO_VEC, dtype=np.int64)  # (4, 2), as minigrid numbers them
_STEPS = tuple((int(dx), int(dy)) for dx, dy in DIR_TO_VEC)  # the same, as Python ints


class _Retry(Exception):
    """This attempt at a scene cannot satisfy the skill's needs; generate another."""


def _passable(cell: WorldObj | None) -> bool:
    return cell is None or (cell.type == "door" and cell.is_open)


#: The one wall object every wall cell of a scene holds. A wall has no state that
#: changes (minigrid sets positions only on the objects it places, and never on
#: walls), no identity is given to walls, and creating a hundred of them per scene
#: was a fifth of its generation.
_WALL = Wall()
_ROOM_WALLS: dict[tuple[int, int, int, int, int], list[WorldObj | None]] = {}


def _room_walls(
    width: int, height: int, room_size: int, rows: int, cols: int
) -> list[WorldObj | None]:
    """The cells of RoomGrid's walled rooms (minigrid's ``wall_rect`` per room), with
    :data:`_WALL` in every wall cell, worked out once per layout."""
    key = (width, height, room_size, rows, cols)
    if key not in _ROOM_WALLS:
        grid = Grid(width, height)
        for j in range(rows):
            for i in range(cols):
                grid.wall_rect(i * (room_size - 1), j * (room_size - 1), room_size, room_size)
        _ROOM_WALLS[key] = [None if cell is None else _WALL for cell in grid.grid]
    return _ROOM_WALLS[key]


def _make_object(kind: str, color: str) -> WorldObj:
    return {"key": Key, "ball": Ball, "box": Box}[kind](color)


class SkillScene(RoomGrid):
    """A 1x2, 2x1, L-shaped or 2x2 set of rooms around one target for ``skill_name``.

    The room grid is always 2x2 (so the grid size never changes); rooms not in the
    layout are filled with walls. ``self.target`` is the target ``WorldObj``. For a
    skill without a dedicated builder (not in :data:`SCENE_SKILLS`) the target is a
    random object whose type is in ``applies_to`` (default: every object type), with
    the agent placed as for other skills of its variant (or, with ``carried_target``,
    for a skill that acts on the carried object, carried as for ``drop``), so a
    third-party skill can at least be pretrained on something sensible.
    """

    def __init__(
        self,
        skill_name: str,
        variant: str = "kix-r",
        max_steps: int = 256,
        applies_to: Sequence[str] | None = None,
        carried_target: bool = False,
        **kwargs: Any,
    ) -> None:
        if variant not in VARIANTS:
            raise ValueError(f"unknown agent variant {variant!r} (known: {', '.join(VARIANTS)})")
        types = tuple(applies_to) if applies_to else OBJECT_TYPES
        unknown = sorted(set(types) - set(OBJECT_TYPES))
        if unknown:
            raise ValueError(f"applies_to has unknown object types {unknown}")
        self.skill_name = skill_name
        self.variant = variant
        self.applies_to = types
        self.carried_target = carried_target
        self.target: WorldObj | None = None
        self._carry: WorldObj | None = None
        mission_space = MissionSpace(
            mission_func=lambda color, kind: f"{skill_name} the {color} {kind}",
            ordered_placeholders=[list(COLOR_NAMES), list(OBJECT_TYPES)],
        )
        super().__init__(
            room_size=ROOM_SIZE,
            num_rows=2,
            num_cols=2,
            max_steps=max_steps,
            mission_space=mission_space,
            **kwargs,
        )

    # ------------------------------------------------------------------ gym API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        """MiniGrid's reset, then the carried object it clears after ``_gen_grid``."""
        obs, info = super().reset(seed=seed, options=options)
        if self._carry is not None:
            self.carrying = self._carry
            self.carrying.cur_pos = np.array([-1, -1])  # as MiniGrid's pickup does
            obs = self.gen_obs()
        return obs, info

    def step(self, action: int) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        """MiniGrid's step without its reward or termination; only ``max_steps`` ends it."""
        obs, _, _, truncated, info = super().step(action)
        return obs, 0.0, False, truncated, info

    # -------------------------------------------------------------- generation
    def _gen_grid(self, width: int, height: int) -> None:
        for _ in range(_MAX_ATTEMPTS):
            try:
                self._attempt(width, height)
                return
            except _Retry:
                continue
        raise RuntimeError(f"could not generate a {self.skill_name!r} scene")

    def _attempt(self, width: int, height: int) -> None:
        self._room_grid(width, height)
        self.agent_pos = np.array((-1, -1))  # nothing is rejected for the agent yet
        self.agent_dir = 0
        self.carrying = None
        self._carry = None
        self.target = None
        self._fronts: list[tuple[int, int]] | None = None
        self._build_layout()
        self._add_distractors()
        builders = {
            "reach": self._build_reach,
            "open": self._build_open,
            "open-with-key": self._build_open_with_key,
            "reveal": self._build_reveal,
            "pickup": self._build_pickup,
            "drop": self._build_drop,
        }
        builders.get(self.skill_name, self._build_generic)()
        target = self._carry if self.target is None else self.target
        assert target is not None
        self.target = target
        self.mission = f"{self.skill_name} the {target.color} {target.type}"

    def _room_grid(self, width: int, height: int) -> None:
        """``RoomGrid._gen_grid``: the same rooms, walls and door positions from the
        same draws, with the walls copied from :func:`_room_walls`."""
        self.grid = Grid(width, height)
        self.grid.grid = list(
            _room_walls(width, height, self.room_size, self.num_rows, self.num_cols)
        )
        step = self.room_size - 1
        self.room_grid = [
            [
                Room((i * step, j * step), (self.room_size, self.room_size))
                for i in range(self.num_cols)
            ]
            for j in range(self.num_rows)
        ]
        for j in range(self.num_rows):
            for i in range(self.num_cols):
                room = self.room_grid[j][i]
                x_l, y_l = room.top[0] + 1, room.top[1] + 1
                x_m, y_m = room.top[0] + room.size[0] - 1, room.top[1] + room.size[1] - 1
                # Door positions, in minigrid's order: right, down, left, up.
                if i < self.num_cols - 1:
                    room.neighbors[0] = self.room_grid[j][i + 1]
                    room.door_pos[0] = (x_m, self._rand_int(y_l, y_m))
                if j < self.num_rows - 1:
                    room.neighbors[1] = self.room_grid[j + 1][i]
                    room.door_pos[1] = (self._rand_int(x_l, x_m), y_m)
                if i > 0:
                    room.neighbors[2] = self.room_grid[j][i - 1]
                    room.door_pos[2] = room.neighbors[2].door_pos[0]
                if j > 0:
                    room.neighbors[3] = self.room_grid[j - 1][i]
                    room.door_pos[3] = room.neighbors[3].door_pos[1]

    def _build_layout(self) -> None:
        """Pick the rooms in play, wall off the others, and put doors between them."""
        shape = self._rand_elem(["row", "column", "corner", "full"])
        if shape == "row":
            j = int(self._rand_int(0, 2))
            active = [(0, j), (1, j)]
        elif shape == "column":
            i = int(self._rand_int(0, 2))
            active = [(i, 0), (i, 1)]
        else:
            active = [(0, 0), (1, 0), (0, 1), (1, 1)]
            if shape == "corner":
                active.pop(self._rand_int(0, 4))
        self.active = active
        for i, j in {(0, 0), (1, 0), (0, 1), (1, 1)} - set(active):
            room = self.get_room(i, j)
            for x in range(room.top[0] + 1, room.top[0] + ROOM_SIZE - 1):
                for y in range(room.top[1] + 1, room.top[1] + ROOM_SIZE - 1):
                    self.grid.set(x, y, _WALL)
        links = [
            (i, j, index)
            for i, j in active
            for index, (di, dj) in ((0, (1, 0)), (1, (0, 1)))
            if (i + di, j + dj) in active
        ]
        if len(links) == 4 and self._rand_bool():
            links.pop(self._rand_int(0, 4))  # a ring of four becomes a chain
        self.doors: list[Door] = []
        for i, j, index in links:
            state = self._rand_elem(_DOOR_STATES)
            door, _ = self.add_door(i, j, index, self._rand_color(), locked=state == "locked")
            door.is_open = state == "open"
            self.doors.append(door)

    def _add_distractors(self) -> None:
        for _ in range(self._rand_int(0, 4)):
            kind = self._rand_elem(["key", "ball", "box"])
            obj = _make_object(kind, self._rand_color())
            if kind == "box" and self._rand_bool():
                obj.contains = Key(self._rand_color())
            self._place(obj)

    def _place(self, obj: WorldObj, room: tuple[int, int] | None = None) -> tuple[int, int]:
        """Put ``obj`` in a room, off the cells in front of doorways (which would block
        them) except, for a quarter of the calls, deliberately in front of one, as
        ObstructedMaze's blocking balls are.
        """
        i, j = self._rand_elem(self.active) if room is None else room
        r = self.get_room(i, j)
        door_fronts = self._door_fronts()
        fronts = [p for p in door_fronts if r.pos_inside(*p) and self.grid.get(*p) is None]
        if fronts and self._rand_int(0, 4) == 0:
            pos = self._rand_elem(fronts)
            self.put_obj(obj, *pos)
            return pos
        all_fronts = set(door_fronts)
        try:
            pos = self.place_obj(
                obj, r.top, r.size, reject_fn=lambda _, p: tuple(p) in all_fronts, max_tries=200
            )
        except RecursionError:
            raise _Retry from None
        return int(pos[0]), int(pos[1])

    def _door_fronts(self) -> list[tuple[int, int]]:
        """The cells on either side of every door (the doors stay where the layout put
        them, so an attempt works them out once)."""
        if self._fronts is None:
            self._fronts = []
            for door in self.doors:
                x, y = door.cur_pos
                for dx, dy in DIR_TO_VEC:
                    p = (int(x + dx), int(y + dy))
                    if self._in_interior(p):
                        self._fronts.append(p)
        return list(self._fronts)

    def _in_interior(self, pos: tuple[int, int]) -> bool:
        for i, j in self.active:
            left, top = self.get_room(i, j).top
            if left < pos[0] < left + ROOM_SIZE - 1 and top < pos[1] < top + ROOM_SIZE - 1:
                return True
        return False

    # ----------------------------------------------------------- skill builders
    def _build_reach(self) -> None:
        self._place(_make_object(self._rand_elem(["key", "ball", "box"]), self._rand_color()))
        candidates = self.doors + [self.grid.get(*p) for p in self._object_cells()]
        self.target = self._rand_elem(candidates)
        self._place_agent_in_view(allow_in_front=False)

    def _build_open(self) -> None:
        door = self._rand_elem(self.doors)
        door.is_open = door.is_locked = False
        self.target = door
        self._place_agent_for_interaction()

    def _build_open_with_key(self) -> None:
        door = self._rand_elem(self.doors)
        door.is_open, door.is_locked = False, True
        self.target = door
        self._carry = Key(door.color)
        self._place_agent_for_interaction()

    def _build_reveal(self) -> None:
        box = Box(self._rand_color())
        content = self._rand_elem(["key", "ball", "none"])
        box.contains = None if content == "none" else _make_object(content, self._rand_color())
        self._place(box)
        self.target = box
        self._place_agent_for_interaction()

    def _build_pickup(self) -> None:
        obj = _make_object(self._rand_elem(["key", "ball", "box"]), self._rand_color())
        if obj.type == "box" and self._rand_bool():
            obj.contains = Key(self._rand_color())
        self._place(obj)
        self.target = obj
        self._place_agent_for_interaction()

    def _build_drop(self, kind: str | None = None) -> None:
        """Carry a key or ball (sometimes a box); stand in an open doorway, two cells
        before a doorway facing it, or anywhere with an empty cell beside, facing it or
        (half the time) facing something it cannot drop onto.
        """
        if kind is None:
            kind = self._rand_elem(["key", "ball", "key", "ball", "box"])
        self._carry = _make_object(kind, self._rand_color())
        self.target = None
        cells = [p for p in self._free_cells(self.active) if self._empty_neighbours(p)]
        if not cells:
            raise _Retry
        # A quarter of the time the agent stands in an open doorway, where a door is
        # opened and a key is dropped in ObstructedMaze: every cell it faces there
        # touches the door, so it has to step into a room before it can drop.
        if self.doors and self._rand_int(0, 4) == 0:
            door = self._rand_elem(self.doors)
            door.is_open, door.is_locked = True, False
            self.agent_pos = np.array(door.cur_pos)
            self.agent_dir = self._rand_int(0, 4)
            return
        # Half the time the agent stands where ObstructedMaze's blocking balls are
        # picked up: two cells before a doorway, facing it, so dropping at once would
        # block the door again (drop succeeds only away from doorways).
        before_door = [p for p in cells if self._faces_doorway(p) is not None]
        if before_door and self._rand_bool():
            pos = self._rand_elem(before_door)
            self.agent_pos = np.array(pos)
            self.agent_dir = self._faces_doorway(pos)
            return
        pos = self._rand_elem(cells)
        empty = self._empty_neighbours(pos)
        blocked = [d for d in range(4) if d not in empty]
        dirs = blocked if blocked and self._rand_bool() else empty
        self.agent_pos = np.array(pos)
        self.agent_dir = self._rand_elem(dirs)

    def _build_generic(self) -> None:
        kinds = [k for k in self.applies_to if k != "door" or not self.carried_target]
        kind = self._rand_elem(kinds or ["key"])
        if self.carried_target:
            self._build_drop(kind)
            return
        if kind == "door":
            self.target = self._rand_elem(self.doors)
        else:
            obj = _make_object(kind, self._rand_color())
            if kind == "box" and self._rand_bool():
                obj.contains = Key(self._rand_color())
            self._place(obj)
            self.target = obj
        self._place_agent_for_interaction()

    # ---------------------------------------------------------- agent placement
    def _place_agent_for_interaction(self) -> None:
        if self.variant == "kix-r":
            self._place_agent_facing_target()
        else:
            self._place_agent_in_view(allow_in_front=True)

    def _place_agent_facing_target(self) -> None:
        """Next to the target, facing it: where KIX-R's reach leaves the agent."""
        tx, ty = self._target_pos()
        poses = []
        for d, (dx, dy) in enumerate(DIR_TO_VEC):
            pos = (int(tx - dx), int(ty - dy))
            if self._in_grid(pos) and _passable(self.grid.get(*pos)):
                poses.append((pos, d))
        if not poses:
            raise _Retry
        pos, d = self._rand_elem(poses)
        self.agent_pos = np.array(pos)
        self.agent_dir = d

    def _place_agent_in_view(self, allow_in_front: bool) -> None:
        """Anywhere in the target's room(s), or in a neighbouring room behind an open
        door (a third of the time, when there is one, with that door opened), from
        where the target is visible and can be walked to.
        """
        target_pos = self._target_pos()
        rooms = self._rooms_of(target_pos)
        neighbours = []
        for door in self.doors:
            if door is self.target:
                continue
            sides = self._rooms_of(tuple(door.cur_pos))
            beyond = [r for r in sides if r not in rooms]
            if beyond and len(beyond) < len(sides):
                neighbours.append((door, beyond))
        if neighbours and self._rand_int(0, 3) == 0:
            door, beyond = self._rand_elem(neighbours)
            door.is_open, door.is_locked = True, False
            rooms = beyond
        else:
            rooms = rooms + [
                r for door, beyond in neighbours if door.is_open for r in beyond if r not in rooms
            ]
        passable, opaque = self._grid_masks()
        reachable = cells_reaching(passable, target_pos)
        cells = [pos for pos in self._free_cells(rooms) if reachable[pos]]
        # Every pose's view in one compiled call (a Python view per pose was a fifth
        # of reach's pretraining time).
        views = np.array([(*pos, d) for pos in cells for d in range(4)], np.int64).reshape(-1, 3)
        fits = sees_cell(opaque, views, target_pos)
        if not allow_in_front:
            ahead = views[:, :2] + _DIRECTIONS[views[:, 2]]
            fits &= (ahead != np.array(target_pos)).any(axis=1)
        poses = [(cells[k // 4], k % 4) for k in np.flatnonzero(fits).tolist()]
        if not poses:
            raise _Retry
        pos, d = self._rand_elem(poses)
        self.agent_pos = np.array(pos)
        self.agent_dir = d

    # ------------------------------------------------------------------ helpers
    def _target_pos(self) -> tuple[int, int]:
        assert self.target is not None and self.target.cur_pos is not None
        x, y = self.target.cur_pos
        return int(x), int(y)

    def _in_grid(self, pos: tuple[int, int]) -> bool:
        return 0 <= pos[0] < self.grid.width and 0 <= pos[1] < self.grid.height

    @staticmethod
    def _front(pos: tuple[int, int], d: int) -> tuple[int, int]:
        dx, dy = _STEPS[d]  # Python ints: numpy's scalars made drop's scenes slow
        return int(pos[0] + dx), int(pos[1] + dy)

    def _rooms_of(self, pos: tuple[int, int]) -> list[tuple[int, int]]:
        """Active rooms whose interior contains ``pos``, or that a door at ``pos`` joins."""
        found = []
        for i, j in self.active:
            room: Room = self.get_room(i, j)
            left, top = room.top
            inside = left <= pos[0] < left + ROOM_SIZE and top <= pos[1] < top + ROOM_SIZE
            if inside and (self._in_interior(pos) or self.grid.get(*pos) is not None):
                found.append((i, j))
        return found

    def _interior_cells(self, rooms: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
        cells = []
        for i, j in rooms:
            left, top = self.get_room(i, j).top
            for y in range(top + 1, top + ROOM_SIZE - 1):
                for x in range(left + 1, left + ROOM_SIZE - 1):
                    cells.append((x, y))
        return cells

    def _free_cells(self, rooms: Sequence[tuple[int, int]]) -> list[tuple[int, int]]:
        return [p for p in self._interior_cells(rooms) if self.grid.get(*p) is None]

    def _object_cells(self) -> list[tuple[int, int]]:
        return [
            p
            for p in self._interior_cells(self.active)
            if (cell := self.grid.get(*p)) is not None and cell.type in ("key", "ball", "box")
        ]

    def _faces_doorway(self, pos: tuple[int, int]) -> int | None:
        """A direction in which the cell ahead is empty and the one after it a door."""
        for d in range(4):
            ahead = self._front(pos, d)
            beyond = self._front(ahead, d)
            if not (self._in_grid(ahead) and self._in_grid(beyond)):
                continue
            cell = self.grid.get(*beyond)
            if self.grid.get(*ahead) is None and cell is not None and cell.type == "door":
                return d
        return None

    def _empty_neighbours(self, pos: tuple[int, int]) -> list[int]:
        """Directions whose front cell could take a dropped object."""
        return [
            d
            for d in range(4)
            if self._in_grid(front := self._front(pos, d)) and self.grid.get(*front) is None
        ]

    def _grid_masks(self) -> tuple[np.ndarray, np.ndarray]:
        """(width, height) bool each, read from the grid's cells: the cells the agent
        can stand on (empty, or an open door) and those that block sight (walls,
        closed doors: what see_behind() says)."""
        w, h = self.grid.width, self.grid.height
        cells = np.empty(w * h, dtype=object)  # row by row: cell (x, y) at y * w + x
        cells[:] = self.grid.grid
        # Most cells are empty or the shared wall (objects compare by identity); the
        # few others are asked one by one.
        passable = np.equal(cells, None)
        opaque = np.equal(cells, _WALL)
        for k in np.flatnonzero(~(passable | opaque)).tolist():
            cell = cells[k]
            passable[k] = _passable(cell)
            opaque[k] = not cell.see_behind()
        return (
            np.ascontiguousarray(passable.reshape(h, w).T),
            np.ascontiguousarray(opaque.reshape(h, w).T),
        )

    def _opaque_grid(self) -> np.ndarray:
        """(width, height) bool: cells that block sight (walls and closed doors)."""
        return self._grid_masks()[1]


class SkillSceneEnv(gym.Env):
    """One skill's pretraining env: 4-channel observations, the interaction reward.

    Each episode is one attempt: ``before`` is the state at reset, and the attempt ends
    when ``skill.succeeded`` (reward 1, terminated) or ``skill.failed`` with the
    variant's budget (reward 0; terminated if the target is gone, truncated if the
    budget ran out). ``shaped=True`` is optional shaping, off by default: a success
    then earns ``1 - 0.9 * steps / budget``, as MiniGrid's own rewards do.
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        skill: Skill,
        variant: str = "kix-r",
        shaped: bool = False,
        seed: int | None = None,
    ) -> None:
        if variant not in skill.variants:
            raise ValueError(f"skill {skill.name!r} does not serve variant {variant!r}")
        self.skill = skill
        self.variant = variant
        self.shaped = shaped
        self.budget = skill.budget(variant)
        self.scene = SkillScene(
            skill.name,
            variant,
            applies_to=skill.applies_to,
            carried_target=getattr(skill, "carried", "no") == "only",
        )
        self.wrapper = FastObservationWrapper(self.scene)
        self.observation_space = gym.spaces.Box(
            0, 255, (len(OBS_CHANNELS), VIEW_SIZE, VIEW_SIZE), np.float32
        )
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        self._seed = seed
        self.before: InteractionState | None = None
        self.steps = 0

    @property
    def target(self) -> WorldObj:
        """The current attempt's target object."""
        assert self.scene.target is not None
        return self.scene.target

    def _encode(self, obs: dict[str, Any]) -> np.ndarray:
        return encode_observation(
            obs["image"], obs["object_ids"], self.wrapper.identity_of(self.target)
        )

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None  # the constructor's seed, used once
        super().reset(seed=seed)
        obs, _ = self.wrapper.reset(seed=seed, options=options)
        self.before = InteractionState.from_env(self.scene, self.target)
        self.steps = 0
        return self._encode(obs), {}

    def reset_unobserved(self, *, seed: int | None = None) -> None:
        """The next attempt's scene, generated as :meth:`reset` generates it but not
        observed: for an engine that observes and judges it itself
        (:class:`~kix_cli.envs.compiled_flat.SceneGrids`). :meth:`step` needs a
        :meth:`reset` first."""
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None
        super().reset(seed=seed)
        self.wrapper.reset_unobserved(seed=seed)
        self.before = None
        self.steps = 0

    def success_reward(self, steps: int) -> float:
        """The reward of an attempt that succeeds at its ``steps``-th step."""
        return 1.0 - 0.9 * steps / self.budget if self.shaped else 1.0

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self.before is None:
            raise RuntimeError("call reset() before step()")
        obs, _, _, env_truncated, _ = self.wrapper.step(int(action))
        self.steps += 1
        target, before = self.target, self.before
        after = InteractionState.from_env(self.scene, target, previous=before)
        reward, terminated, truncated = 0.0, False, False
        if self.skill.succeeded(before, after, target):
            reward = self.success_reward(self.steps)
            terminated = True
        elif self.skill.failed(before, after, target, self.steps, self.budget):
            terminated = after.target_gone
            truncated = not terminated
        truncated = truncated or (env_truncated and not terminated)
        info: dict[str, Any] = {}
        if terminated or truncated:
            info = {"success": reward > 0.0, "steps": self.steps}
        return self._encode(obs), reward, terminated, truncated, info


__all__ = ["SCENE_SKILLS", "SkillScene", "SkillSceneEnv"]
