"""Object memory (beyond the paper): objects seen earlier in the episode stay nodes.

The agent's view shows only what is in front of it. A key found in one room is of
use at a door two rooms away, out of sight. With object memory the knowledge graphs
keep every object the agent saw and no longer sees as a *remembered* node: its last
known type, colour and state (read off the agent's own map,
:class:`~kix_cli.knowledge.egomap.EgoMap`, at the cell where it was last seen), a
``remembered`` flag among its features, and no relation to the agent (it is not
visible, adjacent or carried). The meta-policy may then choose to go to one: the
only interaction offered on a remembered object is ``explore``, a walk over the
agent's map that ends facing the object's cell (see
:mod:`kix_cli.execution.runner`), after which the object is in view and the
meta level decides again.

This is what the directed walk writes by hand ("carry the key to its door") left
for the meta-policy to learn: which remembered object is worth walking to, given
what it sees and carries. Memory and identity come only from what the agent
observed: the view, its per-episode identities and the agent's own moves.

A memory is forgotten when its object is carried, or when the cell it was seen at
is in view again without it (a ball moved, a key picked up and dropped elsewhere is
remembered where it was last seen). Only the :data:`MEMORY_SIZE` objects seen most
recently become nodes: every candidate of a decision is a copy of the whole graph, so
a maze's thirty-odd objects as nodes made each decision's scoring (and the meta
update, 80% of a run's time with them) thirty times dearer.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from kix_cli.knowledge.egomap import EgoMap
from kix_cli.knowledge.graphs import (
    COLORS,
    NODE_TYPES,
    STATES,
    TYPE_FEATURES,
    InstanceGraph,
    TypeGraph,
)
from kix_cli.knowledge.view import AGENT_VIEW_POS

_OBJECT_OF_MINIGRID = {}  # minigrid object index -> NODE_TYPES index, filled below
_STATE_OF_MINIGRID = {0: STATES.index("open"), 1: STATES.index("closed"), 2: STATES.index("locked")}


def _fill_tables() -> None:
    from minigrid.core.constants import OBJECT_TO_IDX

    for kind in NODE_TYPES[1:]:
        _OBJECT_OF_MINIGRID[OBJECT_TO_IDX[kind]] = NODE_TYPES.index(kind)


_fill_tables()
_DOOR = NODE_TYPES.index("door")

#: The most remembered objects that are nodes at once: the ones seen last.
MEMORY_SIZE = 6


class ObjectMemory:
    """Where each object the agent saw this episode was last seen, on its own map."""

    def __init__(self, size: int = MEMORY_SIZE) -> None:
        self.size = size
        self.cells: dict[int, tuple[int, int]] = {}
        self.seen_at: dict[int, int] = {}  # observation count when last in view
        self.clock = 0

    def reset(self) -> None:
        self.cells.clear()
        self.seen_at.clear()
        self.clock = 0

    def observe(self, ego: EgoMap, object_ids: np.ndarray) -> None:
        """Record the map cell of every object in view (``object_ids`` is the view's
        per-cell identity, 0 for none; the agent's own cell shows what it carries)."""
        self.clock += 1
        columns, rows = np.nonzero(object_ids)
        for i, j in zip(columns.tolist(), rows.tolist()):
            if (i, j) == AGENT_VIEW_POS:
                continue
            right, forward = i - AGENT_VIEW_POS[0], AGENT_VIEW_POS[1] - j
            identity = int(object_ids[i, j])
            self.cells[identity] = ego.to_map(right, forward)
            self.seen_at[identity] = self.clock

    def remembered(
        self, ego: EgoMap, visible: np.ndarray, carried: int | None
    ) -> list[tuple[int, tuple[int, int], tuple[int, int, int]]]:
        """(identity, map cell, (type, colour, state) as NODE_TYPES / COLORS / STATES
        indices) of the :attr:`size` objects remembered and not in view that were seen
        last, by identity. Forgets the ones whose cell the map now shows holding
        something else."""
        shown = set(visible.tolist())
        out = []
        for identity in sorted(self.cells):
            if identity in shown:
                continue
            if identity == carried:
                self._forget(identity)
                continue
            x, y = self.cells[identity]
            kind, colour, state = (int(v) for v in ego.cells[x, y])
            node_type = _OBJECT_OF_MINIGRID.get(kind)
            if node_type is None:  # seen since without it
                self._forget(identity)
                continue
            node_state = _STATE_OF_MINIGRID.get(state, 0) if node_type == _DOOR else 0
            out.append((identity, (x, y), (node_type, colour, node_state)))
        if len(out) > self.size:
            recent = sorted(out, key=lambda e: -self.seen_at[e[0]])[: self.size]
            out = sorted(recent)
        return out

    def _forget(self, identity: int) -> None:
        del self.cells[identity]
        del self.seen_at[identity]


def egocentric(ego: EgoMap, x: int, y: int) -> tuple[int, int]:
    """(right, forward) of map cell (x, y) from the agent's current pose: the inverse
    of :meth:`EgoMap.to_map`."""
    from minigrid.core.constants import DIR_TO_VEC

    fx, fy = (int(v) for v in DIR_TO_VEC[ego.dir])
    dx, dy = x - ego.x, y - ego.y
    return -dx * fy + dy * fx, dx * fx + dy * fy


def with_memory(
    instance: InstanceGraph,
    types: TypeGraph,
    memory: ObjectMemory,
    ego: EgoMap,
) -> tuple[InstanceGraph, TypeGraph]:
    """G_I and G_K with a node for every remembered object out of view, after the
    visible ones. G_K's nodes gain one feature after the type features: 1 for a
    remembered node, 0 for the others. Remembered nodes have no edges."""
    carried = int(instance.ids[instance.carried]) if instance.carried is not None else None
    extra = memory.remembered(ego, instance.ids, carried)
    flag = np.zeros((types.num_nodes + len(extra), 1), dtype=np.float32)
    flag[types.num_nodes :] = 1.0
    rows = np.zeros((len(extra), types.x.shape[1]), dtype=np.float32)
    for row, (_, _, (node_type, colour, state)) in enumerate(extra):
        rows[row, node_type] = 1.0
        rows[row, len(NODE_TYPES) + colour] = 1.0
        rows[row, len(NODE_TYPES) + len(COLORS) + state] = 1.0
    if types.x.shape[1] != TYPE_FEATURES:
        raise ValueError("object memory goes on the plain type graph, before history")
    x = np.concatenate([np.concatenate([types.x, rows]), flag], axis=1)
    remembered = np.zeros(instance.num_nodes + len(extra), dtype=bool)
    remembered[instance.num_nodes :] = True
    if not extra:
        return replace(instance, remembered=remembered), TypeGraph(
            x, types.edge_index, types.edge_attr
        )
    positions = np.array([egocentric(ego, *cell) for _, cell, _ in extra], dtype=np.int64)
    grown = replace(
        instance,
        ids=np.concatenate([instance.ids, [e[0] for e in extra]]).astype(instance.ids.dtype),
        types=np.concatenate([instance.types, [e[2][0] for e in extra]]).astype(
            instance.types.dtype
        ),
        colors=np.concatenate([instance.colors, [e[2][1] for e in extra]]).astype(
            instance.colors.dtype
        ),
        states=np.concatenate([instance.states, [e[2][2] for e in extra]]).astype(
            instance.states.dtype
        ),
        positions=np.concatenate([instance.positions, positions]).astype(instance.positions.dtype),
        remembered=remembered,
    )
    return grown, TypeGraph(x, types.edge_index, types.edge_attr)


def memory_cell(ego: EgoMap, instance: InstanceGraph, node: int) -> tuple[int, int]:
    """The map cell of a node of ``instance`` (a remembered one's last known place)."""
    right, forward = (int(v) for v in instance.positions[node])
    return ego.to_map(right, forward)
