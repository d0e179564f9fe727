"""The fast twin of Φ and Ψ: the same graphs from a few plain-Python passes.

:func:`fast_phi`, :func:`fast_psi` and :func:`fast_graphs` build exactly the
:class:`InstanceGraph` and :class:`TypeGraph` of :func:`~kix_cli.knowledge.graphs.phi`
and :func:`~kix_cli.knowledge.graphs.psi` (same arrays, dtypes and order), using
lookup tables derived once, at import, from ``graphs``' own tables instead of many
tiny numpy operations per view; :class:`GraphCache` memoises them per observation.
``tests/test_fastobs.py`` compares them with the reference on every step it plays.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from kix_cli.knowledge.graphs import (
    _DOOR,
    _MINIGRID_STATE_TO_KIX,
    _TYPE_OF_MINIGRID,
    ADJACENT,
    CARRYING,
    COLORS,
    NO_COLOR,
    RELATIONS,
    VISIBLE,
    InstanceGraph,
    TypeGraph,
    _type_features,
)
from kix_cli.knowledge.view import AGENT_VIEW_POS, OBJECT_TYPE_IDS, VIEW_SIZE

_IS_OBJECT_TYPE = np.zeros(256, dtype=bool)
_IS_OBJECT_TYPE[list(OBJECT_TYPE_IDS)] = True
_AX, _AY = AGENT_VIEW_POS
_AGENT_CELL = _AX * VIEW_SIZE + _AY  # flat index of the agent's view cell
_EYE_RELATIONS = np.eye(len(RELATIONS), dtype=np.float32)  # relation -> edge_attr row

_Cell = tuple[int, int, int]  # minigrid's encoding of one cell: (type, colour, state)
_Node = tuple[int, int, int, int]  # (node type, colour, state, row of _TYPE_ROWS)


def _derive_node_table() -> tuple[dict[_Cell, _Node], np.ndarray]:
    """Every encoded object cell -> its node attributes and its row of type features.

    Maps minigrid's (type, colour, state) to (node type, colour, state, row), with the
    attributes phi gives that cell (through ``graphs``' tables) and ``row`` indexing
    the returned (rows, TYPE_FEATURES) array, which psi's own ``_type_features``
    computes for those attributes; row 0 is the agent.
    """
    table: dict[_Cell, _Node] = {}
    attrs = [(0, NO_COLOR, 0)]
    for t in sorted(OBJECT_TYPE_IDS):
        node_type = _TYPE_OF_MINIGRID[t]
        for c in range(len(COLORS)):
            for s in sorted(_MINIGRID_STATE_TO_KIX):
                state = _MINIGRID_STATE_TO_KIX[s] if node_type == _DOOR else 0
                table[(t, c, s)] = (node_type, c, state, len(attrs))
                attrs.append((node_type, c, state))
    types, colors, states = (np.array(a, dtype=np.int64) for a in zip(*attrs))
    n = len(attrs)
    nodes = InstanceGraph(
        ids=np.zeros(n, dtype=np.int64),
        types=types,
        colors=colors,
        states=states,
        positions=np.zeros((n, 2), dtype=np.int64),
        edge_index=np.zeros((2, 0), dtype=np.int64),
        edge_type=np.zeros(0, dtype=np.int64),
        carried=None,
    )
    return table, _type_features(nodes)


_NODE_OF, _TYPE_ROWS = _derive_node_table()


def _node_of(t: int, c: int, s: int) -> _Node:
    node = _NODE_OF.get((t, c, s))
    if node is None:  # an encoding minigrid never produces here; phi would fail too
        raise KeyError(f"no node attributes for encoded object cell {(t, c, s)}")
    return node


def _graphs(obs: Mapping[str, Any], with_types: bool) -> tuple[InstanceGraph, TypeGraph | None]:
    if "object_ids" not in obs:
        raise KeyError(
            "observation has no 'object_ids': wrap the environment in "
            "kix_cli.knowledge.ObjectViewWrapper so objects carry identities"
        )
    image = np.asarray(obs["image"]).reshape(VIEW_SIZE * VIEW_SIZE, 3)
    cells = np.flatnonzero(_IS_OBJECT_TYPE[image[:, 0]]).tolist()
    if _AGENT_CELL in cells:  # that cell shows what the agent carries
        cells.remove(_AGENT_CELL)
    vids = np.asarray(obs["object_ids"]).reshape(-1)[cells].tolist()
    encs = image[cells].tolist()
    # phi orders visible objects by identity (a stable sort over np.nonzero order).
    visible = sorted(zip(vids, range(len(cells)), cells, encs))

    ids, types, colors, states, rows = [0], [0], [NO_COLOR], [0], [0]
    positions = [(0, 0)]
    carried_node = None
    carried_id = int(obs.get("carried_id", 0))
    if carried_id:
        t, c, s, row = _node_of(*image[_AGENT_CELL].tolist())
        ids.append(carried_id)
        types.append(t)
        colors.append(c)
        states.append(s)
        rows.append(row)
        positions.append((0, 0))
        carried_node = 1
    first = len(ids)
    for vid, _, cell, enc in visible:
        t, c, s, row = _node_of(*enc)
        ids.append(vid)
        types.append(t)
        colors.append(c)
        states.append(s)
        rows.append(row)
        positions.append((cell // VIEW_SIZE - _AX, _AY - cell % VIEW_SIZE))
    n = len(ids)

    sources = [0] * (n - first)
    targets = list(range(first, n))
    relation = [VISIBLE] * (n - first)
    if carried_node is not None:
        sources.append(0)
        targets.append(carried_node)
        relation.append(CARRYING)
    # Adjacency among the agent and the visible objects, in phi's (source, target)
    # row-major order over [agent, *visible].
    placed = [0, *range(first, n)]
    where = {positions[node]: node for node in placed}
    for node in placed:
        px, py = positions[node]
        near = [
            where[q] for q in ((px + 1, py), (px - 1, py), (px, py + 1), (px, py - 1)) if q in where
        ]
        near.sort()
        for other in near:
            sources.append(node)
            targets.append(other)
            relation.append(ADJACENT)

    attrs = np.array([ids, types, colors, states], dtype=np.int64)
    edges = np.array([sources, targets, relation], dtype=np.int64).reshape(3, -1)
    graph = InstanceGraph(
        ids=attrs[0],
        types=attrs[1],
        colors=attrs[2],
        states=attrs[3],
        positions=np.array(positions, dtype=np.int64),
        edge_index=edges[:2],
        edge_type=edges[2],
        carried=carried_node,
    )
    if not with_types:
        return graph, None
    return graph, TypeGraph(_TYPE_ROWS[rows], edges[:2].copy(), _EYE_RELATIONS[relation])


def fast_phi(obs: Mapping[str, Any]) -> InstanceGraph:
    """Φ, identical to :func:`kix_cli.knowledge.graphs.phi` (same arrays, same order)."""
    return _graphs(obs, with_types=False)[0]


def fast_psi(graph: InstanceGraph) -> TypeGraph:
    """Ψ, identical to :func:`kix_cli.knowledge.graphs.psi`."""
    return TypeGraph(
        _type_features(graph), graph.edge_index.copy(), _EYE_RELATIONS[graph.edge_type]
    )


def fast_graphs(obs: Mapping[str, Any]) -> tuple[InstanceGraph, TypeGraph]:
    """``(phi(obs), psi(phi(obs)))``, identical to the reference, built in one pass."""
    graph, types = _graphs(obs, with_types=True)
    assert types is not None
    return graph, types


class GraphCache:
    """:func:`fast_graphs` memoised on the observation's content.

    Φ and Ψ are pure functions of ``image``, ``object_ids`` and ``carried_id``, and an
    agent sees the same view again whenever it turns back or waits, so repeated views
    are looked up instead of rebuilt. Cached graphs are shared between calls: their
    arrays are made read-only, so a caller cannot corrupt later results (the graph
    operations that add edges or batch graphs copy anyway). When ``max_entries`` is
    reached the cache starts over, which bounds its memory (a few KiB per entry).
    """

    def __init__(self, max_entries: int = 20_000) -> None:
        self.max_entries = max_entries
        self._graphs: dict[bytes, tuple[InstanceGraph, TypeGraph]] = {}
        self.hits = 0
        self.misses = 0

    def __call__(self, obs: Mapping[str, Any]) -> tuple[InstanceGraph, TypeGraph]:
        key = (
            np.asarray(obs["image"]).tobytes()
            + np.asarray(obs["object_ids"], dtype=np.int32).tobytes()
            + int(obs.get("carried_id", 0)).to_bytes(4, "little")
        )
        found = self._graphs.get(key)
        if found is not None:
            self.hits += 1
            return found
        self.misses += 1
        graph, types = fast_graphs(obs)
        for array in (
            graph.ids,
            graph.types,
            graph.colors,
            graph.states,
            graph.positions,
            graph.edge_index,
            graph.edge_type,
            types.x,
            types.edge_index,
            types.edge_attr,
        ):
            array.flags.writeable = False
        if len(self._graphs) >= self.max_entries:
            self._graphs.clear()
        self._graphs[key] = (graph, types)
        return graph, types


__all__ = ["GraphCache", "fast_graphs", "fast_phi", "fast_psi"]
