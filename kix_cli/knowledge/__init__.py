"""Knowledge level: the partial view with identities, Φ (instance graph) and Ψ (type graph)."""

from kix_cli.knowledge.graphs import (
    COLORS,
    NODE_TYPES,
    RELATIONS,
    STATES,
    TYPE_FEATURES,
    GraphBatch,
    InstanceGraph,
    TypeGraph,
    activation_batch,
    activation_batches,
    collate,
    phi,
    psi,
    with_colour_relation,
)
from kix_cli.knowledge.view import ObjectViewWrapper, view_to_world

__all__ = [
    "COLORS",
    "NODE_TYPES",
    "RELATIONS",
    "STATES",
    "TYPE_FEATURES",
    "GraphBatch",
    "InstanceGraph",
    "ObjectViewWrapper",
    "TypeGraph",
    "activation_batch",
    "activation_batches",
    "collate",
    "phi",
    "psi",
    "view_to_world",
    "with_colour_relation",
]
