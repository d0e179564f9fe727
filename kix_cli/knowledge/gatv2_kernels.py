"""The meta-policy's GATv2 attention as compiled kernels, forward and backward.

PPO re-evaluates every decision's activated copies through the torch module, and on
Task 0 that update was most of the meta stage: per minibatch a few thousand nodes and
about twice as many edges, where :func:`~kix_cli.knowledge.metapolicy.fused_gatv2`
materialises several (edges, heads, dim) tensors per layer (the messages, their leaky
ReLU, the weighted sources) and autograd as many again for their gradients.
:func:`compiled_gatv2` computes the same layer with one numba pass per stage over the
edges, and its gradient with two more, written out by hand (:class:`_GATv2Attention`):

- forward: per edge ``m = h[src] + h[dst] + attr @ W_edge.T``, its leaky ReLU (kept
  for the backward), the per-head score ``sum(leaky(m) * att)``; per target the
  softmax over its incoming edges, shifted by their largest score with 1e-16 added to
  the denominator, as torch-geometric's; ``out[dst] += alpha * h[src]``, plus the bias.
- backward: ``d alpha``, the softmax's Jacobian per target, then ``d m`` through the
  leaky ReLU into ``h`` (at both ends of every edge), ``att`` and ``W_edge``.

``lin_l`` (the shared source/target weights) stays a torch ``Linear`` before the
kernels, so its gradient (and the gradient into the layer below) is autograd's.

Not bit for bit :func:`fused_gatv2`: the kernels add in another order (per edge, one
after another, where torch's ``index_add_`` and matmuls block and vectorise), so
outputs and gradients agree to float32 rounding, which ``tests/test_learning.py``
checks on real graphs; ``tests/test_gatv2.py`` holds the hand-written backward to a
float64 ``gradcheck``. (The slope and the softmax's 1e-16 are Python floats, so those
products and sums are made in float64 and rounded as they are stored.) Acting does not
use them: :mod:`~kix_cli.knowledge.metapolicy_numpy` has its own kernels, held bit for
bit to its numpy reference.
"""

from __future__ import annotations

from typing import Any

import numba
import numpy as np
import torch


@numba.njit(cache=True, nogil=True)
def _attention_forward(
    h: np.ndarray,
    attr: np.ndarray,
    edge_weight_t: np.ndarray,
    att: np.ndarray,
    bias: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    slope: float,
    heads: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(out (N, C), alpha (E, H), leaky(m) (E, C)) of one layer, ``h = lin_l(x)``
    given; ``edge_weight_t`` is ``lin_edge.weight`` transposed, (relations, C)."""
    nodes, width = h.shape
    edges, relations = attr.shape
    dim = width // heads
    zero = np.zeros(1, h.dtype)[0]
    negative_slope = zero + slope
    activated = np.empty((edges, width), dtype=h.dtype)
    alpha = np.empty((edges, heads), dtype=h.dtype)
    peak = np.full((nodes, heads), -np.inf, dtype=h.dtype)
    for e in range(edges):
        s, t = src[e], dst[e]
        row = activated[e]
        for c in range(width):
            row[c] = zero
        for r in range(relations):  # the attributes are mostly one-hot: skip zeros
            a = attr[e, r]
            if a != 0:
                for c in range(width):
                    row[c] += a * edge_weight_t[r, c]
        for c in range(width):
            m = (h[s, c] + h[t, c]) + row[c]
            row[c] = m if m > 0 else negative_slope * m
        for k in range(heads):
            score = zero
            for c in range(k * dim, (k + 1) * dim):
                score += row[c] * att[c]
            alpha[e, k] = score
            if score > peak[t, k]:
                peak[t, k] = score
    total = np.zeros((nodes, heads), dtype=h.dtype)
    for e in range(edges):
        t = dst[e]
        for k in range(heads):
            weight = np.exp(alpha[e, k] - peak[t, k])
            alpha[e, k] = weight
            total[t, k] += weight
    tiny = zero + 1e-16
    out = np.zeros((nodes, width), dtype=h.dtype)
    for e in range(edges):
        s, t = src[e], dst[e]
        for k in range(heads):
            a = alpha[e, k] / (total[t, k] + tiny)
            alpha[e, k] = a
            for c in range(k * dim, (k + 1) * dim):
                out[t, c] += a * h[s, c]
    for i in range(nodes):
        for c in range(width):
            out[i, c] += bias[c]
    return out, alpha, activated


@numba.njit(cache=True, nogil=True)
def _attention_backward(
    grad: np.ndarray,
    h: np.ndarray,
    attr: np.ndarray,
    activated: np.ndarray,
    att: np.ndarray,
    alpha: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    slope: float,
    heads: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(d h (N, C), d edge_weight_t (relations, C), d att (C,)) from d out (N, C)."""
    nodes, width = h.shape
    edges, relations = attr.shape
    dim = width // heads
    zero = np.zeros(1, h.dtype)[0]
    negative_slope = zero + slope
    grad_h = np.zeros((nodes, width), dtype=h.dtype)
    # d alpha per edge, and per target sum(alpha * d alpha): the softmax's Jacobian
    grad_alpha = np.empty((edges, heads), dtype=h.dtype)
    expected = np.zeros((nodes, heads), dtype=h.dtype)
    for e in range(edges):
        s, t = src[e], dst[e]
        for k in range(heads):
            a = alpha[e, k]
            acc = zero
            for c in range(k * dim, (k + 1) * dim):
                acc += grad[t, c] * h[s, c]
                grad_h[s, c] += a * grad[t, c]
            grad_alpha[e, k] = acc
            expected[t, k] += a * acc
    grad_edge_t = np.zeros((relations, width), dtype=h.dtype)
    grad_att = np.zeros(width, dtype=h.dtype)
    grad_m = np.empty(width, dtype=h.dtype)
    for e in range(edges):
        s, t = src[e], dst[e]
        for k in range(heads):
            grad_score = alpha[e, k] * (grad_alpha[e, k] - expected[t, k])
            for c in range(k * dim, (k + 1) * dim):
                leaky = activated[e, c]
                grad_att[c] += grad_score * leaky
                g = grad_score * att[c]
                # leaky(m) > 0 exactly when m > 0 (a positive slope), as torch's
                # leaky_relu_backward tests the input
                grad_m[c] = g if leaky > 0 else g * negative_slope
        for c in range(width):
            grad_h[s, c] += grad_m[c]
            grad_h[t, c] += grad_m[c]
        for r in range(relations):
            a = attr[e, r]
            if a != 0:
                for c in range(width):
                    grad_edge_t[r, c] += a * grad_m[c]
    return grad_h, grad_edge_t, grad_att


class _GATv2Attention(torch.autograd.Function):
    """GATv2's attention and aggregation after ``lin_l``, with its gradient for
    ``h``, ``lin_edge.weight``, ``att`` and ``bias``."""

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        h: torch.Tensor,
        edge_weight: torch.Tensor,
        att: torch.Tensor,
        bias: torch.Tensor,
        attr: torch.Tensor,
        src: torch.Tensor,
        dst: torch.Tensor,
        slope: float,
        heads: int,
    ) -> torch.Tensor:
        h_np = h.detach().contiguous().numpy()
        attr_np = attr.detach().to(h.dtype).contiguous().numpy()
        att_np = att.detach().reshape(-1).contiguous().numpy()
        src_np, dst_np = src.contiguous().numpy(), dst.contiguous().numpy()
        out, alpha, activated = _attention_forward(
            h_np,
            attr_np,
            np.ascontiguousarray(edge_weight.detach().numpy().T),
            att_np,
            bias.detach().contiguous().numpy(),
            src_np,
            dst_np,
            slope,
            heads,
        )
        ctx.arrays = (h_np, attr_np, activated, att_np, alpha, src_np, dst_np)
        ctx.slope, ctx.heads, ctx.att_shape = slope, heads, att.shape
        return torch.from_numpy(out)

    @staticmethod
    def backward(ctx: Any, grad: torch.Tensor) -> tuple[Any, ...]:  # type: ignore[override]
        h_np, attr_np, activated, att_np, alpha, src_np, dst_np = ctx.arrays
        grad_np = grad.detach().contiguous().numpy()
        grad_h, grad_edge_t, grad_att = _attention_backward(
            grad_np, h_np, attr_np, activated, att_np, alpha, src_np, dst_np, ctx.slope, ctx.heads
        )
        return (
            torch.from_numpy(grad_h),
            torch.from_numpy(np.ascontiguousarray(grad_edge_t.T)),
            torch.from_numpy(grad_att).view(ctx.att_shape),
            grad.sum(0),
            None,
            None,
            None,
            None,
            None,
        )


def compiled_gatv2(
    conv: Any, x: torch.Tensor, src: torch.Tensor, dst: torch.Tensor, attr: torch.Tensor
) -> torch.Tensor:
    """:func:`~kix_cli.knowledge.metapolicy.fused_gatv2`'s layer (edges carrying
    their self-loops) with the attention in the kernels above."""
    return _GATv2Attention.apply(
        conv.lin_l(x),
        conv.lin_edge.weight,
        conv.att,
        conv.bias,
        attr,
        src,
        dst,
        float(conv.negative_slope),
        int(conv.heads),
    )
