"""The four ObstructedMaze-Full tasks of the paper's Experiments section.

Task 0 is minigrid's ``ObstructedMaze_Full_V1`` unchanged. We use ``-v1`` because in
``-v0`` a blocking ball can be placed on top of a key box in about a quarter of the
layouts, which makes them unsolvable (minigrid PR #334).

Tasks 1-3 are the unseen test scenarios. Each subclasses the Task 0 class and first
generates the Task 0 layout with the same seed, then changes only what defines the
task, so seeding, the reward ``1 - 0.9 * step_count / max_steps`` and termination on
picking up the blue ball are minigrid's own.
"""

from __future__ import annotations

from typing import Any

from minigrid.core.roomgrid import Room
from minigrid.core.world_object import Box, Key
from minigrid.envs.obstructedmaze_v1 import ObstructedMaze_Full_V1

CENTRAL_ROOM = (1, 1)


def locate(env: ObstructedMaze_Full_V1, obj: object) -> tuple[int, int] | None:
    """Grid position of ``obj`` (by identity), or None if it is not on the grid."""
    for index, cell in enumerate(env.grid.grid):
        if cell is obj:
            return index % env.grid.width, index // env.grid.width
    return None


def interior_room(env: ObstructedMaze_Full_V1, pos: tuple[int, int]) -> Room | None:
    """The room whose interior (walls and doorways excluded) contains ``pos``."""
    x, y = int(pos[0]), int(pos[1])
    for row in env.room_grid:
        for room in row:
            left, top = room.top
            width, height = room.size
            if left < x < left + width - 1 and top < y < top + height - 1:
                return room
    return None


class ObstructedMazeTask0(ObstructedMaze_Full_V1):
    """Task 0: the training task, MiniGrid-ObstructedMaze-Full-v1."""

    task_id = 0


class HiddenGoalTask(ObstructedMazeTask0):
    """Task 1, no context in training: the blue ball is hidden inside a box.

    The box has the colour of the key boxes, so the agent knows the type, but it has
    never seen a ball inside one. Toggling the box reveals the ball in the same cell.
    """

    task_id = 1

    def _gen_grid(self, width: int, height: int) -> None:
        super()._gen_grid(width, height)
        pos = locate(self, self.obj)
        assert pos is not None, "the goal ball must be on the grid after generation"
        box = Box(self.box_color)
        box.contains = self.obj
        self.grid.set(*pos, box)
        box.cur_pos = pos
        room = self.room_from_pos(*pos)
        room.objs = [box if o is self.obj else o for o in room.objs]
        self.goal_box = box


class LockedCenterTask(ObstructedMazeTask0):
    """Task 2, different context: the central room's doors are locked.

    Their keys lie directly on the floor of the central room (never in boxes), placed
    like every other object (not next to the agent's start).
    """

    task_id = 2

    def _gen_grid(self, width: int, height: int) -> None:
        super()._gen_grid(width, height)
        center = self.get_room(*CENTRAL_ROOM)
        self.central_keys = []
        for door in center.doors:
            if door is None:
                continue
            door.is_locked = True
            door.is_open = False
            key, _ = self.place_in_room(*CENTRAL_ROOM, Key(door.color))
            self.central_keys.append(key)


class MovingGoalTask(ObstructedMazeTask0):
    """Task 3, dynamic change: the goal moves once.

    The first time the agent steps into the room holding the blue ball (its interior
    or one of its doorways), the ball moves to a random free cell of a neighbouring
    room (one joined to it by a door). It never moves again in that episode. The step
    on which it moves reports ``info["goal_moved"] = True`` and its observation
    already shows the new layout.
    """

    task_id = 3

    def _gen_grid(self, width: int, height: int) -> None:
        super()._gen_grid(width, height)
        pos = locate(self, self.obj)
        assert pos is not None
        self.goal_room = interior_room(self, pos)
        # (step, from_pos, to_pos) of the single move, once it has happened.
        self.goal_move: tuple[int, tuple[int, int], tuple[int, int]] | None = None

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = super().step(action)
        info["goal_moved"] = False
        if self.goal_move is None and not terminated and self.in_goal_room(self.agent_pos):
            self._move_goal()
            info["goal_moved"] = True
            obs = self.gen_obs()
        return obs, reward, terminated, truncated, info

    def in_goal_room(self, pos: tuple[int, int]) -> bool:
        """Whether ``pos`` is inside the goal's room or in one of its doorways.

        Doorways count: otherwise the ball could be picked up from the threshold
        before the agent had "entered" and the goal would never move.
        """
        x, y = int(pos[0]), int(pos[1])
        room = self.goal_room
        doorways = [p for p, d in zip(room.door_pos, room.doors) if d is not None]
        return interior_room(self, (x, y)) is room or (x, y) in doorways

    def _move_goal(self) -> None:
        old = locate(self, self.obj)
        assert old is not None, "the goal is on the floor until the agent first enters its room"
        neighbours = [
            room
            for room, door in zip(self.goal_room.neighbors, self.goal_room.doors)
            if room is not None and door is not None
        ]
        target_room = self._rand_elem(neighbours)
        self.grid.set(*old, None)
        new = self.place_obj(self.obj, target_room.top, target_room.size, max_tries=1000)
        self.goal_room.objs.remove(self.obj)
        target_room.objs.append(self.obj)
        self.goal_move = (self.step_count, old, (int(new[0]), int(new[1])))
