"""The variances the joint NL-means compares pixels with (seed-notes §4), made robust
to fireflies.

A pixel's sample variance of the mean is unbiased but, at a few spp, nearly useless
as a per-pixel number: from 2 samples it has one degree of freedom, and a pixel with
one caustic sample X among n has Var ≈ (X/n)², exactly its own excess over its
neighbours. Used for a candidate q, that variance makes Δ² ≈ 1/k_c² at the firefly
and d_c² ≈ 0.1 over the patch, so every neighbour accepts it (w ≈ 0.9) and the
firefly is spread over the window instead of removed.

So the filter uses two variances, as RKZ12/RMZ13 smooth theirs:

- pooled: the sample variance averaged over a neighbourhood (Gaussian, σ = 5 px),
  weighted by how alike the pixels' brightness is (the 3x3 median of the luminance,
  which fireflies do not move, compared in log space), so that it does not leak
  across the edge of a light or a shadow, and with pixels far brighter than their
  own median weighed down (OUTLIER_RANGE). What is averaged is the variance relative
  to the square of each pixel's brightness, scaled back by the pixel's own: Monte
  Carlo noise grows with the signal, and a dark pixel beside brighter ones keeps a
  darker pixel's noise. (The variance averaged as it is cost 15% relMSE on the
  synthetic frames of `bench filter`, whose variance is exact and ∝ value²; on
  cornell-glass it was 15% better at 2 and 8 spp, within 5% elsewhere.)
  This estimates what the noise of a pixel there is, from ~80 pixels' samples
  instead of one pixel's. A candidate is judged by it: a firefly is then many pooled
  standard deviations away from its neighbours and gets almost no weight.
- for the centre p, its own sample variance where that is larger than the pooled
  one: a firefly as centre says of itself that it is mostly noise, so it accepts its
  neighbours and is replaced by their mean.

Fireflies of the neighbouring frames are replaced by their median before the warp
(`without_fireflies`). The energy of the rejected fireflies is lost: a bias, darker
by a few percent where caustic fireflies carry real light (README, "bench
tradeoff"). Putting it back as a smooth gain (the noisy image's local mean over the
filtered one's) measured worse.

The pooling is separable (rows, then columns), an approximation of the 2D bilateral
that measured the same relMSE (cornell-glass, 2-256 spp) at a tenth of the taps.
"""
from __future__ import annotations

import cv2
import numpy as np
from numba import njit, prange

POOL_SIGMA = 5.0  # px; 2.5 to 7 measured within 5% of each other at 16 spp
POOL_RADIUS = 10  # 2σ
# Weight exp(−(Δ log L)² / (2 h²)): h = 1 pools pixels within a factor ~e of each
# other's brightness and stops at a light's edge (0 against 17) or a deep shadow.
POOL_RANGE = 1.0
# A pixel orders of magnitude brighter than its own 3x3 median is no sample of its
# neighbours' noise: its tap weighs exp(−(Δ log L)² / (2 · 4²)) more, 0.6 at 55x,
# 1e-3 at 1e5x. Without this a 1e6 firefly among 0.2s inflated the pooled variance
# of every pixel within 10 px, their patches then matched anything (Δ² < 0 at each
# pixel cancels the firefly's) and it spread over 500 pixels; excluded outright
# (4 → 1) the caustic samples that make up the indirect light were judged as noise
# too, 10% of it was lost and relMSE at 16 spp doubled.
OUTLIER_RANGE = 4.0
NEIGHBOUR_FIREFLY_SIGMAS = 10.0  # see without_fireflies; 5 and 20 measured the same
# The log guide's floor, relative to the frame's mean luminance: without it, noise
# among near-black pixels would be large differences in log space.
GUIDE_FLOOR = 1e-3
_TABLE_SIZE = 1024
_TABLE_END = 16.0  # exp(−16) ≈ 1e-7: beyond that a tap weighs nothing
_FLOAT32_MAX = np.float32(np.finfo(np.float32).max)


def _range_table() -> np.ndarray:
    """exp(−s) sampled on [0, _TABLE_END): the range weight by table lookup, since a
    scalar exp per tap was most of the pooling's time."""
    table = np.exp(-np.arange(_TABLE_SIZE) * (_TABLE_END / _TABLE_SIZE)).astype(np.float32)
    table[-1] = 0.0  # where every position from _TABLE_END on lands
    return table


_RANGE_TABLE = _range_table()


@njit(parallel=True, fastmath=False, cache=True, error_model="numpy")
def _pool_columns(signal, guide, penalty, spatial, table, guide_scale):
    """One separable pass down the columns of a channel-planar signal (C, H, W):
    out(y, x) = Σ_k w_k s(y+k, x) / Σ_k w_k, w_k = spatial_k · exp(−(g(y+k, x) −
    g(y, x))² / (2h²) − penalty(y+k, x)), g the guide, both terms in units of the
    table's step (guide_scale folds 1/(2h²) in); the table's last entry is 0. The pass
    along rows is this one on transposed arrays: along a row, the shifted reads kept
    the loops from vectorising (2.5x the time, transposes included). Taps outside
    the image are left out, which the normalisation allows; where every tap weighs
    nothing the pixel keeps its own value."""
    channels, height, width = signal.shape
    radius = spatial.shape[0] // 2
    last = np.float32(table.shape[0] - 1)
    out = np.empty_like(signal)
    for y in prange(height):
        numerator = np.zeros((channels, width), np.float32)
        denominator = np.zeros(width, np.float32)
        w = np.empty(width, np.float32)
        guide_p = guide[y]
        for row in range(max(0, y - radius), min(height, y + radius + 1)):
            spatial_k = spatial[row - y + radius]
            guide_q = guide[row]
            penalty_q = penalty[row]
            for x in range(width):
                d = guide_q[x] - guide_p[x]
                position = d * d * guide_scale + penalty_q[x]
                # NaN fails the test and weighs nothing, like a distance beyond the table.
                w[x] = spatial_k * table[np.int32(position) if position < last else np.int32(last)]
            for x in range(width):
                denominator[x] += w[x]
            for c in range(channels):
                plane = signal[c, row]
                acc = numerator[c]
                for x in range(width):
                    acc[x] += w[x] * plane[x]
        for c in range(channels):
            for x in range(width):
                out[c, y, x] = numerator[c, x] / denominator[x] if denominator[x] > 0 else signal[c, y, x]
    return out


@njit(parallel=True, fastmath=False, cache=True, error_model="numpy")
def _luminance(value):
    """The mean of the channels (H, W) of max(value, 0), summed in float64 so that
    huge values do not overflow."""
    height, width, channels = value.shape
    out = np.empty((height, width), np.float32)
    for y in prange(height):
        for x in range(width):
            total = 0.0
            for c in range(channels):
                total += max(np.float64(value[y, x, c]), 0.0)
            out[y, x] = min(total / channels, _FLOAT32_MAX)
    return out


@njit(parallel=True, fastmath=False, cache=True, error_model="numpy")
def _relative_transposed(variance, guide, bound):
    """max(variance, 0) / exp(2 g), channel-planar and transposed (C, W, H) for the
    pass along rows; in float64, where huge variances meet tiny brightness, and
    bounded so that no sum of taps overflows (an inf times a weight of 0 is NaN)."""
    height, width, channels = variance.shape
    out = np.empty((channels, width, height), np.float32)
    for x in prange(width):
        for y in range(height):
            inverse = np.exp(-2.0 * np.float64(guide[y, x]))
            for c in range(channels):
                out[c, x, y] = min(max(np.float64(variance[y, x, c]), 0.0) * inverse, bound)
    return out


@njit(parallel=True, fastmath=False, cache=True, error_model="numpy")
def _scaled_back(planar, guide):
    """(C, H, W) × exp(2 g) -> (H, W, C), at most the largest float32."""
    channels, height, width = planar.shape
    out = np.empty((height, width, channels), np.float32)
    for y in prange(height):
        for x in range(width):
            scale = np.exp(2.0 * np.float64(guide[y, x]))
            for c in range(channels):
                out[y, x, c] = min(np.float64(planar[c, y, x]) * scale, _FLOAT32_MAX)
    return out


def pooled_variance(value: np.ndarray, variance: np.ndarray, sigma: float = POOL_SIGMA,
                    radius: int = POOL_RADIUS, range_sigma: float = POOL_RANGE) -> np.ndarray:
    """The per-pixel variance (H, W, C) pooled over pixels of like brightness around
    each pixel (see the module's docstring); same shape, ≥ 0, finite."""
    variance = np.asarray(variance, np.float32)
    if not np.any(variance > 0):
        return np.zeros_like(variance)
    luminance = _luminance(np.asarray(value, np.float32))
    median = cv2.medianBlur(luminance, 3) if min(luminance.shape) >= 3 else luminance
    # The floor from the median too: one 1e6 firefly would otherwise raise the mean,
    # and with it the floor, above every other pixel; from the luminance where every
    # median is 0 (a component of isolated samples).
    level = float(median.mean(dtype=np.float64)) or float(luminance.mean(dtype=np.float64))
    floor = np.float32(max(GUIDE_FLOOR * level, float(np.finfo(np.float32).tiny)))
    guide = np.log(median + floor)
    above = np.log(luminance + floor) - guide
    offsets = np.arange(-radius, radius + 1)
    spatial = np.exp(-offsets * offsets / (2.0 * sigma * sigma)).astype(np.float32)
    step = _TABLE_SIZE / _TABLE_END
    guide_scale = np.float32(step / (2.0 * range_sigma * range_sigma))
    penalty = above * above * np.float32(step / (2.0 * OUTLIER_RANGE * OUTLIER_RANGE))
    # Pooled relative to the square of each pixel's brightness, exp(2 g) = (median +
    # floor)², along rows first with the outliers weighed down; after that pass no
    # tap is one pixel, so the pass down the columns weighs by the guide alone.
    relative = _relative_transposed(variance, guide, _FLOAT32_MAX / np.float32(2 * radius + 2))
    rows = _pool_columns(relative, np.ascontiguousarray(guide.T), np.ascontiguousarray(penalty.T),
                         spatial, _RANGE_TABLE, guide_scale)
    columns = _pool_columns(np.ascontiguousarray(np.swapaxes(rows, -1, -2)), guide, np.zeros_like(penalty),
                            spatial, _RANGE_TABLE, guide_scale)
    return _scaled_back(columns, guide)


def centre_variance(variance: np.ndarray, pooled: np.ndarray) -> np.ndarray:
    """What frame t's pixel p says of its own noise as the centre of a patch."""
    return np.maximum(np.maximum(variance, 0), pooled)


def without_fireflies(value: np.ndarray, pooled: np.ndarray, kappa: float = NEIGHBOUR_FIREFLY_SIGMAS) -> np.ndarray:
    """A neighbouring frame's signal, fireflies replaced by their 3x3 median: pixels
    whose brightness lies more than κ pooled standard deviations above it. Frame t's
    kernel would give such a pixel no weight as a candidate (Δ² ≈ κ²/(2 k_c²) ≈ 250
    there, d_c² ≈ 5 over the patch), but only while it stays one pixel: the bilinear
    warp to frame t splits it over up to four pixels, a fraction of it each, which
    then pass. Only candidates are changed so: neighbours are never centres."""
    value = np.asarray(value, np.float32)
    luminance = _luminance(value)
    if min(luminance.shape) < 3:
        return value
    median = cv2.medianBlur(luminance, 3)
    firefly = luminance - median > kappa * np.sqrt(pooled.mean(axis=-1))
    if not np.any(firefly):
        return value
    scale = np.where(firefly, median / np.where(firefly, luminance, 1.0), 1.0).astype(np.float32)
    return value * scale[..., None]
