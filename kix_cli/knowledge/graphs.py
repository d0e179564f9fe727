"""The knowledge level: instance graph G_I = Φ(X) and type graph G_K = Ψ(G_I).

Φ reads only the agent's partial view ``X``: the 7x7 egocentric encoding, the
identities of the objects it shows (:class:`~kix_cli.knowledge.view.ObjectViewWrapper`)
and what the agent carries. Nodes are the agent (always node 0), the carried object
(node 1, if any) and every visible door, key, ball and box, in order of identity.
Walls are not objects.

Relations, each its own edge type:

``visible``    agent -> each visible object (not the carried one)
``adjacent``   between the agent and visible objects whose egocentric positions are
               one step apart (Manhattan distance 1); both directions
``carrying``   agent -> carried object
``activated``  agent -> a candidate object, added by the recommender

One more relation is optional (the meta-policy's ``colour_relation``, beyond the
paper): ``same-colour`` between every two objects of one colour, both directions
(:func:`with_colour_relation`), as a fifth edge attribute. It is what the agent
sees (two objects look alike), not what it may do with them.

Ψ keeps the structure and replaces each node's attributes with abstract type
information only (type, colour and state one-hots: no identity, no position). Edge
attributes are one-hot relation types.

Graphs are plain numpy. :func:`collate` and :func:`activation_batch` stack many small
graphs with index offsets in a few vectorised operations, instead of building one
``torch_geometric.data.Data`` per graph and calling ``Batch.from_data_list``;
:func:`activation_batches` builds every activated copy of many graphs in one
compiled pass (a decision round's batch).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, NamedTuple

import numba
import numpy as np
from minigrid.core.constants import IDX_TO_COLOR, IDX_TO_OBJECT, STATE_TO_IDX

from kix_cli.knowledge.view import AGENT_VIEW_POS, OBJECT_TYPE_IDS

if TYPE_CHECKING:
    import torch

NODE_TYPES: tuple[str, ...] = ("agent", "door", "key", "ball", "box")
COLORS: tuple[str, ...] = tuple(IDX_TO_COLOR[i] for i in range(len(IDX_TO_COLOR)))
STATES: tuple[str, ...] = ("none", "open", "closed", "locked")
RELATIONS: tuple[str, ...] = ("visible", "adjacent", "carrying", "activated")

VISIBLE, ADJACENT, CARRYING, ACTIVATED = range(len(RELATIONS))
#: The optional relation's name and edge-attribute column (after RELATIONS').
SAME_COLOUR_RELATION = "same-colour"
SAME_COLOUR = len(RELATIONS)
NO_COLOR = -1
TYPE_FEATURES = len(NODE_TYPES) + len(COLORS) + len(STATES)
INSTANCE_FEATURES = TYPE_FEATURES + 2  # + egocentric (right, forward), scaled to [-1, 1]

_MINIGRID_STATE_TO_KIX = {STATE_TO_IDX[s]: STATES.index(s) for s in ("open", "closed", "locked")}
_TYPE_OF_MINIGRID = {i: NODE_TYPES.index(IDX_TO_OBJECT[i]) for i in OBJECT_TYPE_IDS}
_DOOR = NODE_TYPES.index("door")


@dataclass(frozen=True)
class InstanceGraph:
    """G_I: object instances of one partial view and their relations."""

    ids: np.ndarray  # (N,) object identities; the agent is 0
    types: np.ndarray  # (N,) index into NODE_TYPES
    colors: np.ndarray  # (N,) index into COLORS, NO_COLOR for the agent
    states: np.ndarray  # (N,) index into STATES
    positions: np.ndarray  # (N, 2) egocentric (right, forward); the agent is (0, 0)
    edge_index: np.ndarray  # (2, E) int64, source row then target row
    edge_type: np.ndarray  # (E,) index into RELATIONS
    carried: int | None  # node index of the carried object, if any
    # (N,) bool: remembered objects out of view (kix_cli.knowledge.memory); None: none
    remembered: np.ndarray | None = None

    @property
    def num_nodes(self) -> int:
        return int(self.ids.shape[0])

    @property
    def candidates(self) -> np.ndarray:
        """Node indices the recommender may activate: every object node."""
        return np.arange(1, self.num_nodes, dtype=np.int64)

    @property
    def edge_attr(self) -> np.ndarray:
        return np.eye(len(RELATIONS), dtype=np.float32)[self.edge_type]

    @property
    def x(self) -> np.ndarray:
        """Instance node features: the type features plus egocentric position."""
        scale = np.array([AGENT_VIEW_POS[0], AGENT_VIEW_POS[1]], dtype=np.float32)
        return np.concatenate([_type_features(self), self.positions / scale], axis=1)

    def node(self, index: int) -> dict[str, Any]:
        """Readable attributes of one node (for tests, rendering and debugging)."""
        color = int(self.colors[index])
        return {
            "id": int(self.ids[index]),
            "type": NODE_TYPES[self.types[index]],
            "color": None if color == NO_COLOR else COLORS[color],
            "state": STATES[self.states[index]],
            "position": (int(self.positions[index, 0]), int(self.positions[index, 1])),
        }

    def edges(self) -> set[tuple[str, int, int]]:
        """The edges as (relation, source, target) triples."""
        return {
            (RELATIONS[t], int(s), int(d)) for (s, d), t in zip(self.edge_index.T, self.edge_type)
        }

    def with_activation(self, node: int) -> InstanceGraph:
        """A copy with the ``activated`` relation agent -> ``node`` added."""
        if not 0 < node < self.num_nodes:
            raise ValueError(f"node {node} is not an object node of this graph")
        edge_index = np.concatenate([self.edge_index, [[0], [node]]], axis=1)
        edge_type = np.concatenate([self.edge_type, [ACTIVATED]])
        return replace(self, edge_index=edge_index, edge_type=edge_type)


@dataclass(frozen=True)
class TypeGraph:
    """G_K: the same structure, abstract type features only."""

    x: np.ndarray  # (N, TYPE_FEATURES) float32
    edge_index: np.ndarray  # (2, E) int64
    edge_attr: np.ndarray  # (E, len(RELATIONS)) float32 one-hots

    @property
    def num_nodes(self) -> int:
        return int(self.x.shape[0])

    def with_activation(self, node: int) -> TypeGraph:
        """A copy with ``activated`` agent -> ``node`` (node 0: the explore option's
        self-loop on the agent)."""
        if not 0 <= node < self.num_nodes:
            raise ValueError(f"node {node} is not a node of this graph")
        edge_index = np.concatenate([self.edge_index, [[0], [node]]], axis=1)
        edge_attr = np.concatenate([self.edge_attr, _activated_attr(self.edge_attr)], axis=0)
        return TypeGraph(self.x, edge_index, edge_attr)


_ACTIVATED_ATTR = np.eye(len(RELATIONS), dtype=np.float32)[[ACTIVATED]]
_ACTIVATED_ATTR_WITH_COLOUR = np.eye(len(RELATIONS) + 1, dtype=np.float32)[[ACTIVATED]]


def _activated_attr(edge_attr: np.ndarray) -> np.ndarray:
    """(1, width) the ``activated`` one-hot for graphs with ``edge_attr``'s width."""
    if edge_attr.shape[1] == len(RELATIONS):
        return _ACTIVATED_ATTR
    return _ACTIVATED_ATTR_WITH_COLOUR


def with_colour_relation(graph: TypeGraph, colours: np.ndarray) -> TypeGraph:
    """G_K with the ``same-colour`` relation: an edge each way between every two
    object nodes of one colour (``colours``: each node's colour index, as
    :attr:`InstanceGraph.colors`; the agent has none). Every edge attribute gains a
    fifth column, 1 on these edges alone. Colour is in each node's type features
    already, but a GATv2 layer compares two nodes only along an edge: with one, a
    key and a door of its colour are neighbours, so the meta-policy can read that
    they match off one edge instead of learning to compare two nodes' colours."""
    colours = np.asarray(colours)
    same = (colours[:, None] == colours[None, :]) & (colours[:, None] != NO_COLOR)
    np.fill_diagonal(same, False)
    sources, targets = np.nonzero(same)  # row-major: the same order every time
    width = graph.edge_attr.shape[1]
    if width != len(RELATIONS):
        raise ValueError("the colour relation goes on a type graph without it")
    attr = np.zeros((graph.edge_attr.shape[0] + len(sources), width + 1), dtype=np.float32)
    attr[: graph.edge_attr.shape[0], :width] = graph.edge_attr
    attr[graph.edge_attr.shape[0] :, SAME_COLOUR] = 1.0
    edge_index = np.concatenate(
        [graph.edge_index, np.stack([sources, targets]).astype(graph.edge_index.dtype)], axis=1
    )
    return TypeGraph(graph.x, edge_index, attr)


#: Counts of the decision history saturate here: 0, 1, 2 and "3 or more" times.
HISTORY_CAP = 3


def with_history(
    graph: TypeGraph, ids: np.ndarray, counts: Mapping[int, np.ndarray], interactions: int
) -> TypeGraph:
    """G_K with the agent's own decision history appended to each node's features.

    ``counts`` maps an object identity (0: the agent, whose interaction is exploring)
    to a (2, P) array: how often each of the P interactions failed (row 0) and
    succeeded (row 1) on it this episode. Each count is capped at :data:`HISTORY_CAP`
    and scaled to [0, 1], giving 2P features per node. Identities come from the
    agent's own view and the history from its own decisions, so no hidden state
    enters; like the type features, the result names no identity.
    """
    extra = np.zeros((graph.num_nodes, 2 * interactions), dtype=np.float32)
    if counts:
        found = [(node, counts.get(i)) for node, i in enumerate(ids.tolist())]
        found = [(node, seen) for node, seen in found if seen is not None]
        if found:  # the same elementwise operations, on the found nodes' rows at once
            seen = np.stack([c for _, c in found]).reshape(len(found), -1)
            extra[[node for node, _ in found]] = np.minimum(seen, HISTORY_CAP) / HISTORY_CAP
    return TypeGraph(np.concatenate([graph.x, extra], axis=1), graph.edge_index, graph.edge_attr)


def with_history_table(graph: TypeGraph, ids: np.ndarray, counts: np.ndarray) -> TypeGraph:
    """:func:`with_history` from a table of counts by identity: ``counts[i]`` is
    identity ``i``'s (2, P) counts, zeros where it has none (and past the table's
    end). One lookup per graph instead of a search of a mapping for each node; the
    same capped, scaled features."""
    n = graph.num_nodes
    if len(ids) and int(ids.max()) < len(counts):
        seen = counts[ids]
    else:
        seen = np.zeros((n, *counts.shape[1:]), dtype=counts.dtype)
        known = ids < len(counts)
        seen[known] = counts[ids[known]]
    extra = np.minimum(seen.reshape(n, -1), HISTORY_CAP) / HISTORY_CAP
    return TypeGraph(
        np.concatenate([graph.x, extra.astype(np.float32, copy=False)], axis=1),
        graph.edge_index,
        graph.edge_attr,
    )


def _type_features(graph: InstanceGraph) -> np.ndarray:
    n = graph.num_nodes
    x = np.zeros((n, TYPE_FEATURES), dtype=np.float32)
    rows = np.arange(n)
    x[rows, graph.types] = 1.0
    has_color = graph.colors != NO_COLOR
    x[rows[has_color], len(NODE_TYPES) + graph.colors[has_color]] = 1.0
    x[rows, len(NODE_TYPES) + len(COLORS) + graph.states] = 1.0
    return x


def phi(obs: Mapping[str, Any]) -> InstanceGraph:
    """Φ: the instance graph of one observation (needs ``object_ids``, ``carried_id``)."""
    if "object_ids" not in obs:
        raise KeyError(
            "observation has no 'object_ids': wrap the environment in "
            "kix_cli.knowledge.ObjectViewWrapper so objects carry identities"
        )
    image = np.asarray(obs["image"])
    object_ids = np.asarray(obs["object_ids"])
    visible = np.isin(image[:, :, 0], list(OBJECT_TYPE_IDS))
    visible[AGENT_VIEW_POS] = False
    ci, cj = np.nonzero(visible)
    order = np.argsort(object_ids[ci, cj], kind="stable")
    ci, cj = ci[order], cj[order]

    cells = [(AGENT_VIEW_POS[0], AGENT_VIEW_POS[1])]  # placeholder for the agent
    ids = [0]
    carried_node = None
    carried_id = int(obs.get("carried_id", 0))
    if carried_id:
        cells.append(AGENT_VIEW_POS)
        ids.append(carried_id)
        carried_node = 1
    first_visible = len(cells)
    cells.extend(zip(ci.tolist(), cj.tolist()))
    ids.extend(object_ids[ci, cj].tolist())

    cells_arr = np.array(cells, dtype=np.int64)
    encoded = image[cells_arr[:, 0], cells_arr[:, 1]].astype(np.int64)
    n = len(cells)
    types = np.zeros(n, dtype=np.int64)
    colors = np.full(n, NO_COLOR, dtype=np.int64)
    states = np.zeros(n, dtype=np.int64)
    for k in range(1, n):
        types[k] = _TYPE_OF_MINIGRID[int(encoded[k, 0])]
        colors[k] = encoded[k, 1]
        if types[k] == _DOOR:
            states[k] = _MINIGRID_STATE_TO_KIX[int(encoded[k, 2])]
    positions = np.stack(
        [cells_arr[:, 0] - AGENT_VIEW_POS[0], AGENT_VIEW_POS[1] - cells_arr[:, 1]], axis=1
    )
    if carried_node is not None:
        positions[carried_node] = 0

    sources: list[int] = []
    targets: list[int] = []
    relation: list[int] = []
    visible_nodes = list(range(first_visible, n))
    for node in visible_nodes:
        sources.append(0)
        targets.append(node)
        relation.append(VISIBLE)
    if carried_node is not None:
        sources.append(0)
        targets.append(carried_node)
        relation.append(CARRYING)
    placed = [0, *visible_nodes]  # nodes that occupy a cell of the view
    pos = positions[placed]
    dist = np.abs(pos[:, None, :] - pos[None, :, :]).sum(axis=2)
    a, b = np.nonzero(dist == 1)
    for s, d in zip(a.tolist(), b.tolist()):
        sources.append(placed[s])
        targets.append(placed[d])
        relation.append(ADJACENT)

    return InstanceGraph(
        ids=np.asarray(ids, dtype=np.int64),
        types=types,
        colors=colors,
        states=states,
        positions=positions.astype(np.int64),
        edge_index=np.array([sources, targets], dtype=np.int64).reshape(2, -1),
        edge_type=np.asarray(relation, dtype=np.int64),
        carried=carried_node,
    )


def psi(graph: InstanceGraph) -> TypeGraph:
    """Ψ: the type graph of an instance graph (a fixed mapping, as in the paper)."""
    return TypeGraph(_type_features(graph), graph.edge_index.copy(), graph.edge_attr)


class TorchGraphBatch(NamedTuple):
    x: torch.Tensor
    edge_index: torch.Tensor
    edge_attr: torch.Tensor
    batch: torch.Tensor


@dataclass(frozen=True)
class GraphBatch:
    """Many graphs as one disjoint graph, in torch-geometric's layout."""

    x: np.ndarray
    edge_index: np.ndarray
    edge_attr: np.ndarray
    batch: np.ndarray  # (sum N,) graph index of each node
    num_graphs: int

    def to_torch(self, device: str | torch.device = "cpu") -> TorchGraphBatch:
        import torch

        return TorchGraphBatch(
            torch.from_numpy(self.x).to(device),
            torch.from_numpy(self.edge_index).to(device),
            torch.from_numpy(self.edge_attr).to(device),
            torch.from_numpy(self.batch).to(device),
        )


def collate(graphs: Sequence[TypeGraph]) -> GraphBatch:
    """Stack graphs with node-index offsets: one concatenate per field."""
    if not graphs:
        raise ValueError("cannot collate an empty list of graphs")
    nodes = np.fromiter((g.num_nodes for g in graphs), dtype=np.int64, count=len(graphs))
    edges = np.fromiter((g.edge_index.shape[1] for g in graphs), dtype=np.int64, count=len(graphs))
    offsets = np.cumsum(nodes) - nodes
    edge_index = np.concatenate([g.edge_index for g in graphs], axis=1)
    edge_index = edge_index + np.repeat(offsets, edges)[None, :]
    return GraphBatch(
        x=np.concatenate([g.x for g in graphs], axis=0),
        edge_index=edge_index,
        edge_attr=np.concatenate([g.edge_attr for g in graphs], axis=0),
        batch=np.repeat(np.arange(len(graphs), dtype=np.int64), nodes),
        num_graphs=len(graphs),
    )


def activation_batch(graph: TypeGraph, candidates: Sequence[int] | np.ndarray) -> GraphBatch:
    """One copy of ``graph`` per candidate, each with agent -> candidate ``activated``.

    This is what the recommender scores in one forward pass: copy k is
    ``graph.with_activation(candidates[k])``, built without a Python loop.
    """
    candidates = np.asarray(candidates, dtype=np.int64)
    k, n, e = len(candidates), graph.num_nodes, graph.edge_index.shape[1]
    if k == 0:
        raise ValueError("no candidate objects to activate")
    # Node 0, the agent itself, is the candidate of the meta level's explore option:
    # its copy gets an activated self-loop.
    if np.any((candidates < 0) | (candidates >= n)):
        raise ValueError(f"candidates must be nodes 0..{n - 1}, got {candidates.tolist()}")
    offsets = np.arange(k, dtype=np.int64) * n
    activated_attr = _activated_attr(graph.edge_attr)
    base = graph.edge_index[:, None, :] + offsets[None, :, None]  # (2, k, e)
    activated = np.stack([offsets, offsets + candidates])[:, :, None]  # (2, k, 1)
    edge_index = np.concatenate([base, activated], axis=2).reshape(2, k * (e + 1))
    attr = np.concatenate(
        [
            np.broadcast_to(graph.edge_attr, (k, e, graph.edge_attr.shape[1])),
            np.broadcast_to(activated_attr, (k, 1, activated_attr.shape[1])),
        ],
        axis=1,
    ).reshape(k * (e + 1), -1)
    return GraphBatch(
        x=np.tile(graph.x, (k, 1)),
        edge_index=edge_index,
        edge_attr=np.ascontiguousarray(attr),
        batch=np.repeat(np.arange(k, dtype=np.int64), n),
        num_graphs=k,
    )


def activation_batches(
    graphs: Sequence[TypeGraph], candidates: Sequence[np.ndarray]
) -> tuple[GraphBatch, list[int]]:
    """Every graph's :func:`activation_batch`, stacked as the recommender stacks them
    (copies of one graph after another, node and graph indices offset), and each
    graph's number of copies: the same arrays, in one compiled pass instead of a
    handful of numpy calls per graph and four concatenations."""
    if not graphs:
        raise ValueError("cannot batch an empty list of graphs")
    cands = [np.asarray(c, dtype=np.int64) for c in candidates]
    nodes = np.array([g.x.shape[0] for g in graphs], dtype=np.int64)
    copies = np.array([len(c) for c in cands], dtype=np.int64)
    if (copies == 0).any():
        raise ValueError("no candidate objects to activate")
    flat = np.concatenate(cands)
    owner = np.repeat(nodes, copies)
    if np.any((flat < 0) | (flat >= owner)):
        bad = int(np.flatnonzero((flat < 0) | (flat >= owner))[0])
        graph = int(np.searchsorted(np.cumsum(copies), bad, side="right"))
        raise ValueError(
            f"candidates must be nodes 0..{nodes[graph] - 1}, got {cands[graph].tolist()}"
        )
    width = graphs[0].edge_attr.shape[1]
    if any(g.edge_attr.shape[1] != width for g in graphs):
        raise ValueError("graphs with different edge attributes cannot share a batch")
    edges = np.array([g.edge_index.shape[1] for g in graphs], dtype=np.int64)
    x, edge_index, edge_attr, batch = _activated_copies(
        np.concatenate([g.x for g in graphs]),
        np.concatenate([g.edge_index for g in graphs], axis=1),
        np.concatenate([g.edge_attr for g in graphs]).astype(np.float32, copy=False),
        nodes,
        edges,
        flat,
        copies,
        _activated_attr(graphs[0].edge_attr)[0],
    )
    return GraphBatch(x, edge_index, edge_attr, batch, int(copies.sum())), copies.tolist()


@numba.njit(cache=True, nogil=True)
def _activated_copies(
    x: np.ndarray,
    edge_index: np.ndarray,
    edge_attr: np.ndarray,
    nodes: np.ndarray,
    edges: np.ndarray,
    candidates: np.ndarray,
    copies: np.ndarray,
    activated: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The arrays of :func:`activation_batches`: graph g's ``copies[g]`` copies, each
    its nodes, its edges and then agent -> candidate ``activated``."""
    graphs = nodes.shape[0]
    total_nodes = 0
    total_edges = 0
    for g in range(graphs):
        total_nodes += copies[g] * nodes[g]
        total_edges += copies[g] * (edges[g] + 1)
    features, width = x.shape[1], edge_attr.shape[1]
    out_x = np.empty((total_nodes, features), dtype=x.dtype)
    out_index = np.empty((2, total_edges), dtype=np.int64)
    out_attr = np.empty((total_edges, width), dtype=np.float32)
    out_batch = np.empty(total_nodes, dtype=np.int64)
    node_in = 0  # the graph's first node and edge in the inputs
    edge_in = 0
    cand = 0
    node_out = 0  # the copy's first node and edge in the outputs
    edge_out = 0
    copy = 0
    for g in range(graphs):
        n, e = nodes[g], edges[g]
        for _ in range(copies[g]):
            for i in range(n):
                out_x[node_out + i, :] = x[node_in + i, :]
                out_batch[node_out + i] = copy
            for j in range(e):
                out_index[0, edge_out + j] = edge_index[0, edge_in + j] + node_out
                out_index[1, edge_out + j] = edge_index[1, edge_in + j] + node_out
                out_attr[edge_out + j, :] = edge_attr[edge_in + j, :]
            out_index[0, edge_out + e] = node_out
            out_index[1, edge_out + e] = node_out + candidates[cand]
            out_attr[edge_out + e, :] = activated
            cand += 1
            copy += 1
            node_out += n
            edge_out += e + 1
        node_in += n
        edge_in += e
    return out_x, out_index, out_attr, out_batch
