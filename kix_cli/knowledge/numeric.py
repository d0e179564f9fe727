"""Elementwise kernels the numpy acting paths share (the skills' CNN, the numpy GATv2).

:func:`elu` is ``np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))`` bit for bit, in one
compiled pass. ``expm1`` is the costly part of an ELU: numpy's float32 loop calls the C
library's ``expm1f`` for every element (about 15 ns each here) and throws half away.
It was a tenth of an evaluation's acting time.

The kernel carries its own ``expm1f``: glibc's (the fdlibm algorithm, ``sysdeps/
ieee754/flt-32/s_expm1f.c``, built without FMA for x86-64; glibc 2.36 here), the same
float32 operations in the same order, written without branches, so
numba vectorises it: every range's result is computed and the element's own is
selected. The exponent step ``y * 2**k`` is a product of exact powers of two, which
equals glibc's exponent-field addition wherever the result stays normal (here, always:
``k >= -27``). Against numpy it agrees on all 2**32 float32 bit patterns on this
project's machines, at about 2.6 ns an element where calling ``expm1f`` took 11.

Another C library, or numpy's own vectorised ``expm1`` (some AVX-512 builds), may round
differently, so the first call compares the kernel with numpy on probe values (the
edges of the float32 range and of each of the algorithm's ranges, signed zeros, NaN, the
infinities and a spread of ordinary values) and keeps numpy's ELU if any bit differs.
``tests/test_performance.py`` checks the kernel against numpy.
"""

from __future__ import annotations

import numba
import numpy as np


def numpy_elu(x: np.ndarray) -> np.ndarray:
    """The reference ELU (alpha 1), in numpy operations."""
    return np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))


_F = np.float32
# glibc's expm1f constants (float32, as its source writes them)
_LN2_HI = _F(6.9313812256e-01)  # 0x3f317180
_LN2_LO = _F(9.0580006145e-06)  # 0x3717f7d1
_INVLN2 = _F(1.4426950216e00)  # 0x3fb8aa3b
_Q1, _Q2, _Q3 = _F(-3.3333335072e-02), _F(1.5873016091e-03), _F(-7.9365076090e-05)
_Q4, _Q5 = _F(4.0082177293e-06), _F(-2.0109921195e-07)


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _elu_float32(flat: np.ndarray, out: np.ndarray) -> None:
    one, half, zero = _F(1.0), _F(0.5), _F(0.0)
    bits = flat.view(np.uint32)
    for i in range(flat.size):
        v = flat[i]
        hx = bits[i] & 0x7FFFFFFF  # |v|'s bits, which pick glibc's ranges
        x = v if v < zero else _F(-1.0)  # any negative stand-in: v's own result is v
        # argument reduction: x = k ln2 + r, k = 0 below 0.5 ln2, -1 below 1.5 ln2
        kf = _INVLN2 * x - half
        kf = kf if kf > _F(-40.0) else _F(-40.0)  # bounded, so the cast is defined
        k = np.int32(kf)  # truncates, as C's (int) does
        k = np.int32(-1) if hx < 0x3F851592 else k
        k = np.int32(0) if hx <= 0x3EB17218 else k
        t = _F(k)
        hi = x - t * _LN2_HI  # exact; for k = 0 or -1 the same as glibc's special cases
        lo = t * _LN2_LO
        r = hi - lo
        c = (hi - r) - lo
        hfx = half * r
        hxs = r * hfx
        r1 = one + hxs * (_Q1 + hxs * (_Q2 + hxs * (_Q3 + hxs * (_Q4 + hxs * _Q5))))
        tt = _F(3.0) - r1 * hfx
        e = hxs * ((r1 - tt) / (_F(6.0) - r * tt))
        small = r - (r * e - hxs)  # k == 0
        e = r * (e - c) - c
        e = e - hxs
        minus_one = half * (r - e) - half  # k == -1
        n = -k  # k <= -2: (1 - (e - r)) * 2**k - 1, 2**k from n's bits
        scale = _F(0.5) if n & 1 else one
        scale = scale * (_F(0.25) if n & 2 else one)
        scale = scale * (_F(0.0625) if n & 4 else one)
        scale = scale * (_F(0.00390625) if n & 8 else one)
        scale = scale * (_F(1.52587890625e-05) if n & 16 else one)
        scale = scale * (_F(2.3283064365386963e-10) if n & 32 else one)
        result = (one - (e - r)) * scale - one
        result = minus_one if k == -1 else result
        result = small if k == 0 else result
        result = x if hx < 0x33000000 else result  # |x| < 2**-25: x itself
        result = _F(-1.0) if hx >= 0x4195B844 else result  # x <= -27 ln2, -inf too
        result = v if v > zero else result
        result = v + v if v != v else result  # NaN: glibc returns x + x
        out[i] = zero if v == zero else result  # np.minimum(-0.0, 0.0) is +0.0


def _probe_values() -> np.ndarray:
    rng = np.random.default_rng(0)
    spread = rng.standard_normal(4096).astype(np.float32) * np.float32(4.0)
    tiny = np.array([1e-38, 1e-40, 1e-45, 1e-8, 1e-4], dtype=np.float32)
    edges = np.array(
        [0.0, -0.0, np.nan, np.inf, -np.inf, -88.0, -87.3, -104.0, -1e30, 88.0, 1.0, -1.0],
        dtype=np.float32,
    )
    steps = -np.logspace(-30, 2, 2048, dtype=np.float64).astype(np.float32)
    # each side of each of glibc's range boundaries (2**-25, 0.5 ln2, 1.5 ln2, 27 ln2)
    bounds = np.array([0x33000000, 0x3EB17218, 0x3F851592, 0x4195B844], dtype=np.int64)
    near = (bounds[:, None] + np.arange(-64, 65)[None, :]).ravel().astype(np.uint32)
    boundaries = -near.view(np.float32)
    return np.concatenate([spread, tiny, -tiny, edges, steps, boundaries])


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
