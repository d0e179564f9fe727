"""The meta-policy's forward pass in numpy, for acting (no gradients).

A recommendation scores a handful of small activated type graphs, where torch and
torch-geometric spend most of the time in per-operator overhead (about 4 ms a call,
the largest part of a rollout tick on Task 0). :class:`NumpyMetaPolicy` computes the
same function from the module's parameters, read in place so an optimiser step is
seen at once: GATv2 with shared source/target weights, self-loops whose attributes
are the mean of the node's incoming edge attributes (torch-geometric's
``fill_value="mean"``, after removing existing self-loops), leaky-ReLU attention
with a softmax over each target's incoming edges, ELU, global add pool and the tanh
actor and critic heads. PPO's re-evaluation keeps the torch module. A test checks
both agree to float32 rounding on real graphs.

Sums over edges (a node's incoming messages, the self-loops' mean attribute, the
pool, the focus rows) add each term to its segment's total one after another in edge
order, the very additions ``np.add.at`` makes, so the result is bit for bit
``np.add.at``'s (a test checks), at a fraction of its cost; ``np.add.reduceat`` and a
one-hot matmul add in another order (pairwise, or BLAS's blocks) and so round
differently. Between its two matmuls (numpy's, BLAS) each GATv2 layer runs as numba
kernels (``compiled``, the default) that make the numpy operations' float32
additions and products in the same order, numpy's pairwise sum of a row included;
the exponentials stay numpy's. ``compiled = False`` runs the numpy operations
(:class:`Segments` sums), and the tests hold the two to the same bits. Both take the
ELU of :func:`~kix_cli.knowledge.numeric.elu`, which gives the same bits on every
machine.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
from torch import nn

from kix_cli.knowledge.graphs import ACTIVATED, CARRYING
from kix_cli.knowledge.numeric import elu


def compatible(module: Any) -> bool:
    """Is this the MetaPolicy layout the numpy pass implements?"""
    from kix_cli.knowledge.gatv2 import GATv2Layer
    from kix_cli.knowledge.metapolicy import MetaPolicy

    if type(module) is not MetaPolicy:
        return False
    # GATv2Layer has one layout (shared weights, concatenated heads, mean-filled
    # self-loops, edge attributes, a bias, no dropout, no residual): this one.
    if not all(type(conv) is GATv2Layer for conv in (module.gat1, module.gat2)):
        return False
    heads = [module.actor, module.critic]
    if module.config.feasibility_head:
        heads.append(module.feasibility)
    return all(type(head[1]) is nn.Tanh and len(head) == 3 for head in heads)


def _target_rows(
    h: np.ndarray,
    edge_index: np.ndarray,
    edge_attr: np.ndarray,
    batch: np.ndarray,
    num_graphs: int,
    relation: int,
) -> np.ndarray:
    """The rows of ``h`` that each graph's ``relation`` edge points to (zeros: none)."""
    targets = edge_index[1][edge_attr[:, relation] > 0]
    return Segments(batch[targets], num_graphs).sum(h[targets].astype(np.float32, copy=False))


@numba.njit(cache=True, nogil=True)
def _add_in_order(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """``out[index[j]] += values[j]`` for j = 0, 1, ...: ``np.add.at``'s additions,
    one by one, in its order (no fastmath, so none is reordered or fused)."""
    out = np.zeros((n, values.shape[1]), dtype=values.dtype)
    for j in range(index.shape[0]):
        row = index[j]
        for k in range(values.shape[1]):
            out[row, k] += values[j, k]
    return out


@numba.njit(cache=True, nogil=True)
def _shifted_scores(
    h: np.ndarray,
    edge: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    att: np.ndarray,
    slope: np.float32,
    starts: np.ndarray,
) -> np.ndarray:
    """(E, H) each edge's attention score less its target's largest: the numpy
    layer's ``m = h[src] + h[dst] + edge``, leaky ReLU, ``(m * att).sum(-1)`` and
    ``score - peak[dst]``, the same float32 operations in the same order, without
    the (E, H, D) temporaries. ``starts``: each target's first edge (edges sorted by
    target, one run each).

    An edge's products ``m * att`` are made for all heads in one loop over their
    ``H * D`` contiguous values (which LLVM vectorises), then each head's row is summed
    as numpy sums a contiguous float32 row, pairwise: below 8 terms one after
    another; up to 128, eight running sums (term i into sum i % 8) joined as
    ((0+1)+(2+3))+((4+5)+(6+7)), then the rest. The eight sums are eight local
    values, kept in registers."""
    edges, heads, dim = edge.shape
    width = heads * dim
    h_rows = h.reshape((h.shape[0], width))
    edge_rows = edge.reshape((edges, width))
    weights = att.reshape(width)
    score = np.empty((edges, heads), dtype=np.float32)
    products = np.empty(width, dtype=np.float32)
    full = dim - (dim % 8)
    for e in range(edges):
        hs, hd, he = h_rows[src[e]], h_rows[dst[e]], edge_rows[e]
        for i in range(width):
            v = (hs[i] + hd[i]) + he[i]
            v = v if v > 0 else slope * v
            products[i] = v * weights[i]
        for k in range(heads):
            o = k * dim  # this head's products start here (indexed: a view costs 1.25x)
            if dim < 8:
                total = np.float32(-0.0)
                for i in range(o, o + dim):
                    total += products[i]
            else:
                s0, s1, s2, s3 = products[o], products[o + 1], products[o + 2], products[o + 3]
                s4, s5, s6, s7 = products[o + 4], products[o + 5], products[o + 6], products[o + 7]
                for b in range(o + 8, o + full, 8):
                    s0, s1, s2, s3 = (
                        s0 + products[b], s1 + products[b + 1],
                        s2 + products[b + 2], s3 + products[b + 3],
                    )  # fmt: skip
                    s4, s5, s6, s7 = (
                        s4 + products[b + 4], s5 + products[b + 5],
                        s6 + products[b + 6], s7 + products[b + 7],
                    )  # fmt: skip
                total = ((s0 + s1) + (s2 + s3)) + ((s4 + s5) + (s6 + s7))
                for i in range(o + full, o + dim):
                    total += products[i]
            score[e, k] = total
    nodes = starts.shape[0]
    for t in range(nodes):
        first = starts[t]
        last = starts[t + 1] if t + 1 < nodes else edges
        for k in range(heads):
            peak = score[first, k]
            for e in range(first + 1, last):
                if score[e, k] > peak:
                    peak = score[e, k]
            for e in range(first, last):
                score[e, k] = score[e, k] - peak
    return score


@numba.njit(cache=True, nogil=True)
def _attend(
    weight: np.ndarray, h: np.ndarray, src: np.ndarray, dst: np.ndarray, bias: np.ndarray
) -> np.ndarray:
    """(N, H * D) the numpy layer's softmax and aggregation: ``total`` summed per
    target in edge order, ``alpha = weight / (total[dst] + 1e-16)`` (all edges' first,
    in one loop), then ``h[src] * alpha`` summed per target in edge order, plus the
    bias."""
    edges, heads = weight.shape
    nodes, _, dim = h.shape
    total = np.zeros((nodes, heads), dtype=np.float32)
    for e in range(edges):
        for k in range(heads):
            total[dst[e], k] += weight[e, k]
    tiny = np.float32(1e-16)
    alpha = np.empty((edges, heads), dtype=np.float32)
    for e in range(edges):
        d = dst[e]
        for k in range(heads):
            alpha[e, k] = weight[e, k] / (total[d, k] + tiny)
    out = np.zeros((nodes, heads, dim), dtype=np.float32)
    for e in range(edges):
        s, d = src[e], dst[e]
        for k in range(heads):
            a = alpha[e, k]
            for j in range(dim):
                out[d, k, j] += h[s, k, j] * a
    flat = out.reshape((nodes, heads * dim))
    for i in range(nodes):
        for c in range(heads * dim):
            flat[i, c] = flat[i, c] + bias[c]
    return flat


@numba.njit(cache=True, nogil=True)
def _with_self_loops(
    src: np.ndarray, dst: np.ndarray, attr: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The numpy path's edges after ``remove_self_loops`` and one self-loop per node
    whose attribute is the mean of its incoming ones (summed in edge order, divided
    in float32), stably sorted by target: each node's edges in their order, its
    self-loop last. Also each target's first edge."""
    edges, width = attr.shape
    count = np.zeros(n, dtype=np.int64)
    loop_attr = np.zeros((n, width), dtype=np.float32)
    for e in range(edges):
        if src[e] != dst[e]:
            t = dst[e]
            count[t] += 1
            for r in range(width):
                loop_attr[t, r] += attr[e, r]
    for t in range(n):
        divisor = np.float32(max(count[t], 1))
        for r in range(width):
            loop_attr[t, r] = loop_attr[t, r] / divisor
    starts = np.empty(n, dtype=np.int64)
    total = 0
    for t in range(n):
        starts[t] = total
        total += count[t] + 1
    out_src = np.empty(total, dtype=src.dtype)
    out_dst = np.empty(total, dtype=dst.dtype)
    out_attr = np.empty((total, width), dtype=np.float32)
    fill = starts.copy()
    for e in range(edges):
        if src[e] != dst[e]:
            t = dst[e]
            j = fill[t]
            fill[t] += 1
            out_src[j] = src[e]
            out_dst[j] = t
            for r in range(width):
                out_attr[j, r] = attr[e, r]
    for t in range(n):
        j = fill[t]
        out_src[j] = t
        out_dst[j] = t
        for r in range(width):
            out_attr[j, r] = loop_attr[t, r]
    return out_src, out_dst, out_attr, starts


@numba.njit(cache=True, nogil=True)
def _focus_rows(
    h: np.ndarray, dst: np.ndarray, attr: np.ndarray, relation: int, batch: np.ndarray, graphs: int
) -> np.ndarray:
    """:func:`_target_rows` in one loop: per graph, the rows of ``h`` its ``relation``
    edges point to, summed in edge order."""
    out = np.zeros((graphs, h.shape[1]), dtype=np.float32)
    for e in range(dst.shape[0]):
        if attr[e, relation] > 0:
            t = dst[e]
            g = batch[t]
            for c in range(h.shape[1]):
                out[g, c] += h[t, c]
    return out


class Segments:
    """Terms grouped by ``index`` into ``n`` segments; :meth:`sum` sums each segment's
    terms from zero in their order, exactly as ``np.add.at(out, index, values)`` does."""

    def __init__(self, index: np.ndarray, n: int) -> None:
        self.index = index
        self.n = n
        self.count = len(index)
        self.counts = np.bincount(index, minlength=n)

    def sum(self, values: np.ndarray) -> np.ndarray:
        """``out[i] = sum of values[j] over j with index[j] == i``, in ``np.add.at``'s order."""
        trailing = values.shape[1:]
        flat = values.reshape(len(values), int(np.prod(trailing)))
        return _add_in_order(self.index, flat, self.n).reshape((self.n, *trailing))


def _segment_sum(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """``Segments(index, n).sum(values)`` for (rows, width) float32 ``values``: the
    kernel alone, without the segment counts and the reshapes (a third of a small
    forward pass went to them)."""
    if values.ndim != 2 or values.dtype != np.float32:
        return Segments(index, n).sum(values)
    return _add_in_order(index, np.ascontiguousarray(values), n)


def _with_self_loops_numpy(
    src: np.ndarray, dst: np.ndarray, attr: np.ndarray, n: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Segments, np.ndarray]:
    """:func:`_with_self_loops` in numpy operations (and the targets' segments)."""
    # remove_self_loops, then one self-loop per node with the mean incoming attribute
    keep = src != dst
    src, dst, attr = src[keep], dst[keep], attr[keep]
    into = Segments(dst, n)
    loop_attr = into.sum(attr)
    loop_attr /= np.maximum(into.counts.astype(np.float32), 1.0)[:, None]
    nodes = np.arange(n)
    src = np.concatenate([src, nodes])
    dst = np.concatenate([dst, nodes])
    attr = np.concatenate([attr, loop_attr])
    # Sorted by target (stably: each node's edges in their order, its self-loop
    # last, the order np.add.at summed them in), so a target's edges are one run.
    order = np.argsort(dst, kind="stable")
    src, dst, attr = src[order], dst[order], attr[order]
    targets = Segments(dst, n)
    starts = np.cumsum(targets.counts) - targets.counts
    return src, dst, attr, targets, starts


class NumpyMetaPolicy:
    """``(x, edge_index, edge_attr, batch, num_graphs) -> (logits, values)`` in numpy."""

    #: Compute the layers' attention and aggregation with the numba kernels (the same
    #: float32 operations in the same order); False runs them as numpy operations.
    compiled: bool = True

    def __init__(self, module: Any) -> None:
        self.module = module
        self.config = module.config
        self._params = dict(module.named_parameters())
        self._ptrs: tuple[int, ...] = ()
        self._arrays: dict[str, np.ndarray] = {}

    def _weights(self) -> dict[str, np.ndarray]:
        ptrs = tuple(p.data_ptr() for p in self._params.values())
        if ptrs != self._ptrs:  # storage replaced (param.data = ...): new views
            self._arrays = {k: p.detach().numpy() for k, p in self._params.items()}
            self._ptrs = ptrs
        return self._arrays

    def _target_rows(
        self,
        h: np.ndarray,
        edge_index: np.ndarray,
        edge_attr: np.ndarray,
        batch: np.ndarray,
        num_graphs: int,
        relation: int,
    ) -> np.ndarray:
        if not self.compiled:
            return _target_rows(h, edge_index, edge_attr, batch, num_graphs, relation)
        return _focus_rows(h, edge_index[1], edge_attr, relation, batch, num_graphs)

    def _gat(
        self,
        w: dict[str, np.ndarray],
        name: str,
        x: np.ndarray,
        src: np.ndarray,
        dst: np.ndarray,
        attr: np.ndarray,
        slope: float,
        incoming: Segments | None,
        starts: np.ndarray,
    ) -> np.ndarray:
        """One GATv2 layer; ``incoming`` groups the edges by target (None: the compiled
        kernels, which read ``starts`` alone), ``starts`` are
        each target's first edge (the edges are sorted by target: every node has one,
        its self-loop)."""
        heads, dim = self.config.heads, self.config.head_dim
        n = x.shape[0]
        h = (x @ w[f"{name}.lin_l.weight"].T + w[f"{name}.lin_l.bias"]).reshape(n, heads, dim)
        edge = (attr @ w[f"{name}.lin_edge.weight"].T).reshape(-1, heads, dim)
        if incoming is not None:  # the numpy path
            return self._gat_numpy(w, name, h, edge, src, dst, slope, incoming, starts)
        att = w[f"{name}.att"].reshape(heads, dim)
        shifted = _shifted_scores(h, edge, src, dst, att, np.float32(slope), starts)
        # exp stays numpy's (its float32 exp rounds as no libm call is promised to)
        return _attend(np.exp(shifted), h, src, dst, w[f"{name}.bias"])

    def _gat_numpy(
        self,
        w: dict[str, np.ndarray],
        name: str,
        h: np.ndarray,
        edge: np.ndarray,
        src: np.ndarray,
        dst: np.ndarray,
        slope: float,
        incoming: Segments,
        starts: np.ndarray,
    ) -> np.ndarray:
        """The layer after its two matmuls in numpy operations: the reference the
        compiled kernels equal bit for bit (``tests/test_performance.py``)."""
        heads, dim = self.config.heads, self.config.head_dim
        n = h.shape[0]
        m = h[src] + h[dst] + edge
        m = np.where(m > 0, m, slope * m)
        score = (m * w[f"{name}.att"].reshape(1, heads, dim)).sum(-1)  # (E, H)
        peak = np.maximum.reduceat(score, starts, axis=0)  # a maximum, in any order
        e = np.exp(score - peak[dst])
        total = incoming.sum(e)
        alpha = e / (total[dst] + 1e-16)  # torch-geometric's softmax adds the same 1e-16
        out = incoming.sum(h[src] * alpha[:, :, None])
        return out.reshape(n, heads * dim) + w[f"{name}.bias"]

    def __call__(
        self,
        x: np.ndarray,
        edge_index: np.ndarray,
        edge_attr: np.ndarray,
        batch: np.ndarray,
        num_graphs: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        w = self._weights()
        n = x.shape[0]
        src, dst = edge_index[0], edge_index[1]
        attr = edge_attr.astype(np.float32, copy=False)
        if self.config.relation_features:
            incoming = _segment_sum(dst, attr, n)
            outgoing = _segment_sum(src, attr, n)
            x = np.concatenate([x, incoming, outgoing], axis=1)
        targets: Segments | None = None  # the numpy layer's sums; the kernels need none
        if self.compiled:
            src, dst, attr, starts = _with_self_loops(src, dst, attr, n)
        else:
            src, dst, attr, targets, starts = _with_self_loops_numpy(src, dst, attr, n)
        slope1 = float(self.module.gat1.negative_slope)
        slope2 = float(self.module.gat2.negative_slope)
        x = x.astype(np.float32, copy=False)
        h = elu(self._gat(w, "gat1", x, src, dst, attr, slope1, targets, starts))
        h = elu(self._gat(w, "gat2", h, src, dst, attr, slope2, targets, starts))
        pooled = _segment_sum(batch, h, num_graphs)
        if self.config.focus_readout:
            focus = self._target_rows(h, edge_index, edge_attr, batch, num_graphs, ACTIVATED)
            joined = np.concatenate([pooled, focus], axis=1)
            mean = joined.mean(axis=1, keepdims=True)
            var = ((joined - mean) ** 2).mean(axis=1, keepdims=True)
            eps = self.module.readout_norm.eps
            joined = (joined - mean) / np.sqrt(var + eps)
            joined = joined * w["readout_norm.weight"] + w["readout_norm.bias"]
            pooled = np.concatenate(
                [
                    joined,
                    self._target_rows(x, edge_index, edge_attr, batch, num_graphs, ACTIVATED),
                    self._target_rows(x, edge_index, edge_attr, batch, num_graphs, CARRYING),
                ],
                axis=1,
            )
        a = np.tanh(pooled @ w["actor.0.weight"].T + w["actor.0.bias"])
        logits = a @ w["actor.2.weight"].T + w["actor.2.bias"]
        if self.config.feasibility_head:
            f = np.tanh(pooled @ w["feasibility.0.weight"].T + w["feasibility.0.bias"])
            feasible = f @ w["feasibility.2.weight"].T + w["feasibility.2.bias"]
            logits = np.concatenate([logits, feasible], axis=1)
        c = np.tanh(pooled @ w["critic.0.weight"].T + w["critic.0.bias"])
        values = (c @ w["critic.2.weight"].T + w["critic.2.bias"])[:, 0]
        return logits, values
