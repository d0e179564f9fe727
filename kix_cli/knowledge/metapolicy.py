"""The meta-policy pi_theta(. | G_K): a GATv2 network over type graphs.

As the paper specifies: two GATv2 layers with 4 heads of 16 dimensions (64 in all),
weights shared between source and target nodes (``share_weights=True``), the relation
one-hots as edge attributes, a global add pool as the graph readout, and fully
connected actor and critic heads. The actor scores every registered interaction
type, the critic gives one value per graph. torch and torch-geometric are imported
here only, so listing commands stay fast.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from torch import nn
from torch_geometric.nn import GATv2Conv, global_add_pool

from kix_cli.knowledge.graphs import RELATIONS, TYPE_FEATURES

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

    @property
    def input_features(self) -> int:
        """Width of the first layer's node input."""
        extra = 2 * self.edge_features if self.relation_features else 0
        return self.node_features + extra

    def to_dict(self) -> dict:
        return asdict(self)


def _orthogonal(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class MetaPolicy(nn.Module):
    """GATv2 actor-critic; ``forward`` returns (logits (G, P [+1]), values (G,)).

    With ``activation_score`` the last logit column is the object's activation score.
    """

    def __init__(self, config: MetaPolicyConfig) -> None:
        super().__init__()
        if not config.interactions:
            raise ValueError("the meta-policy needs at least one interaction type")
        self.config = config
        self.n_outputs = len(config.interactions) + int(config.activation_score)
        width = config.heads * config.head_dim
        common = {"heads": config.heads, "edge_dim": config.edge_features, "share_weights": True}
        self.gat1 = GATv2Conv(config.input_features, config.head_dim, **common)
        self.gat2 = GATv2Conv(width, config.head_dim, **common)
        gain = math.sqrt(2)
        self.actor = nn.Sequential(
            _orthogonal(nn.Linear(width, config.hidden), gain),
            nn.Tanh(),
            _orthogonal(nn.Linear(config.hidden, self.n_outputs), 0.01),
        )
        self.critic = nn.Sequential(
            _orthogonal(nn.Linear(width, config.hidden), gain),
            nn.Tanh(),
            _orthogonal(nn.Linear(config.hidden, 1), 1.0),
        )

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
        h = nn.functional.elu(self.gat1(x, edge_index, edge_attr))
        h = nn.functional.elu(self.gat2(h, edge_index, edge_attr))
        pooled = global_add_pool(h, batch, size=num_graphs)
        return self.actor(pooled), self.critic(pooled).squeeze(-1)


def _relation_counts(
    nodes: int, edge_index: torch.Tensor, edge_attr: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per node, the one-hot relation attributes summed over its incoming and over
    its outgoing edges."""
    incoming = edge_attr.new_zeros(nodes, edge_attr.shape[1]).index_add(0, edge_index[1], edge_attr)
    outgoing = edge_attr.new_zeros(nodes, edge_attr.shape[1]).index_add(0, edge_index[0], edge_attr)
    return incoming, outgoing
