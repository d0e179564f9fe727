"""Elementwise kernels the numpy acting paths share (the skills' CNN, the numpy GATv2).

:func:`elu` is ``np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))`` bit for bit, in one
compiled pass that calls ``expm1`` on the non-positive elements only. ``expm1`` is the
costly part of an ELU (about 18 ns an element in float32, where ``exp`` takes 2), and
numpy's version evaluates it for every element and throws half away; it was a tenth
of an evaluation's acting time.

Bit for bit, because the kernel calls the C library's ``expm1f``, which is what numpy's
float32 loop calls on most machines. Where numpy has a vectorised ``expm1`` of its own
(some AVX-512 builds), the two may round differently, so the first call compares the
kernel with numpy on probe values (the edges of the float32 range, signed zeros, NaN,
the infinities and a spread of ordinary values) and keeps numpy's ELU if any bit
differs. ``tests/test_performance.py`` checks the kernel against numpy.
"""

from __future__ import annotations

import math

import numba
import numpy as np


def numpy_elu(x: np.ndarray) -> np.ndarray:
    """The reference ELU (alpha 1), in numpy operations."""
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


@numba.njit(cache=True, nogil=True)
def _elu_float32(flat: np.ndarray, out: np.ndarray) -> None:
    zero = np.float32(0.0)
    for i in range(flat.size):
        v = flat[i]
        if v > zero:
            out[i] = v
        elif v < zero or v != v:  # negative or NaN: expm1 (np.minimum keeps a NaN)
            out[i] = math.expm1(v)
        else:  # a signed zero: np.minimum(-0.0, 0.0) is +0.0, and expm1(+0.0) too
            out[i] = zero


def _probe_values() -> np.ndarray:
    rng = np.random.default_rng(0)
    spread = rng.standard_normal(4096).astype(np.float32) * np.float32(4.0)
    tiny = np.array([1e-38, 1e-40, 1e-45, 1e-8, 1e-4], dtype=np.float32)
    edges = np.array(
        [0.0, -0.0, np.nan, np.inf, -np.inf, -88.0, -87.3, -104.0, -1e30, 88.0, 1.0, -1.0],
        dtype=np.float32,
    )
    steps = -np.logspace(-30, 2, 2048, dtype=np.float64).astype(np.float32)
    return np.concatenate([spread, tiny, -tiny, edges, steps])


_kernel_agrees: bool | None = None


def kernel_agrees() -> bool:
    """Does the compiled ELU give numpy's bits here? (Checked once, on probe values.)"""
    global _kernel_agrees
    if _kernel_agrees is None:
        probe = _probe_values()
        out = np.empty_like(probe)
        _elu_float32(probe, out)
        _kernel_agrees = bool(np.array_equal(out.view(np.int32), numpy_elu(probe).view(np.int32)))
    return _kernel_agrees


def elu(x: np.ndarray) -> np.ndarray:
    """ELU (alpha 1) of ``x``, bit for bit :func:`numpy_elu`, compiled where it can be."""
    if x.dtype != np.float32 or not x.flags.c_contiguous or not kernel_agrees():
        return numpy_elu(x)
    out = np.empty_like(x)
    _elu_float32(x.reshape(-1), out.reshape(-1))
    return out
