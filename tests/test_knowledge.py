"""Φ, Ψ and batching on hand-built scenes, and the identity view on real tasks."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from minigrid.core.world_object import Ball, Box, Door, Key
from torch_geometric.data import Batch, Data

from kix_cli.envs import make_env
from kix_cli.envs.planner import PrivilegedPlanner
from kix_cli.knowledge import (
    COLORS,
    NODE_TYPES,
    RELATIONS,
    STATES,
    TYPE_FEATURES,
    ObjectViewWrapper,
    activation_batch,
    activation_batches,
    collate,
    phi,
    psi,
    view_to_world,
    with_colour_relation,
)

from .scenes import scene

UP = 3  # minigrid direction index: facing -y


def _type_row(kind: str, color: str | None, state: str) -> np.ndarray:
    row = np.zeros(TYPE_FEATURES, dtype=np.float32)
    row[NODE_TYPES.index(kind)] = 1
    if color is not None:
        row[len(NODE_TYPES) + COLORS.index(color)] = 1
    row[len(NODE_TYPES) + len(COLORS) + STATES.index(state)] = 1
    return row


def test_agent_carrying_a_key_next_to_a_locked_door_of_its_colour():
    def build(env):
        env.grid.set(5, 4, Door("red", is_locked=True))
        env.agent_pos, env.agent_dir = (5, 5), UP

    _env, obs = scene(build, carrying=Key("red"))
    g = phi(obs)
    nodes = [g.node(i) for i in range(g.num_nodes)]
    assert nodes == [
        {"id": 0, "type": "agent", "color": None, "state": "none", "position": (0, 0)},
        {"id": 2, "type": "key", "color": "red", "state": "none", "position": (0, 0)},
        {"id": 1, "type": "door", "color": "red", "state": "locked", "position": (0, 1)},
    ]
    assert g.carried == 1
    assert g.edges() == {
        ("carrying", 0, 1),
        ("visible", 0, 2),
        ("adjacent", 0, 2),
        ("adjacent", 2, 0),
    }
    k = psi(g)
    assert np.array_equal(k.x[0], _type_row("agent", None, "none"))
    assert np.array_equal(k.x[1], _type_row("key", "red", "none"))
    assert np.array_equal(k.x[2], _type_row("door", "red", "locked"))
    # Edge attributes are one-hot relation types, in the same order as the edges.
    assert np.array_equal(k.edge_attr.argmax(axis=1), g.edge_type)
    assert np.all(k.edge_attr.sum(axis=1) == 1)


def test_box_behind_a_ball_is_seen_and_adjacent_to_it():
    # Balls do not block the view: a box right behind one is visible and adjacent.
    def build(env):
        env.grid.set(5, 7, Ball("green"))
        env.grid.set(5, 6, Box("grey"))
        env.agent_pos, env.agent_dir = (5, 9), UP

    _env, obs = scene(build)
    g = phi(obs)
    kinds = {g.node(i)["type"]: g.node(i) for i in range(1, g.num_nodes)}
    assert kinds["ball"]["position"] == (0, 2) and kinds["ball"]["color"] == "green"
    assert kinds["box"]["position"] == (0, 3) and kinds["box"]["color"] == "grey"
    ball, box = kinds["ball"]["id"], kinds["box"]["id"]
    index = {int(g.ids[i]): i for i in range(g.num_nodes)}
    assert g.edges() == {
        ("visible", 0, index[ball]),
        ("visible", 0, index[box]),
        ("adjacent", index[ball], index[box]),
        ("adjacent", index[box], index[ball]),
    }
    assert g.carried is None


def test_objects_just_out_of_view_are_absent():
    def build(env):
        env.agent_pos, env.agent_dir = (5, 9), UP
        env.grid.set(5, 3, Key("yellow"))  # 6 ahead: the last visible row
        env.grid.set(5, 2, Key("purple"))  # 7 ahead: just out of view
        env.grid.set(2, 9, Ball("red"))  # 3 to the left: the last visible column
        env.grid.set(1, 9, Ball("blue"))  # 4 to the left: just out of view

    _env, obs = scene(build)
    g = phi(obs)
    seen = {(g.node(i)["type"], g.node(i)["color"]) for i in range(1, g.num_nodes)}
    assert seen == {("key", "yellow"), ("ball", "red")}


def test_objects_behind_a_closed_door_are_absent():
    def build(env):
        env.agent_pos, env.agent_dir = (5, 9), UP
        env.grid.horz_wall(1, 6, 9)
        env.grid.set(5, 6, Door("green"))  # a closed door in a wall ...
        env.grid.set(5, 5, Box("grey"))  # ... hides the box behind it

    _env, obs = scene(build)
    g = phi(obs)
    seen = {(g.node(i)["type"], g.node(i)["color"]) for i in range(1, g.num_nodes)}
    assert seen == {("door", "green")}


def test_open_and_closed_door_states():
    def build(env):
        env.agent_pos, env.agent_dir = (5, 9), UP
        env.grid.set(4, 8, Door("blue", is_open=True))
        env.grid.set(6, 8, Door("purple"))

    _env, obs = scene(build)
    g = phi(obs)
    states = {g.node(i)["color"]: g.node(i)["state"] for i in range(1, g.num_nodes)}
    assert states == {"blue": "open", "purple": "closed"}
    positions = {g.node(i)["color"]: g.node(i)["position"] for i in range(1, g.num_nodes)}
    assert positions == {"blue": (-1, 1), "purple": (1, 1)}
    # Both doors are diagonal to the agent: not adjacent to it, nor to each other.
    assert not any(rel == "adjacent" for rel, _, _ in g.edges())


def test_identities_stable_across_steps_and_only_for_visible_cells():
    env = ObjectViewWrapper(make_env(0))
    obs, _ = env.reset(seed=4)
    planner = PrivilegedPlanner(env)
    ids_by_object: dict[int, int] = {}
    base = env.unwrapped
    for _ in range(60):
        image, ids = obs["image"], obs["object_ids"]
        shown = np.isin(image[:, :, 0], [4, 5, 6, 7])
        shown[3, 6] = False
        assert np.array_equal(ids > 0, shown)
        i, j = np.nonzero(shown)
        xs, ys = view_to_world(base.agent_pos, base.agent_dir, i, j)
        for vi, vj, x, y in zip(i, j, xs, ys):
            obj = base.grid.get(int(x), int(y))
            assert obj.encode() == tuple(image[vi, vj])  # the mapping finds the right cell
            assert ids_by_object.setdefault(id(obj), int(ids[vi, vj])) == ids[vi, vj]
        if base.carrying is not None:
            assert ids_by_object.setdefault(id(base.carrying), int(obs["carried_id"])) == int(
                obs["carried_id"]
            )
        obs, _r, terminated, truncated, _ = env.step(planner.act())
        if terminated or truncated:
            break
    assert len(ids_by_object) >= 3


def test_phi_needs_identities():
    env = make_env(0)
    obs, _ = env.reset(seed=0)
    with pytest.raises(KeyError, match="ObjectViewWrapper"):
        phi(obs)


def _real_type_graphs(n: int = 40):
    env = ObjectViewWrapper(make_env(2))
    obs, _ = env.reset(seed=1)
    planner = PrivilegedPlanner(env)
    graphs = []
    for _ in range(n):
        graphs.append(psi(phi(obs)))
        obs, *_ = env.step(planner.act())
    return graphs


def test_collate_matches_torch_geometric_batch():
    graphs = _real_type_graphs()
    ours = collate(graphs).to_torch()
    theirs = Batch.from_data_list(
        [
            Data(
                x=torch.from_numpy(g.x),
                edge_index=torch.from_numpy(g.edge_index),
                edge_attr=torch.from_numpy(g.edge_attr),
            )
            for g in graphs
        ]
    )
    assert torch.equal(ours.x, theirs.x)
    assert torch.equal(ours.edge_index, theirs.edge_index)
    assert torch.equal(ours.edge_attr, theirs.edge_attr)
    assert torch.equal(ours.batch, theirs.batch)


def test_activation_batch_equals_one_activated_copy_per_candidate():
    for graph in _real_type_graphs(10):
        if graph.num_nodes < 2:
            continue
        candidates = np.arange(1, graph.num_nodes)
        fast = activation_batch(graph, candidates)
        slow = collate([graph.with_activation(int(c)) for c in candidates])
        assert fast.num_graphs == len(candidates)
        for name in ("x", "edge_attr", "batch"):
            assert np.array_equal(getattr(fast, name), getattr(slow, name)), name

        # Edge order may differ; the sets of (source, target, relation) must not.
        def triples(b):
            rel = b.edge_attr.argmax(axis=1)
            return sorted(zip(b.edge_index[0], b.edge_index[1], rel))

        assert triples(fast) == triples(slow)
        activated = fast.edge_attr[:, RELATIONS.index("activated")] == 1
        assert activated.sum() == len(candidates)


def _stacked(batches):
    """The activated copies of many graphs stacked as the recommender stacked them
    before :func:`activation_batches`: one concatenation per field, with offsets."""
    nodes = np.cumsum([0, *[b.x.shape[0] for b in batches[:-1]]])
    graphs = np.cumsum([0, *[b.num_graphs for b in batches[:-1]]])
    return (
        np.concatenate([b.x for b in batches]),
        np.concatenate([b.edge_index + o for b, o in zip(batches, nodes)], 1),
        np.concatenate([b.edge_attr for b in batches]),
        np.concatenate([b.batch + o for b, o in zip(batches, graphs)]),
    )


@pytest.mark.parametrize("colour", [False, True])
def test_activation_batches_are_the_stacked_activation_batches(colour: bool):
    rng = np.random.default_rng(2)
    graphs = _real_type_graphs(30)
    if colour:
        graphs = [with_colour_relation(g, rng.integers(0, 3, g.num_nodes)) for g in graphs]
    for start in range(0, 30, 7):
        chosen = graphs[start : start + 1 + start % 5]
        candidates = [rng.choice(g.num_nodes, 1 + rng.integers(g.num_nodes), False) for g in chosen]
        batch, sizes = activation_batches(chosen, candidates)
        expected = _stacked([activation_batch(g, c) for g, c in zip(chosen, candidates)])
        assert sizes == [len(c) for c in candidates]
        assert batch.num_graphs == sum(sizes)
        for got, want in zip((batch.x, batch.edge_index, batch.edge_attr, batch.batch), expected):
            assert got.dtype == want.dtype
            assert np.array_equal(got, want)
    graph = graphs[0]
    with pytest.raises(ValueError, match="candidates must be nodes"):
        activation_batches([graph, graph], [np.array([0]), np.array([graph.num_nodes])])
    with pytest.raises(ValueError, match="no candidate"):
        activation_batches([graph], [np.array([], dtype=np.int64)])


def test_activation_rejects_missing_nodes_and_loops_on_the_agent():
    graph = _real_type_graphs(1)[0]
    for missing in (-1, graph.num_nodes):
        with pytest.raises(ValueError):
            activation_batch(graph, [missing])
        with pytest.raises(ValueError):
            graph.with_activation(missing)
    # The agent itself is the explore option's candidate: an activated self-loop.
    explore = activation_batch(graph, [0])
    assert np.array_equal(explore.edge_index[:, -1], [0, 0])
    assert explore.edge_attr[-1, RELATIONS.index("activated")] == 1
    assert np.array_equal(explore.edge_index, graph.with_activation(0).edge_index)
