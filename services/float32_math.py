"""exp and log in float32 that LLVM vectorises, for the flow's and the filter's numba
loops. Numba has no vector exp or log without Intel's SVML, and a scalar libm call per
pixel stops a loop from vectorising: in the filter that call was most of the time.

Both reduce the argument with ln 2 split in two (Cody and Waite), so that k ln 2 is
exact in float32, and reach a float's exponent bits by bit casts, which vectorise (a
view of an int32 array as float32, the alternative, costs a store and a load a pixel).

fastmath={"contract"}: a multiply and the add that takes its product may be one fused
multiply-add (one rounding instead of two). Nothing else of fast-math: callers' caps
rely on comparisons with NaN and Inf being false, which "nnan"/"ninf" would let LLVM
drop.
"""
from __future__ import annotations

import numpy as np
from llvmlite import ir
from numba import njit
from numba.core import types
from numba.extending import intrinsic

_LN2_HI = np.float32(0.693145751953125)
_LN2_LO = np.float32(1.428606765330187e-06)
_INV_LN2 = np.float32(1.4426950408889634)
_EXP_LIMIT = np.float32(87.0)  # exp(−87) ≈ 1.6e-38, within 40% of the smallest normal float32 (1.2e-38)
_MANTISSA = np.int32(0x7FFFFF)
_ONE_BITS = np.int32(0x3F800000)  # 1.0f
_SQRT2_MANTISSA = np.int32(0x3504F3)  # the mantissa bits of sqrt(2)f


@intrinsic
def float32_from_bits(typingctx, bits):
    """The int32 `bits` read as a float32."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.FloatType())
    return types.float32(types.int32), codegen


@intrinsic
def bits_from_float32(typingctx, value):
    """The float32 `value`'s bits as an int32."""
    def codegen(context, builder, signature, args):
        return builder.bitcast(args[0], ir.IntType(32))
    return types.int32(types.float32), codegen


@njit(inline="always", fastmath={"contract"}, cache=True, error_model="numpy")
def exp_neg(d):
    """exp(−d) for d ≥ 0 to float32 precision (< 2e-7 relative), 0 for d ≥ 87 (where
    exp(−d) < 1.7e-38 is near the smallest normal float32 and nothing to any weight). Range reduction d = k ln 2 − r with k the nearest
    integer, |r| ≤ ln 2 / 2; exp(r) by its Taylor series to r⁷ (error < 1e-8),
    evaluated by Estrin's scheme, whose chain of dependent operations is three
    multiply-adds long where Horner's is seven (the vectorised loop waited on that
    chain); 2^−k written straight into a float's exponent bits."""
    limited = d < _EXP_LIMIT
    d = min(max(d, np.float32(0.0)), _EXP_LIMIT)
    k = np.floor(d * _INV_LN2 + np.float32(0.5))
    r = (k * _LN2_HI - d) + k * _LN2_LO
    r2 = r * r
    p01 = np.float32(1.0) + r
    p23 = np.float32(1.0 / 2.0) + np.float32(1.0 / 6.0) * r
    p45 = np.float32(1.0 / 24.0) + np.float32(1.0 / 120.0) * r
    p67 = np.float32(1.0 / 720.0) + np.float32(1.0 / 5040.0) * r
    p = (p01 + p23 * r2) + (p45 + p67 * r2) * (r2 * r2)
    return p * float32_from_bits((np.int32(127) - np.int32(k)) << np.int32(23)) if limited else np.float32(0.0)


@njit(inline="always", fastmath={"contract"}, cache=True, error_model="numpy")
def log_positive(x):
    """log(x) for a positive normal float32 to float32 rounding (within 1e-6 where
    |log x| < 1, 2e-7 relative elsewhere); +Inf gives log of the largest float32 (88.7), finite. x = 2^e m with
    m in [sqrt(1/2), sqrt(2)) (the exponent taken one up where the mantissa is above
    sqrt 2), and log m = 2 atanh(s) = 2 (s + s³/3 + s⁵/5 + s⁷/7 + s⁹/9 + ...),
    s = (m − 1) / (m + 1), |s| ≤ 0.172: the first five terms leave < 1e-9."""
    bits = bits_from_float32(x)
    mantissa = bits & _MANTISSA
    above = mantissa > _SQRT2_MANTISSA
    m = float32_from_bits(mantissa | (_ONE_BITS - (np.int32(above) << np.int32(23))))
    e = np.float32(((bits >> np.int32(23)) & np.int32(0xFF)) - np.int32(127) + np.int32(above))
    s = (m - np.float32(1.0)) / (m + np.float32(1.0))
    s2 = s * s
    s4 = s2 * s2
    series = (np.float32(1.0) + s2 * np.float32(1.0 / 3.0)) + s4 * (
        (np.float32(1.0 / 5.0) + s2 * np.float32(1.0 / 7.0)) + s4 * np.float32(1.0 / 9.0))
    return e * _LN2_HI + (np.float32(2.0) * s * series + e * _LN2_LO)
