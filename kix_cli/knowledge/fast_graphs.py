"""The fast twin of Φ and Ψ: the same graphs from one compiled pass per view.

:func:`fast_phi`, :func:`fast_psi` and :func:`fast_graphs` build exactly the
:class:`InstanceGraph` and :class:`TypeGraph` of :func:`~kix_cli.knowledge.graphs.phi`
and :func:`~kix_cli.knowledge.graphs.psi` (same arrays, dtypes and order), using
lookup tables derived once, at import, from ``graphs``' own tables instead of many
tiny numpy operations per view; :class:`GraphCache` memoises them per observation.
The view's nodes and edges come from one numba kernel (:func:`_graph_arrays`), which
makes the Python passes it replaced in the same order: 12 µs a view where they took
39 (3,000 random Task 0 views). ``tests/test_fastobs.py`` compares them with the
reference on every step it plays.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numba
import numpy as np

from kix_cli.knowledge.graphs import (
    _DOOR,
    _MINIGRID_STATE_TO_KIX,
    _TYPE_OF_MINIGRID,
    ADJACENT,
    CARRYING,
    COLORS,
    HISTORY_CAP,
    NO_COLOR,
    RELATIONS,
    VISIBLE,
    InstanceGraph,
    TypeGraph,
    _type_features,
    with_history_table,
)
from kix_cli.knowledge.view import AGENT_VIEW_POS, OBJECT_TYPE_IDS, VIEW_SIZE

_IS_OBJECT_TYPE = np.zeros(256, dtype=bool)
_IS_OBJECT_TYPE[list(OBJECT_TYPE_IDS)] = True
_AX, _AY = AGENT_VIEW_POS
_AGENT_CELL = _AX * VIEW_SIZE + _AY  # flat index of the agent's view cell
_EYE_RELATIONS = np.eye(len(RELATIONS), dtype=np.float32)  # relation -> edge_attr row


def _derive_node_table() -> tuple[np.ndarray, np.ndarray]:
    """Every encoded object cell -> its node attributes and its row of type features.

    A (types, colours, states, 4) int64 array maps minigrid's (type, colour, state)
    to (node type, colour, state, row), -1 where minigrid's encoding has no node: the
    attributes phi gives that cell (through ``graphs``' tables), ``row`` indexing the
    returned (rows, TYPE_FEATURES) array, which psi's own ``_type_features`` computes
    for those attributes; row 0 is the agent.
    """
    shape = (1 + max(OBJECT_TYPE_IDS), len(COLORS), 1 + max(_MINIGRID_STATE_TO_KIX))
    table = np.full((*shape, 4), -1, dtype=np.int64)
    attrs = [(0, NO_COLOR, 0)]
    for t in sorted(OBJECT_TYPE_IDS):
        node_type = _TYPE_OF_MINIGRID[t]
        for c in range(len(COLORS)):
            for s in sorted(_MINIGRID_STATE_TO_KIX):
                state = _MINIGRID_STATE_TO_KIX[s] if node_type == _DOOR else 0
                table[t, c, s] = (node_type, c, state, len(attrs))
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


_NODE_TABLE, _TYPE_ROWS = _derive_node_table()
_CELLS = VIEW_SIZE * VIEW_SIZE
# the most edges a view can have: a visible edge per cell, the carried one, four
# adjacencies per placed node
_MAX_EDGES = _CELLS + 1 + 4 * _CELLS


@numba.njit(cache=True, nogil=True)
def _has_node(table: np.ndarray, t: int, c: int, s: int) -> bool:
    """Does ``table`` give node attributes for encoded cell (t, c, s)?"""
    inside = t < table.shape[0] and c < table.shape[1] and s < table.shape[2]
    return inside and table[t, c, s, 0] >= 0


@numba.njit(cache=True, nogil=True)
def _graph_arrays(
    image: np.ndarray, object_ids: np.ndarray, carried_id: int, table: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]:
    """The arrays of one view's Φ, in the order the Python passes built them:
    (attributes (5, N): ids, types, colours, states and type-feature rows;
    positions (N, 2); edges (3, E): sources, targets, relations; carried node (-1:
    none); the flat cell whose encoding has no node, -1 when every one has one)."""
    cells = np.empty(_CELLS, dtype=np.int64)
    count = 0
    for k in range(_CELLS):
        t = image[k, 0]
        if k != _AGENT_CELL and _IS_OBJECT_TYPE[t]:
            cells[count] = k
            count += 1
    cells = cells[:count]
    vids = np.empty(count, dtype=np.int64)
    for j in range(count):
        vids[j] = object_ids[cells[j]]
    # phi orders visible objects by identity (a stable sort over np.nonzero order)
    order = np.argsort(vids, kind="mergesort")
    carried = 1 if carried_id != 0 else 0
    n = 1 + carried + count
    attrs = np.zeros((5, n), dtype=np.int64)
    positions = np.zeros((n, 2), dtype=np.int64)
    attrs[2, 0] = NO_COLOR  # the agent: id 0, type 0, no colour, state 0, row 0
    for j in range(carried + count):
        node = 1 + j
        if j < carried:
            cell, identity = _AGENT_CELL, carried_id
        else:
            cell = cells[order[j - carried]]
            identity = vids[order[j - carried]]
            positions[node, 0] = cell // VIEW_SIZE - _AX
            positions[node, 1] = _AY - cell % VIEW_SIZE
        t, c, s = image[cell, 0], image[cell, 1], image[cell, 2]
        if not _has_node(table, t, c, s):
            return attrs, positions, np.zeros((3, 0), dtype=np.int64), -1, cell
        attrs[0, node] = identity
        for a in range(4):
            attrs[1 + a, node] = table[t, c, s, a]
    first = 1 + carried
    edges = np.empty((3, _MAX_EDGES), dtype=np.int64)
    e = 0
    for node in range(first, n):
        edges[0, e], edges[1, e], edges[2, e] = 0, node, VISIBLE
        e += 1
    if carried:
        edges[0, e], edges[1, e], edges[2, e] = 0, 1, CARRYING
        e += 1
    # Adjacency among the agent and the visible objects, in phi's (source, target)
    # row-major order over [agent, *visible]: a grid of node indices with a margin.
    where = np.full((VIEW_SIZE + 4, VIEW_SIZE + 2), -1, dtype=np.int64)
    where[_AX + 1, 1] = 0  # the agent at (0, 0)
    for node in range(first, n):
        where[positions[node, 0] + _AX + 1, positions[node, 1] + 1] = node
    near = np.empty(4, dtype=np.int64)
    for node in range(0, n):
        if 0 < node < first:
            continue  # the carried object is not placed
        gx, gy = positions[node, 0] + _AX + 1, positions[node, 1] + 1
        found = 0
        for dx, dy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            other = where[gx + dx, gy + dy]
            if other >= 0:
                near[found] = other
                found += 1
        near[:found].sort()
        for q in range(found):
            edges[0, e], edges[1, e], edges[2, e] = node, near[q], ADJACENT
            e += 1
    return attrs, positions, edges[:, :e].copy(), first - 1 if carried else -1, -1


def _graphs(obs: Mapping[str, Any], with_types: bool) -> tuple[InstanceGraph, TypeGraph | None]:
    if "object_ids" not in obs:
        raise KeyError(
            "observation has no 'object_ids': wrap the environment in "
            "kix_cli.knowledge.ObjectViewWrapper so objects carry identities"
        )
    image = np.asarray(obs["image"]).reshape(_CELLS, 3)
    object_ids = np.asarray(obs["object_ids"]).reshape(_CELLS)
    attrs, positions, edges, carried, bad = _graph_arrays(
        image, object_ids, int(obs.get("carried_id", 0)), _NODE_TABLE
    )
    if bad >= 0:  # an encoding minigrid never produces here; phi would fail too
        raise KeyError(f"no node attributes for encoded object cell {tuple(image[bad].tolist())}")
    graph = InstanceGraph(
        ids=attrs[0],
        types=attrs[1],
        colors=attrs[2],
        states=attrs[3],
        positions=positions,
        edge_index=edges[:2],
        edge_type=edges[2],
        carried=None if carried < 0 else carried,
    )
    if not with_types:
        return graph, None
    return graph, TypeGraph(_TYPE_ROWS[attrs[4]], edges[:2].copy(), _EYE_RELATIONS[edges[2]])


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


@numba.njit(cache=True, nogil=True)
def _history_columns(x: np.ndarray, ids: np.ndarray, counts: np.ndarray, cap: np.float32):
    """``x`` with each node's row of ``counts`` (by identity; zeros past the table's
    end) capped at ``cap`` and divided by it appended: ``with_history_table``'s float32
    minimum and division, element by element."""
    n, width = x.shape
    per = counts.shape[1] * counts.shape[2]
    flat = counts.reshape((counts.shape[0], per))
    out = np.empty((n, width + per), dtype=np.float32)
    for i in range(n):
        for c in range(width):
            out[i, c] = x[i, c]
        row = ids[i]
        for c in range(per):
            v = flat[row, c] if row < flat.shape[0] else np.float32(0.0)
            v = cap if v > cap else v  # np.minimum (a NaN stays NaN)
            out[i, width + c] = v / cap
    return out


def fast_with_history_table(graph: TypeGraph, ids: np.ndarray, counts: np.ndarray) -> TypeGraph:
    """:func:`~kix_cli.knowledge.graphs.with_history_table`, bit for bit, in one
    compiled pass (float32 features and counts; anything else takes the reference)."""
    x = graph.x
    if x.dtype != np.float32 or counts.dtype != np.float32 or x.ndim != 2 or ids.ndim != 1:
        return with_history_table(graph, ids, counts)
    extra = _history_columns(
        np.ascontiguousarray(x),
        np.ascontiguousarray(ids, dtype=np.int64),
        np.ascontiguousarray(counts),
        np.float32(HISTORY_CAP),
    )
    return TypeGraph(extra, graph.edge_index, graph.edge_attr)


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


__all__ = ["GraphCache", "fast_graphs", "fast_phi", "fast_psi", "fast_with_history_table"]
