"""The meta-policy pi_theta(. | G_K): a GATv2 network over type graphs.

As the paper specifies: two GATv2 layers with 4 heads of 16 dimensions (64 in all),
weights shared between source and target nodes (``share_weights=True``), the relation
one-hots as edge attributes, a global add pool as the graph readout, and fully
connected actor and critic heads. The actor scores every registered interaction
type, the critic gives one value per graph. torch is imported here only, so listing
commands stay fast; torch-geometric only where a test runs the reference layer
(:mod:`kix_cli.knowledge.gatv2` says why).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn

from kix_cli.knowledge.gatv2 import GATv2Layer, add_pool, reference_gatv2
from kix_cli.knowledge.gatv2_kernels import compiled_gatv2
from kix_cli.knowledge.graphs import ACTIVATED, CARRYING, RELATIONS, TYPE_FEATURES

META_ARCH = "kix-gatv2"


@dataclass
class MetaPolicyConfig:
    """Everything needed to rebuild the network; stored in every checkpoint."""

    interactions: list[str] = field(default_factory=list)
    """The interaction types the actor scores, in action-index order."""
    node_features: int = TYPE_FEATURES
    edge_features: int = len(RELATIONS)
    heads: int = 4
    head_dim: int = 16
    hidden: int = 64
    activation_score: bool = True
    """The actor also outputs a score for activating the object, and the recommender
    samples objects from these scores. False samples them from the critic's values
    (the paper's wording); that lets the value loss move the object distribution
    outside PPO's clipping (approx_kl of 1 to 9 per update on 1Dlhb)."""

    relation_features: bool = False
    """Append to each node's features how many edges of each relation enter and leave
    it. GATv2 uses edge attributes only to weigh attention, never in the messages, so
    without these a node hardly knows it is the carried or the activated object.
    False (what checkpoints without this key were trained with) keeps the plain type
    features."""

    history_features: bool = False
    """Each node also carries the agent's own record of this episode: how often each
    interaction failed and succeeded on that object (:func:`~kix_cli.knowledge.graphs.
    with_history`, beyond the paper). Without it a failed interaction leaves the graph
    as it was, so the meta-policy cannot tell its tenth try from its first. False (what
    checkpoints without this key were trained with) keeps the type features alone."""

    focus_readout: bool = False
    """The heads read the activated object's own node embedding beside the pooled
    graph (beyond the paper, whose readout is the pool alone). A sum over nodes
    hardly tells which of two doors is the activated one: the activated relation
    changes one term of the sum, and the change is nearly the same for either door,
    so "open the closed door" and "open the locked one" score alike. The two are
    layer-normalised: a sum over up to a dozen nodes saturates the heads' tanh
    layers, and a saturated layer cannot learn which door it sees. The heads also
    read the input features of the activated node and of the carried one (the
    target of the agent's ``carrying`` relation; zeros when its hands are empty):
    after two attention layers the embeddings of a red locked door and a blue closed
    one differ by little, the inputs by their colour and state. False (what
    checkpoints without this key were trained with) pools alone."""

    feasibility_head: bool = False
    """An auxiliary head: each interaction's chance of succeeding on the activated
    object, learnt from the outcomes of the agent's own attempts (the options
    framework's initiation set, beyond the paper). The recommender adds its log to
    the interaction's logit and the best one to the object's score, so the policy
    leans away from what its own experience says fails. Needs ``activation_score``.
    False (what checkpoints without this key were trained with) has no such head."""

    feasibility_object_bias: bool = True
    """With ``feasibility_head``, the best applicable interaction's log-chance is also
    added to the object's score. False keeps the head's bias on the interactions
    alone, so the object is chosen by the policy's own score: an agent whose skill
    always succeeds on some object (KIX-A's pickup swaps what it holds) is otherwise
    pulled to that object whatever it earns. True (what checkpoints without this key
    were trained with) biases both."""

    memory_features: bool = False
    """Type graphs carry remembered objects out of view as nodes, flagged by one more
    node feature after the type features (:mod:`kix_cli.knowledge.memory`, beyond the
    paper). False (what checkpoints without this key were trained with): no flag."""

    colour_relation: bool = False
    """Type graphs carry the ``same-colour`` relation between every two objects of one
    colour (:func:`~kix_cli.knowledge.graphs.with_colour_relation`, beyond the paper),
    so ``edge_features`` is one more than the paper's relations. What two objects
    look like, not what they are for. False (what checkpoints without this key were
    trained with): the paper's relations alone."""

    @property
    def history_width(self) -> int:
        """Node features the runner appends to each type graph (0 without history)."""
        return 2 * len(self.interactions) if self.history_features else 0

    @property
    def input_features(self) -> int:
        """Width of the first layer's node input."""
        extra = 2 * self.edge_features if self.relation_features else 0
        memory = 1 if self.memory_features else 0
        return self.node_features + memory + self.history_width + extra

    def to_dict(self) -> dict:
        return asdict(self)


def edge_width(colour_relation: bool) -> int:
    """Edge attributes of the type graphs: the paper's relations, and ``same-colour``
    with ``colour_relation``."""
    return len(RELATIONS) + int(colour_relation)


def _orthogonal(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class MetaPolicy(nn.Module):
    """GATv2 actor-critic; ``forward`` returns (logits (G, P [+1] [+P]), values (G,)).

    With ``activation_score`` column P is the object's activation score; with
    ``feasibility_head`` the P columns after it are the feasibility logits.
    """

    def __init__(self, config: MetaPolicyConfig) -> None:
        super().__init__()
        if not config.interactions:
            raise ValueError("the meta-policy needs at least one interaction type")
        self.config = config
        if config.feasibility_head and not config.activation_score:
            raise ValueError("the feasibility head needs activation_score")
        if config.edge_features != edge_width(config.colour_relation):
            raise ValueError(
                f"edge_features is {config.edge_features}; the type graphs have "
                f"{edge_width(config.colour_relation)} relations "
                f"(colour_relation={config.colour_relation})"
            )
        self.n_outputs = len(config.interactions) + int(config.activation_score)
        width = config.heads * config.head_dim
        common = {"heads": config.heads, "edge_dim": config.edge_features}
        self.gat1 = GATv2Layer(config.input_features, config.head_dim, **common)
        self.gat2 = GATv2Layer(width, config.head_dim, **common)
        gain = math.sqrt(2)
        readout = width
        if config.focus_readout:
            self.readout_norm = nn.LayerNorm(2 * width)
            readout = 2 * width + 2 * config.input_features
        self.actor = nn.Sequential(
            _orthogonal(nn.Linear(readout, config.hidden), gain),
            nn.Tanh(),
            _orthogonal(nn.Linear(config.hidden, self.n_outputs), 0.01),
        )
        self.critic = nn.Sequential(
            _orthogonal(nn.Linear(readout, config.hidden), gain),
            nn.Tanh(),
            _orthogonal(nn.Linear(config.hidden, 1), 1.0),
        )
        if config.feasibility_head:
            # Logits of P(success | activated graph, interaction), one per interaction;
            # their columns follow the actor's in forward's output.
            self.feasibility = nn.Sequential(
                _orthogonal(nn.Linear(readout, config.hidden), gain),
                nn.Tanh(),
                # A classifier's gain, not a policy's near-uniform start.
                _orthogonal(nn.Linear(config.hidden, len(config.interactions)), 1.0),
            )

    #: Compute each GATv2 layer with :func:`fused_gatv2` (the same function of the same
    #: parameters) instead of torch-geometric's ``GATv2Conv`` message passing. False
    #: runs that reference (it imports torch-geometric), which a test compares it with.
    fused: bool = True
    #: Run each fused layer's attention and its gradient in the numba kernels of
    #: :func:`~kix_cli.knowledge.gatv2_kernels.compiled_gatv2` (PPO's update on Task
    #: 0 a quarter to a third shorter); False computes it with torch operations
    #: (:func:`fused_gatv2`), which agree to float32 rounding (tested).
    compiled: bool = True

    def forward(
        self,
        x: torch.Tensor,
        edge_index: torch.Tensor,
        edge_attr: torch.Tensor,
        batch: torch.Tensor,
        num_graphs: int,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        if self.config.relation_features:
            x = torch.cat([x, *_relation_counts(x.shape[0], edge_index, edge_attr)], dim=1)
        if self.fused:
            edges = _with_mean_self_loops(x.shape[0], edge_index, edge_attr)
            # the kernels read CPU memory; a module moved to another device runs torch's
            layer = compiled_gatv2 if self.compiled and x.device.type == "cpu" else fused_gatv2
            h = nn.functional.elu(layer(self.gat1, x, *edges))
            h = nn.functional.elu(layer(self.gat2, h, *edges))
        else:
            h = nn.functional.elu(reference_gatv2(self.gat1, x, edge_index, edge_attr))
            h = nn.functional.elu(reference_gatv2(self.gat2, h, edge_index, edge_attr))
        pooled = add_pool(h, batch, size=num_graphs)
        if self.config.focus_readout:
            focus = _target_rows(h, edge_index, edge_attr, batch, num_graphs, ACTIVATED)
            pooled = torch.cat(
                [
                    self.readout_norm(torch.cat([pooled, focus], dim=1)),
                    _target_rows(x, edge_index, edge_attr, batch, num_graphs, ACTIVATED),
                    _target_rows(x, edge_index, edge_attr, batch, num_graphs, CARRYING),
                ],
                dim=1,
            )
        logits = self.actor(pooled)
        if self.config.feasibility_head:
            logits = torch.cat([logits, self.feasibility(pooled)], dim=1)
        return logits, self.critic(pooled).squeeze(-1)


def _target_rows(
    h: torch.Tensor,
    edge_index: torch.Tensor,
    edge_attr: torch.Tensor,
    batch: torch.Tensor,
    num_graphs: int,
    relation: int,
) -> torch.Tensor:
    """(G, width) the rows of ``h`` of each graph's node that ``relation``'s edge
    points to (the activated or the carried object; zeros in a graph with none)."""
    targets = edge_index[1][edge_attr[:, relation] > 0]
    return h.new_zeros(num_graphs, h.shape[1]).index_add(
        0, batch.index_select(0, targets), h.index_select(0, targets)
    )


def _with_mean_self_loops(
    nodes: int, edge_index: torch.Tensor, edge_attr: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(sources, targets, attributes) as ``GATv2Conv`` sees them: existing self-loops
    removed, then one per node whose attribute is the mean over its incoming edges
    (torch-geometric's ``fill_value="mean"``). Both layers share them."""
    keep = edge_index[0] != edge_index[1]
    src, dst, attr = edge_index[0][keep], edge_index[1][keep], edge_attr[keep]
    counts = torch.bincount(dst, minlength=nodes).clamp_(min=1).to(attr.dtype)
    loop_attr = attr.new_zeros(nodes, attr.shape[1]).index_add_(0, dst, attr) / counts[:, None]
    every = torch.arange(nodes, dtype=src.dtype)
    return torch.cat([src, every]), torch.cat([dst, every]), torch.cat([attr, loop_attr])


def fused_gatv2(
    conv: GATv2Layer, x: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, attr: torch.Tensor
) -> torch.Tensor:
    """``conv(x, edge_index, edge_attr)`` for the layout :class:`MetaPolicy` builds
    (shared weights, concatenated heads, edge attributes, no dropout), on edges that
    already carry their self-loops. On graphs this small torch-geometric's per-call
    Python dominates; this is a dozen tensor operations. Gathers use ``index_select``,
    whose backward is an ``index_add`` (plain indexing's is a slower ``index_put``).
    The softmax is torch-geometric's: shifted by the per-target maximum (no gradient
    through it), 1e-16 added to the denominator."""
    n, heads, dim = x.shape[0], conv.heads, conv.out_channels
    h = conv.lin_l(x)
    h_src = h.index_select(0, src).view(-1, heads, dim)
    h_dst = h.index_select(0, dst).view(-1, heads, dim)
    message = h_src + h_dst + conv.lin_edge(attr).view(-1, heads, dim)
    message = nn.functional.leaky_relu(message, conv.negative_slope)
    score = (message * conv.att).sum(-1)  # (edges, heads)
    with torch.no_grad():
        peak = score.new_full((n, heads), -math.inf)
        peak = peak.scatter_reduce_(0, dst[:, None].expand(-1, heads), score, "amax")
    weight = (score - peak.index_select(0, dst)).exp()
    total = score.new_zeros(n, heads).index_add_(0, dst, weight)
    alpha = weight / (total.index_select(0, dst) + 1e-16)
    weighted = (h_src * alpha[:, :, None]).view(-1, heads * dim)
    return h.new_zeros(n, heads * dim).index_add_(0, dst, weighted) + conv.bias


def _relation_counts(
    nodes: int, edge_index: torch.Tensor, edge_attr: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per node, the one-hot relation attributes summed over its incoming and over
    its outgoing edges."""
    incoming = edge_attr.new_zeros(nodes, edge_attr.shape[1]).index_add(0, edge_index[1], edge_attr)
    outgoing = edge_attr.new_zeros(nodes, edge_attr.shape[1]).index_add(0, edge_index[0], edge_attr)
    return incoming, outgoing
