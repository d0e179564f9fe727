"""The meta-policy's GATv2 layers, without importing torch-geometric.

:class:`GATv2Layer` holds the parameters of torch-geometric's ``GATv2Conv`` in the
layout :class:`~kix_cli.knowledge.metapolicy.MetaPolicy` uses (shared source and
target weights, concatenated heads, edge attributes, no dropout, no residual):
the same names, shapes and initial values, drawn from torch's generator in the same
order, so checkpoints load either way and a seed builds the same network.
:func:`~kix_cli.knowledge.metapolicy.fused_gatv2` computes the layer; it has no
``forward`` of its own, so there is one implementation to keep right.

Why not ``GATv2Conv`` itself: ``import torch_geometric`` imports ``torch._dynamo``
and costs about 3 CPU-seconds, more than torch itself, at the start of every
``kix`` command that builds a meta-policy. torch-geometric stays the reference:
:func:`reference_gatv2` runs its ``GATv2Conv`` on a layer's parameters (with
gradients), and the tests compare the two.
"""

from __future__ import annotations

import math
from functools import cache

import torch
from torch import nn


def _glorot(value: torch.Tensor) -> None:
    """torch-geometric's ``inits.glorot``."""
    bound = math.sqrt(6.0 / (value.size(-2) + value.size(-1)))
    value.data.uniform_(-bound, bound)


def _uniform(fan_in: int, value: torch.Tensor) -> None:
    """torch-geometric's ``inits.uniform`` (its Linear's default bias init)."""
    bound = 1.0 / math.sqrt(fan_in)
    value.data.uniform_(-bound, bound)


class GlorotLinear(nn.Module):
    """torch-geometric's ``Linear`` with ``weight_initializer="glorot"``: ``F.linear``
    over ``weight`` (out, in) and ``bias`` (out,) when it has one."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.weight = nn.Parameter(torch.empty(out_channels, in_channels))
        if bias:
            self.bias: nn.Parameter | None = nn.Parameter(torch.empty(out_channels))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        _glorot(self.weight)
        if self.bias is not None:
            _uniform(self.in_channels, self.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return nn.functional.linear(x, self.weight, self.bias)


class GATv2Layer(nn.Module):
    """The parameters of ``GATv2Conv(in_channels, out_channels, heads=heads,
    edge_dim=edge_dim, share_weights=True)``: ``lin_l`` (also registered as
    ``lin_r``, as torch-geometric shares it), ``lin_edge``, ``att`` and ``bias``."""

    negative_slope = 0.2  # GATv2Conv's default, which MetaPolicy keeps

    def __init__(self, in_channels: int, out_channels: int, heads: int, edge_dim: int) -> None:
        super().__init__()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.heads = heads
        self.edge_dim = edge_dim
        width = heads * out_channels
        # Built, then reset, in GATv2Conv's order: each draw takes the same values.
        self.lin_l = GlorotLinear(in_channels, width)
        self.lin_r = self.lin_l
        self.att = nn.Parameter(torch.empty(1, heads, out_channels))
        self.lin_edge = GlorotLinear(edge_dim, width, bias=False)
        self.bias = nn.Parameter(torch.empty(width))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        self.lin_l.reset_parameters()
        self.lin_r.reset_parameters()  # the same module again, as GATv2Conv does
        self.lin_edge.reset_parameters()
        _glorot(self.att)
        nn.init.zeros_(self.bias)


@cache
def _reference_conv(in_channels: int, out_channels: int, heads: int, edge_dim: int) -> nn.Module:
    from torch_geometric.nn import GATv2Conv

    # Built under a forked generator: the template's own draws must not move torch's.
    with torch.random.fork_rng(devices=[]):
        return GATv2Conv(
            in_channels, out_channels, heads=heads, edge_dim=edge_dim, share_weights=True
        )


def reference_gatv2(
    layer: GATv2Layer, x: torch.Tensor, edge_index: torch.Tensor, edge_attr: torch.Tensor
) -> torch.Tensor:
    """torch-geometric's ``GATv2Conv`` forward on ``layer``'s parameters (gradients
    flow to them): the reference :func:`fused_gatv2` is tested against."""
    conv = _reference_conv(layer.in_channels, layer.out_channels, layer.heads, layer.edge_dim)
    parameters = dict(layer.named_parameters())
    return torch.func.functional_call(conv, parameters, (x, edge_index, edge_attr))


def add_pool(h: torch.Tensor, batch: torch.Tensor, size: int) -> torch.Tensor:
    """(size, width) the rows of ``h`` summed per graph: torch-geometric's
    ``global_add_pool``, the same ``scatter_add_``."""
    index = batch.view(-1, 1).expand_as(h)
    return h.new_zeros(size, h.shape[1]).scatter_add_(0, index, h)
