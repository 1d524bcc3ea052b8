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
  cornell-glass it was 15% better at 2 and 8 spp, within 5% elsewhere.) At 1 spp
  it is averaged as it is: there a pixel's variance is the spread of its 3x3
  neighbourhood (render/stage.py), which at the edge of a light holds the edge's
  contrast, and relative to the dark side's brightness that was many times the
  bright side's relative noise. Scaled back by a bright pixel's brightness², it put
  the pooled variance inside the metal ball's highlight at 113 where the pixels'
  own were 5-50; every candidate of a hole's window then matched it, the dark
  ceiling's too (docs/MEASUREMENTS.md). Where the
  3x3 median is 0 because the component is a scatter of samples among zeros, "far
  brighter" is measured from the scatter's level instead (`_scatter_level`): its
  hits are its noise. Pixels darker than that are never weighed down: a zero
  among hits is as much a sample of their noise as they are.
  This estimates what the noise of a pixel there is, from ~80 pixels' samples
  instead of one pixel's. A candidate is judged by it: a firefly is then many pooled
  standard deviations away from its neighbours and gets almost no weight.
- for the centre p, its own sample variance where that is larger than the pooled
  one: a firefly as centre says of itself that it is mostly noise, so it accepts its
  neighbours and is replaced by their mean.

Fireflies of the neighbouring frames are replaced by their median before the warp
(`without_fireflies`). The energy of the rejected fireflies is lost: a bias, darker
by a few percent where caustic fireflies carry real light (docs/MEASUREMENTS.md).
Putting it back as a smooth gain (the noisy image's local mean over the
filtered one's) measured worse.

The pooling is separable (rows, then columns), an approximation of the 2D bilateral
that measured the same relMSE (cornell-glass, 2-256 spp) at a tenth of the taps.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from services.store.exr import FLOAT32_MAX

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
# Centres this many pooled standard deviations above their median are weighed by colour
# alone (filter/stage.py). At 640x360 on cornell-glass, 3 took 35% off the flicker at
# 4 spp and 5% at 2; 10 took 30% and 2%; 2 was 4% better at 4 spp and 3% worse at 2.
CENTRE_FIREFLY_SIGMAS = 3.0
# A centre darker than this fraction of its 3x3 median is a hole: its paths missed what
# lights its neighbours, and its features are of the surfaces they went to instead
# (filter/stage.py). 0.5 measured the same as 0.25 (cornell-glass, 640x360, 1-4 spp).
HOLE_FRACTION = 0.25
# The log guide's floor, relative to the frame's mean luminance: without it, noise
# among near-black pixels would be large differences in log space.
GUIDE_FLOOR = 1e-3
# Where most pixels around are 0, outliers are measured from the level of the
# scatter of samples over the 7x7 pixels around (see _scatter_level). 15x15 took in
# sparser scatters but measured within 3% of it (cornell-glass, 640x360, 1-256 spp)
# at 4.6x the taps.
SCATTER_RADIUS = 3
_TABLE_SIZE = 1024
_TABLE_END = 16.0  # exp(−16) ≈ 1e-7: beyond that a tap weighs nothing


def _range_table() -> np.ndarray:
    """exp(−s) sampled on [0, _TABLE_END): the range weight by table lookup, since a
    scalar exp per tap was most of the pooling's time."""
    table = np.exp(-np.arange(_TABLE_SIZE) * (_TABLE_END / _TABLE_SIZE)).astype(np.float32)
    table[-1] = 0.0  # where every position from _TABLE_END on lands
    return table


_RANGE_TABLE = _range_table()


@njit(inline="always", fastmath=False, cache=True, error_model="numpy")
def _tap_weights(w, index, guide_p, guide_q, penalty_q, spatial_k, table, guide_scale):
    """w[x] = spatial_k · table[position], position = (g_q − g_p)² guide_scale +
    penalty_q, for a run of pixels p and their taps q. The position is clamped to the
    table while a float (NaN fails the test and weighs nothing, like a distance beyond
    the table) and converted in a loop of its own, the lookups in another: so the
    first vectorises, which one loop of conversion, test and lookup per pixel did
    not (2x the time of the pass)."""
    last = np.float32(table.shape[0] - 1)
    for x in range(guide_p.shape[0]):
        d = guide_q[x] - guide_p[x]
        position = d * d * guide_scale + penalty_q[x]
        index[x] = np.int32(position if position < last else last)
    for x in range(guide_p.shape[0]):
        w[x] = spatial_k * table[np.uint32(index[x])]  # unsigned: no check for a negative index


@njit(parallel=True, nogil=True, fastmath=False, cache=True, error_model="numpy")
def _pool_rows(variance, level, guide, penalty, spatial, table, guide_scale, bound, relative_to_brightness):
    """The first separable pass, along the rows, of the variance relative to the
    brightness: r = max(variance, 0) / level² (in float64, where huge variances
    meet tiny brightness, and at most `bound`, so that no sum of taps overflows: an
    inf times a weight of 0 is NaN; max(variance, 0) itself where not
    `relative_to_brightness`), made a row at a time from variance (H, W, C);
    out(y, x) = Σ_k w_k r(y, x+k) / Σ_k w_k (C, H, W), w_k = spatial_k · exp(−(g(y,
    x+k) − g(y, x))² / (2h²) − penalty(y, x+k)), g = log(level) the guide, both terms in units of
    the table's step (guide_scale folds 1/(2h²) in); the table's last entry is 0. Taps
    outside the image are left out, which the normalisation allows; where every tap
    weighs nothing the pixel keeps its own value. Each offset k is one loop over the
    row, so that the shifted reads vectorise (a loop over a pixel's taps did not:
    2.5x the time of a pass down the columns of transposed copies, transposes
    included). Also returns which rows are all +0, to the bit: those are +0 after the
    pass too (every weight is finite), and are not pooled, as rows of a sparse
    component (a mirror, a glass) mostly are."""
    height, width, channels = variance.shape
    radius = spatial.shape[0] // 2
    out = np.empty((channels, height, width), np.float32)
    zero_rows = np.empty(height, np.bool_)
    for y in prange(height):
        relative = np.empty((channels, width), np.float32)
        for x in range(width):
            inverse = 1.0 / np.float64(level[y, x]) ** 2 if relative_to_brightness else 1.0
            for c in range(channels):
                relative[c, x] = min(max(np.float64(variance[y, x, c]), 0.0) * inverse, bound)
        zero_rows[y] = not np.any(relative.view(np.uint32))
        if zero_rows[y]:
            out[:, y] = 0.0
            continue
        numerator = np.zeros((channels, width), np.float32)
        denominator = np.zeros(width, np.float32)
        w = np.empty(width, np.float32)
        index = np.empty(width, np.int32)
        for k in range(-radius, radius + 1):
            # Slices, so that every index is a loop counter from 0: an index x + k that
            # might be negative is checked for wrapping around at every read.
            begin, end = max(0, -k), min(width, width - k)
            count = end - begin
            if count <= 0:
                continue  # a row narrower than the offset (and a negative end would count from the right)
            w_k, denominator_k = w[begin:end], denominator[begin:end]
            _tap_weights(w_k, index, guide[y, begin:end], guide[y, begin + k:end + k], penalty[y, begin + k:end + k],
                         spatial[k + radius], table, guide_scale)
            for x in range(count):
                denominator_k[x] += w_k[x]
            for c in range(channels):
                plane = relative[c, begin + k:end + k]
                acc = numerator[c, begin:end]
                for x in range(count):
                    acc[x] += w_k[x] * plane[x]
        for c in range(channels):
            for x in range(width):
                out[c, y, x] = numerator[c, x] / denominator[x] if denominator[x] > 0 else relative[c, x]
    return out, zero_rows


@njit(parallel=True, nogil=True, fastmath=False, cache=True, error_model="numpy")
def _pool_columns(rows, zero_rows, level, guide, spatial, table, guide_scale, relative_to_brightness):
    """The second pass, down the columns of `_pool_rows`' output (C, H, W), weighed
    by the guide alone (no tap is one pixel any more), and scaled back by level²
    where `relative_to_brightness`: (H, W, C), at most the largest float32. Where
    every row of a pixel's taps is +0 (`zero_rows`), so is its pooled value, which is
    then only scaled back."""
    channels, height, width = rows.shape
    radius = spatial.shape[0] // 2
    no_penalty = np.zeros(width, np.float32)
    out = np.empty((height, width, channels), np.float32)
    for y in prange(height):
        numerator = np.zeros((channels, width), np.float32)
        denominator = np.zeros(width, np.float32)
        w = np.empty(width, np.float32)
        index = np.empty(width, np.int32)
        taps = range(max(0, y - radius), min(height, y + radius + 1))
        if not np.all(zero_rows[taps.start:taps.stop]):
            for row in taps:
                _tap_weights(w, index, guide[y], guide[row], no_penalty, spatial[row - y + radius], table, guide_scale)
                for x in range(width):
                    denominator[x] += w[x]
                for c in range(channels):
                    plane = rows[c, row]
                    acc = numerator[c]
                    for x in range(width):
                        acc[x] += w[x] * plane[x]
        for x in range(width):
            scale = np.float64(level[y, x]) ** 2 if relative_to_brightness else 1.0
            for c in range(channels):
                pooled = numerator[c, x] / denominator[x] if denominator[x] > 0 else rows[c, y, x]
                out[y, x, c] = min(np.float64(pooled) * scale, FLOAT32_MAX)
    return out


@njit(parallel=True, nogil=True, fastmath=False, cache=True, error_model="numpy")
def _scatter_level(luminance, median, floor, occupied, radius):
    """The brightness of a pixel's surroundings (H, W), which its outlier penalty is
    measured from: its 3x3 median, except where that is below the floor because
    most pixels around are 0. A component of scattered samples among zeros (the
    lamp reflected by a glass ball at 2 spp: one pixel in 7 a hit of 7 or 15, the
    truth about 1) is such a place everywhere. Measured from the median's floor,
    every hit was an outlier: the pooled variance was the zeros' 0, each patch of
    hits then far from every other, nothing filtered, and the neighbours' hits
    removed as fireflies. There the level is the mean luminance of the pixels in
    the (2 radius + 1)² window whose own median is below the floor too, less the
    two largest of them: a scatter of hits then has its density times their
    brightness, a few times below each hit, while one or two isolated fireflies
    among zeros are no scatter and keep the floor, and the bright side of an edge
    (whose median is above the floor) does not count for the dark side. `occupied`
    is the window's sum of the luminance of such pixels (0: nothing to look at).
    The guide itself stays the median: made of this level, whose few tiny values
    vary from pixel to pixel, it scaled an isolated hit's 1-spp variance up by
    their ratios (the residual's error at 1 spp 1.5x at 320x240)."""
    height, width = luminance.shape
    out = np.empty((height, width), np.float32)
    for y in prange(height):
        for x in range(width):
            out[y, x] = median[y, x]
            if median[y, x] >= floor or not occupied[y, x] > 0:
                continue
            total, largest, second, count = 0.0, 0.0, 0.0, 0
            for row in range(max(0, y - radius), min(height, y + radius + 1)):
                for column in range(max(0, x - radius), min(width, x + radius + 1)):
                    if median[row, column] < floor:
                        sample = np.float64(luminance[row, column])
                        total += sample
                        count += 1
                        if sample > largest:
                            largest, second = sample, largest
                        elif sample > second:
                            second = sample
            if count > 2:
                out[y, x] = min(max((total - largest - second) / (count - 2), np.float64(median[y, x])), FLOAT32_MAX)
    return out


@njit(parallel=True, nogil=True, fastmath=False, cache=True, error_model="numpy")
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
            out[y, x] = min(total / channels, FLOAT32_MAX)
    return out


@njit(parallel=True, nogil=True, fastmath=False, cache=True, error_model="numpy")
def _firefly_mask(luminance, median, pooled, kappa):
    """luminance − median > κ √(mean_c pooled), (H, W). The mean in float32, its
    channels summed in order and divided by their count: numpy's mean over the last
    axis of fewer than 8 channels, which this replaces (one pass instead of four)."""
    height, width, channels = pooled.shape
    firefly = np.empty((height, width), np.bool_)
    for y in prange(height):
        for x in range(width):
            total = pooled[y, x, 0]
            for c in range(1, channels):
                total += pooled[y, x, c]
            firefly[y, x] = luminance[y, x] - median[y, x] > kappa * np.sqrt(total / np.float32(channels))
    return firefly


@njit(cache=True)
def _any_positive(array):
    """Whether any element is > 0, stopping at the first (NaN is not)."""
    for item in array.flat:
        if item > 0:
            return True
    return False


@dataclass(frozen=True)
class Brightness:
    """A signal's luminance (H, W), its 3x3 median, which fireflies do not move, the
    floor of the log guide, and the brightness of each pixel's surroundings (the
    median, or a scatter's level, `_scatter_level`): what the pooled variance is
    guided by, the neighbours' fireflies are found with and frame t's scatter is
    told by, computed once for all of them."""

    luminance: np.ndarray
    median: np.ndarray
    floor: np.float32
    surroundings: np.ndarray

    @property
    def scattered(self) -> np.ndarray:
        """Where the signal is a scatter of samples among zeros (H, W), bool."""
        return (self.median < self.floor) & (self.surroundings > self.median)

    @property
    def holes(self) -> np.ndarray:
        """Pixels darker than HOLE_FRACTION of their 3x3 median, where that is above the
        floor (H, W), bool."""
        return (self.luminance < np.float32(HOLE_FRACTION) * self.median) & (self.median > self.floor)

    def fireflies(self, pooled: np.ndarray, kappa: float) -> np.ndarray:
        """Pixels whose brightness lies more than κ pooled standard deviations above
        their 3x3 median (H, W), bool."""
        return _firefly_mask(self.luminance, self.median, np.asarray(pooled, np.float32), np.float32(kappa))


def brightness_of(value: np.ndarray) -> Brightness:
    luminance = _luminance(np.asarray(value, np.float32))
    median = cv2.medianBlur(luminance, 3) if min(luminance.shape) >= 3 else luminance
    # The floor from the median too: one 1e6 firefly would otherwise raise the mean,
    # and with it the floor, above every other pixel; from the luminance where every
    # median is 0 (a component of isolated samples).
    level = float(median.mean(dtype=np.float64)) or float(luminance.mean(dtype=np.float64))
    floor = np.float32(max(GUIDE_FLOOR * level, float(np.finfo(np.float32).tiny)))
    below_floor = np.where(median < floor, luminance, np.float32(0))
    occupied = cv2.boxFilter(below_floor, -1, (2 * SCATTER_RADIUS + 1,) * 2, normalize=False,
                             borderType=cv2.BORDER_CONSTANT)
    return Brightness(luminance, median, floor, _scatter_level(luminance, median, floor, occupied, SCATTER_RADIUS))


def pooled_variance(value: np.ndarray, variance: np.ndarray, sigma: float = POOL_SIGMA,
                    radius: int = POOL_RADIUS, range_sigma: float = POOL_RANGE,
                    brightness: Brightness | None = None, from_spread: bool = False) -> np.ndarray:
    """The per-pixel variance (H, W, C) pooled over pixels of like brightness around
    each pixel (see the module's docstring); same shape, ≥ 0, finite. `brightness`
    is `brightness_of(value)` where the caller has it already. `from_spread`: the
    variance is a 1-spp render's 3x3 spread, pooled as it is, not relative to the
    brightness (the module's docstring)."""
    variance = np.asarray(variance, np.float32)
    if not _any_positive(variance):
        return np.zeros_like(variance)
    brightness = brightness_of(value) if brightness is None else brightness
    luminance, median, floor = brightness.luminance, brightness.median, brightness.floor
    level = median + floor
    guide = np.log(level)
    above = np.maximum(np.log(luminance + floor) - np.log(brightness.surroundings + floor), 0)
    offsets = np.arange(-radius, radius + 1)
    spatial = np.exp(-offsets * offsets / (2.0 * sigma * sigma)).astype(np.float32)
    step = _TABLE_SIZE / _TABLE_END
    guide_scale = np.float32(step / (2.0 * range_sigma * range_sigma))
    penalty = above * above * np.float32(step / (2.0 * OUTLIER_RANGE * OUTLIER_RANGE))
    # Pooled relative to the square of each pixel's brightness, level² = (median +
    # floor)² (a 1-spp spread as it is), along rows first with the outliers weighed
    # down; after that pass no tap is one pixel, so the pass down the columns weighs
    # by the guide alone. level² rather than exp(2 g), the same to 2e-6: a scalar exp
    # per pixel and pass took the pooling of five 1280x720 components from 0.20 to 0.24 s.
    rows, zero_rows = _pool_rows(variance, level, guide, penalty, spatial, _RANGE_TABLE, guide_scale,
                                 FLOAT32_MAX / np.float32(2 * radius + 2), not from_spread)
    return _pool_columns(rows, zero_rows, level, guide, spatial, _RANGE_TABLE, guide_scale, not from_spread)


def centre_variance(variance: np.ndarray, pooled: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """What frame t's pixel p says of its own noise as the centre of a patch (into
    `out` where given, which may be `variance` itself)."""
    return np.maximum(np.maximum(variance, 0, out=out), pooled, out=out)


def without_fireflies(value: np.ndarray, pooled: np.ndarray, kappa: float = NEIGHBOUR_FIREFLY_SIGMAS,
                      brightness: Brightness | None = None) -> np.ndarray:
    """A neighbouring frame's signal, fireflies scaled down to the brightness of their
    3x3 median (their colour kept): pixels whose brightness lies more than κ pooled
    standard deviations above it. Frame t's
    kernel would give such a pixel no weight as a candidate (Δ² ≈ κ²/(2 k_c²) ≈ 250
    there, d_c² ≈ 5 over the patch), but only while it stays one pixel: the bilinear
    warp to frame t splits it over up to four pixels, a fraction of it each, which
    then pass. Only candidates are changed so: neighbours are never centres.
    `brightness` is `brightness_of(value)` where the caller has it already."""
    value = np.asarray(value, np.float32)
    if min(value.shape[:2]) < 3:
        return value
    brightness = brightness_of(value) if brightness is None else brightness
    luminance, median = brightness.luminance, brightness.median
    firefly = brightness.fireflies(pooled, kappa)
    if not np.any(firefly):
        return value
    scale = np.where(firefly, median / np.where(firefly, luminance, 1.0), 1.0).astype(np.float32)
    return value * scale[..., None]
