"""Elementwise kernels the numpy acting paths share (the skills' CNN, the numpy GATv2).

:func:`elu` is ``np.where(x > 0, x, np.expm1(np.minimum(x, 0.0)))`` with glibc's
``expm1f``, in one compiled pass, and gives the same bits on every machine. ``expm1``
is the costly part of an ELU: numpy's float32 loop calls the C library's ``expm1f``
for every element (about 15 ns each) and throws half away. It was a tenth of an
evaluation's acting time.

The kernel carries its own ``expm1f``: glibc's (the fdlibm algorithm, ``sysdeps/
ieee754/flt-32/s_expm1f.c``, built without FMA for x86-64; glibc 2.36 here), the same
float32 operations in the same order, written without branches, so
numba vectorises it: every range's result is computed and the element's own is
selected. The exponent step ``y * 2**k`` is a product of exact powers of two, which
equals glibc's exponent-field addition wherever the result stays normal (here, always:
``k >= -27``). It gives glibc's ``expm1f`` on all 2**32 float32 bit patterns, at about
2.6 ns an element where calling ``expm1f`` took 11.

numpy's own ``np.expm1`` is not the same everywhere: on a CPU with AVX-512 it runs
vectorised loops of its own (SVML), which round about a quarter of negative inputs
differently from glibc. Before, the ELU kept numpy's where the two differed, so the
same checkpoint and seeds played differently on such a machine (a 12,000-episode
evaluation gave other mean steps). Every float32 ELU now takes the kernel; other
dtypes take :func:`numpy_elu`. ``tests/test_performance.py`` holds the kernel to the C
library's ``expm1f`` itself (glibc on x86-64) and to numpy's where numpy calls it.
"""

from __future__ import annotations

import numba
import numpy as np


def numpy_elu(x: np.ndarray) -> np.ndarray:
    """The ELU (alpha 1) in numpy operations: :func:`elu`'s bits wherever numpy's
    ``expm1`` is the C library's (not in numpy's AVX-512 loops)."""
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


def elu(x: np.ndarray) -> np.ndarray:
    """ELU (alpha 1) of ``x``: float32 through the compiled kernel (glibc's ``expm1f``,
    the same bits on every machine), other dtypes through :func:`numpy_elu`."""
    if x.dtype != np.float32:
        return numpy_elu(x)
    x = np.ascontiguousarray(x)
    out = np.empty_like(x)
    _elu_float32(x.reshape(-1), out.reshape(-1))
    return out
