"""A torch-free snapshot of what a skill's success and failure tests look at.

:meth:`InteractionState.from_env` reads a MiniGrid env (or any wrapper around one)
with privileged access to the grid: the predicates judge what really happened, they
are not part of what the agent observes. The target is a MiniGrid ``WorldObj`` and is
found by identity, so two keys of the same colour are never confused.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

# The object types a skill may apply to: kix's node types without the agent.
OBJECT_TYPES: tuple[str, ...] = ("door", "key", "ball", "box")
# Door states as the knowledge level names them; every other object is "none".
OBJECT_STATES: tuple[str, ...] = ("none", "open", "closed", "locked")

# MiniGrid's agent_dir 0..3 = east, south, west, north.
_DIR_TO_VEC: tuple[tuple[int, int], ...] = ((1, 0), (0, 1), (-1, 0), (0, -1))


@dataclass(frozen=True)
class ObjectInfo:
    """What an object looks like: type, colour, state, and (for a box) its content."""

    type: str
    color: str
    state: str = "none"
    contains: ObjectInfo | None = None

    @classmethod
    def of(cls, obj: Any) -> ObjectInfo | None:
        """Describe a MiniGrid ``WorldObj`` (``None`` stays ``None``).

        Descriptions are immutable and few (type, colour, state, content), so equal
        ones are one shared instance: a skill's predicates read several per step."""
        if obj is None:
            return None
        kind = obj.type
        state = "none"
        if kind == "door":
            state = "open" if obj.is_open else ("locked" if obj.is_locked else "closed")
        contains = cls.of(getattr(obj, "contains", None)) if kind == "box" else None
        key = (cls, kind, obj.color, state, contains)
        info = _DESCRIPTIONS.get(key)
        if info is None:
            if len(_DESCRIPTIONS) >= _MAX_DESCRIPTIONS:
                _DESCRIPTIONS.clear()
            info = _DESCRIPTIONS[key] = cls(
                type=kind, color=obj.color, state=state, contains=contains
            )
        return info


_DESCRIPTIONS: dict[tuple[Any, ...], ObjectInfo] = {}
_MAX_DESCRIPTIONS = 4096  # far more than MiniGrid's types x colours x states


@dataclass(frozen=True)
class InteractionState:
    """One moment of an interaction with one target object.

    ``target_pos`` is where the target lies in the grid, ``None`` once it has left the
    grid (picked up, or a box replaced by its content). ``cell`` describes what lies
    at ``cell_pos``: the target's position, or its last known position once it has
    left the grid (taken from ``previous``), so "the box is gone and its content lies
    there" can be tested.
    """

    agent_pos: tuple[int, int]
    agent_dir: int
    front_pos: tuple[int, int]
    front: ObjectInfo | None
    carrying: ObjectInfo | None
    target: ObjectInfo
    target_pos: tuple[int, int] | None
    target_carried: bool
    target_in_front: bool
    cell_pos: tuple[int, int] | None
    cell: ObjectInfo | None
    #: The cell in front of the agent touches a door (one of its four neighbours is a
    #: door), so an object put there could block the way through that door.
    front_next_to_door: bool = False

    @property
    def target_present(self) -> bool:
        """The target lies somewhere in the grid."""
        return self.target_pos is not None

    @property
    def target_gone(self) -> bool:
        """The target is neither in the grid nor in the agent's hands."""
        return not self.target_present and not self.target_carried

    @classmethod
    def from_env(
        cls, env: Any, target: Any, previous: InteractionState | None = None
    ) -> InteractionState:
        """Snapshot ``env`` (a MiniGrid env or a wrapper) around the ``target`` object."""
        base = getattr(env, "unwrapped", env)
        grid = base.grid
        # The grid's cells read directly (row-major, as Grid.get reads them): a
        # skill's predicates take this snapshot once or twice per step.
        cells, width, height = grid.grid, grid.width, grid.height
        ax, ay = (int(v) for v in base.agent_pos)
        direction = int(base.agent_dir)
        dx, dy = _DIR_TO_VEC[direction]
        fx, fy = ax + dx, ay + dy
        front_obj = cells[fy * width + fx] if 0 <= fx < width and 0 <= fy < height else None

        target_pos = None
        # MiniGrid keeps an object's cur_pos up to date; trust it when the grid agrees,
        # else scan (an object someone moved by hand).
        known = getattr(target, "cur_pos", None)
        if known is not None:
            kx, ky = int(known[0]), int(known[1])
            if 0 <= kx < width and 0 <= ky < height and cells[ky * width + kx] is target:
                target_pos = (kx, ky)
        for index, obj in enumerate(cells if target_pos is None else ()):
            if obj is target:  # identity, not equality: same-looking objects differ
                target_pos = (index % width, index // width)
                break
        cell_pos = target_pos if target_pos is not None else (previous and previous.cell_pos)
        cell = (
            ObjectInfo.of(cells[cell_pos[1] * width + cell_pos[0]])
            if cell_pos is not None
            else None
        )
        next_to_door = False
        for ddx, ddy in _DIR_TO_VEC:
            nx, ny = fx + ddx, fy + ddy
            if 0 <= nx < width and 0 <= ny < height:
                neighbour = cells[ny * width + nx]
                if neighbour is not None and neighbour.type == "door":
                    next_to_door = True
                    break

        return cls(
            agent_pos=(ax, ay),
            agent_dir=direction,
            front_pos=(fx, fy),
            front=ObjectInfo.of(front_obj),
            carrying=ObjectInfo.of(base.carrying),
            target=ObjectInfo.of(target),
            target_pos=target_pos,
            target_carried=base.carrying is target and target is not None,
            target_in_front=front_obj is target and target is not None,
            cell_pos=cell_pos,
            cell=cell,
            front_next_to_door=next_to_door,
        )
