"""The kernel of the joint NL-means of Rousselle, Manzi and Zwicker 2013, over a spatio-temporal window
(seed-notes §4). For a pixel p and a candidate q in frame s of the window:

    û(p) = Σ_q w(p,q) u(q) / Σ_q w(p,q),        w = min(w_c, w_f)

    Δ_i²(p,q) = [(u_i(p) − u_i(q))² − (Var_i[p] + Var_i[q,p])]
                / [ε + k_c² max(Var_i[p] + Var_i[q], β (V̄[p] + V̄[q]))]
    Var_i[q,p] = min(Var_i[q], Var_i[p]),   V̄ the variance's local mean (below)
    d_c²(P(p),P(q)) = 1 / (C (2f+1)²) · Σ_i Σ_{n∈P(0)} Δ_i²(p+n, q+n),   w_c = exp(−max(0, d_c²))

    Φ_j²(p,q) = [‖f_j(p) − f_j(q)‖² − (Var_j[p] + min(Var_j[p], Var_j[q]))]
                / (k_f² · max(τ, ‖∇f_j[p]‖², s Var_j[p])),         w_f = exp(−max_j Φ_j²)
    Var_j = Σ_k Var_jk, the variance summed over the feature's channels k

(β V̄, the floor of Δ²'s scale, is this project's: `NLMeansParams.variance_floor`, β = 0.1,
and V̄ the mean of the variance over the channels and over the patch's (2f+1)² pixels
around the pixel, in its own frame; for the centres, of frame t's pooled variance, not
of their own, which a firefly's would raise all around it. Two pixels of equal value
score −1/k_c² a channel, the least Δ² there is, however small their variances:
noise-free pixels whose pooled variance is 1e-7, exact zeros beside the lamp's noisy
highlight (0.14) in the glass ball, matched each other as if they were alike within
large noise, and a patch half on them outweighed the mismatch of its other half, so
the highlight's edge took the zeros' 0 in some frames and not in others. With the
floor such pairs score about 0, neither like nor unlike; where the variances are their
neighbourhood's, as they are almost everywhere, β < 1 changes nothing. Not for the
features' own prefilter, whose exact edges (a flat wall's normal, variance 0) it
blurred: with β = 0.2 there, 13% more relMSE at 1 spp at 320x240.
(s Var_j[p], the feature's own noise, is this project's too: `NLMeansParams.feature_variance_scale`.
The min is taken of the summed variances, not channel by channel as Δ_i² takes it:
one per feature keeps Φ² to one min per slot.)

Since exp is decreasing, min(w_c, w_f) = exp(−max(max(0, d_c²), max_j Φ_j²)): one exp.

The patch distance is a box filter of the per-pixel distance Δ² for one offset
(q − p fixed), computed for a tile at a time so the tile stays in cache: sums
running down the tile, which is safe because every Δ² is capped (so no huge value
swamps the small ones it passes), and direct sums of 2f+1 taps across it. Three
neighbouring offsets of a window row go through each pass together (_OFFSET_GROUP).

Features: up to two of three channels and two of one (albedo, normal, depth,
visibility), each in a fixed slot so that Φ² is one pass (`_feature_slots`).

Layout: every image is channel-planar (frame, channel, row, column) and padded by
r + f pixels on each side (edge replicated) so that no index is ever clamped inside
the loops; a `valid` plane per frame is 0 in the pad and wherever the frame's
motion is unknown or occluded, so such q contribute nothing; a `scale_floor` plane per
frame holds β V̄ (`nlmeans.local_variance_floor`). Frame `centres_as_candidates` holds
frame t's pixels as candidates, with the centres' planes but for its variances
(`nlmeans.PackedWindow`; 0: window[0], the centres themselves, are the candidates).

Components are sparse in real scenes (emission is the lamps, transmission the glass,
reflection the metal), so a tile is narrowed to the rows within r of a non-zero
candidate anywhere in its band of tiles, and to the columns within r of one in the
tile, and not filtered at all where there is none, and a frame none of whose
candidates may contribute to a tile is skipped for it: the pixels left out are 0
exactly, as filtering makes them, and the rest the same to float32 rounding (their
running sums start at another row), the same bits at every tile width.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from numba import njit, prange

from services.float32_math import exp_neg

# Δ² and Φ² above this are "no resemblance at all"; the cap keeps inf and NaN (from
# absurd inputs whose squares overflow float32) out of the sums. exp(−1e4) is 0.
_DISTANCE_CAP = np.float32(1e4)
# Tiles of 32 rows: Δ² is computed for the 2f rows of patch above and below the
# tile as well, 38% more than the tile's pixels at 16 rows and 19% at 32, and a
# 720-row frame's 23 rows of tiles still share out evenly between the threads (12
# tiles of 64 rows left one of two cores half idle: 2.0 s against 1.45 s).
_TILE_ROWS = 32
# Tile widths, the widest first (see widest_fitting_tile). With three offsets a pass
# (_OFFSET_GROUP), each plane of the tile read a third as often, the halo of a narrow
# tile (2r + 2f columns of each row computed and never kept, 10% at 160 columns) costs
# more than a pass that fits in L2 saves: one dense 1280x720 component took 0.52 s at
# 160 columns and 0.45-0.48 s at 640 on the Zen 5 (1 MB L2), 0.75 s and 0.72 s on the
# Zen 3 (512 KB), 1280 columns shared out worse between two threads; on the Xeon (2 MB),
# whose L2 holds the pass at 320, 640 ran 60-70% slower. ARCHITECTURE.md ("The width is
# ...") and MEASUREMENTS.md have every run.
TILE_WIDTHS = (640, 320)
# The candidates at offsets (dx, dx + 1, dx + 2) of a window row are weighed in the same
# passes: p's planes are read once for the three and the sums written once, and the
# second and third candidates' planes are the first's one and two elements on, in cache
# lines just read, where one offset at a time streamed every plane from L2 for each.
# Each pixel still adds its candidates in the same order: the same bits. On an AMD EPYC
# Zen 5 (AVX-512) the Φ² loop of the 3-channel features took 0.73 ns a pixel and offset
# alone, 0.42 in pairs, 0.35 in threes; in fours LLVM no longer unrolls the group and
# leaves the loop scalar (2.2 ns). The kernel of one dense 1280x720 component (3 frames,
# 4 features), runs interleaved, medians: 0.53-0.64 -> 0.36-0.44 s on 2 threads (two
# sets of 10-16 runs, the host faster in the second), 1.01-1.09 -> 0.68-0.82 s on one.
_OFFSET_GROUP = 3
# What the Φ² pass reads and writes for each offset group, in planes of the tile: both
# frames' features (8 each) and their variances (4 each), the centres' norms (4),
# the patch distances and the weights of an offset group, and the candidates' validity.
_PASS_PLANES = 29 + 2 * _OFFSET_GROUP


def widest_fitting_tile(level2_bytes: int, pad: int) -> int:
    """The tile's width for a core with `level2_bytes` of L2 cache: the widest of
    TILE_WIDTHS whose Φ² pass (_PASS_PLANES float32 planes of _TILE_ROWS rows, each the
    width and the pad on both sides) fits in it, so that the pass over the next offset
    group finds its planes there; the widest where none fits (or the size is unknown, 0):
    then every width streams from L3, and the widest has the least halo. With r = 5
    and f = 3 that is 320 on the Xeon (2 MB, which holds the pass at 320 but not at 640,
    where it ran 60-70% slower), and 640 on the Zen 5 (1 MB) and on the Zen 1 and Zen 3
    EPYCs (512 KB), to the same bits (each pixel's sums run over the same rows at any
    width)."""
    for columns in TILE_WIDTHS:
        if _PASS_PLANES * _TILE_ROWS * (columns + 2 * pad) * 4 <= level2_bytes:
            return columns
    return TILE_WIDTHS[0]


_SIZE_UNITS = {"": 1, "K": 1 << 10, "M": 1 << 20, "G": 1 << 30}


def host_level2_bytes(cache_folder: Path = Path("/sys/devices/system/cpu/cpu0/cache")) -> int:
    """One core's L2 cache as Linux describes it (`index*/level`, `type`, `size` such
    as "1024K"); 0 where it does not (Python's os.sysconf has no name for it)."""
    for index in sorted(cache_folder.glob("index*")):
        try:
            level, kind, size = ((index / name).read_text().strip() for name in ("level", "type", "size"))
        except OSError:
            continue
        number, unit = size.rstrip("KMG"), size[len(size.rstrip("KMG")):]
        if level == "2" and kind in ("Unified", "Data") and number.isdigit() and unit in _SIZE_UNITS:
            return int(number) * _SIZE_UNITS[unit]
    return 0


# Read once at import. The tile width made from it is a run-time argument of the
# kernel, not a constant compiled into it: numba's cache (and the image's warm-up)
# would carry one host's width to every other.
HOST_LEVEL2_BYTES = host_level2_bytes()

# fastmath={"contract"} throughout (as in services/float32_math.py): fused multiply-adds,
# nothing else of fast-math, since the caps below rely on comparisons with NaN and Inf
# being false. The kernel of one dense 1280x720 component took 10% less time with it.
@njit(inline="always", fastmath={"contract"}, cache=True, error_model="numpy")
def _delta2(u_p, u_q, var_p, var_q, floor_pq, k_c2, eps):
    """Δ_i²(p,q) of one channel, capped both ways (NaN fails the tests and goes to the
    cap: no resemblance)."""
    var_qp = min(var_q, var_p)
    diff = u_p - u_q
    d = (diff * diff - (var_p + var_qp)) / (eps + k_c2 * max(var_p + var_q, floor_pq))
    return max(-_DISTANCE_CAP, d) if d < _DISTANCE_CAP else _DISTANCE_CAP


@njit(inline="always", fastmath={"contract"}, cache=True, error_model="numpy")
def _patch_sums(delta2, vertical, distance, rows, pitch, span, n, f):
    """distance <- the sums of delta2 over the (2f+1)² patch around each of the tile's
    pixels: down the tile first, into `vertical`, as running sums (a loop-carried sum
    from row to row, so one loop per row), safe because every Δ² is capped, so no huge
    value can swamp the small ones it passes; then across, by direct sums of 2f + 1
    taps."""
    row = vertical[0:span]
    row[:] = delta2[0:span]
    for k in range(1, 2 * f + 1):
        below = delta2[k * pitch:k * pitch + span]
        for x in range(span):
            row[x] += below[x]
    for ly in range(1, rows):
        row = vertical[ly * pitch:ly * pitch + span]
        above = vertical[(ly - 1) * pitch:(ly - 1) * pitch + span]
        leaving = delta2[(ly - 1) * pitch:(ly - 1) * pitch + span]
        entering = delta2[(ly + 2 * f) * pitch:(ly + 2 * f) * pitch + span]
        for x in range(span):
            row[x] = above[x] + (entering[x] - leaving[x])
    if f == 3:  # the paper's patch, its seven taps in one vectorised pass
        for i in range(n):
            distance[i] = (vertical[i] + vertical[i + 1] + vertical[i + 2] + vertical[i + 3]
                           + vertical[i + 4] + vertical[i + 5] + vertical[i + 6])
    else:
        distance[:n] = 0.0
        for k in range(2 * f + 1):
            box = vertical[k:k + n]
            for i in range(n):
                distance[i] += box[i]


@njit(inline="always", fastmath={"contract"}, cache=True, error_model="numpy")
def _phi2_vector(x_p, y_p, z_p, var_p, norm_p, x_q, y_q, z_q, var_q):
    """Φ_j² of a 3-channel feature, capped above (NaN goes to the cap)."""
    d_x, d_y, d_z = x_p - x_q, y_p - y_q, z_p - z_q
    phi2 = (d_x * d_x + d_y * d_y + d_z * d_z - (var_p + min(var_p, var_q))) * norm_p
    return phi2 if phi2 < _DISTANCE_CAP else _DISTANCE_CAP


@njit(inline="always", fastmath={"contract"}, cache=True, error_model="numpy")
def _phi2_scalar(x_p, var_p, norm_p, x_q, var_q):
    """Φ_j² of a 1-channel feature, capped above (NaN goes to the cap)."""
    d_x = x_p - x_q
    phi2 = (d_x * d_x - (var_p + min(var_p, var_q))) * norm_p
    return phi2 if phi2 < _DISTANCE_CAP else _DISTANCE_CAP


@njit(inline="always", cache=True)
def _tile_planes(planes, y_begin, x_begin, rows, columns):
    """planes[:, y_begin:+rows, x_begin:+columns] copied out in float32 as (P, rows ·
    columns + _OFFSET_GROUP − 1): each plane of the tile one contiguous run, so that a loop over
    the whole tile is one loop and not one per row, and zeros after it, which the
    members of a group past the window read (see the offset loop)."""
    copied = np.empty((planes.shape[0], rows * columns + _OFFSET_GROUP - 1), np.float32)
    copied[:, rows * columns:] = 0.0
    for plane in range(planes.shape[0]):
        for y in range(rows):
            copied[plane, y * columns:(y + 1) * columns] = planes[plane, y_begin + y, x_begin:x_begin + columns]
    return copied


# The feature distance is computed in one pass for a fixed set of slots: two features
# of three channels (albedo, normal) and two of one (depth, visibility), the features
# of `features.FEATURE_NAMES`. A slot no feature fills holds zeros with a norm of 0,
# so its Φ_j² is 0, which never raises max(max(0, d_c²), Φ²): the same weights as
# leaving it out. One pass keeps Φ² in registers; a pass per feature wrote and read
# it back four times.
_VECTOR_SLOTS = 2
_SCALAR_SLOTS = 2
_SLOT_PLANES = 3 * _VECTOR_SLOTS + _SCALAR_SLOTS
_SLOTS = _VECTOR_SLOTS + _SCALAR_SLOTS


@njit(cache=True)
def _feature_slots(group_start):
    """For each slot, the feature group that fills it (−1: none), vector slots first."""
    slots = np.full(_SLOTS, -1, np.int64)
    vectors, scalars = 0, _VECTOR_SLOTS
    for j in range(group_start.shape[0] - 1):
        size = group_start[j + 1] - group_start[j]
        if size == 3 and vectors < _VECTOR_SLOTS:
            slots[vectors] = j
            vectors += 1
        elif size == 1 and scalars < _SLOTS:
            slots[scalars] = j
            scalars += 1
        else:
            raise ValueError("the NL-means kernel takes at most two 3-channel and two 1-channel features")
    return slots


@njit(inline="always", cache=True)
def _slotted_tile(features, feature_variances, group_start, slots, y_begin, x_begin, rows, columns):
    """A frame's features and their variances in the tile, by slot: (_SLOT_PLANES, m)
    and (_SLOTS, m), m = rows · columns + _OFFSET_GROUP − 1 as _tile_planes makes them,
    zeros where a slot is empty."""
    slotted = np.zeros((_SLOT_PLANES, rows * columns + _OFFSET_GROUP - 1), np.float32)
    slotted_variances = np.zeros((_SLOTS, rows * columns + _OFFSET_GROUP - 1), np.float32)
    for slot in range(_SLOTS):
        j = slots[slot]
        if j < 0:
            continue
        first = 3 * slot if slot < _VECTOR_SLOTS else 3 * _VECTOR_SLOTS + slot - _VECTOR_SLOTS
        size = group_start[j + 1] - group_start[j]
        slotted[first:first + size] = _tile_planes(features[group_start[j]:group_start[j + 1]],
                                                   y_begin, x_begin, rows, columns)
        slotted_variances[slot] = _tile_planes(feature_variances[j:j + 1], y_begin, x_begin, rows, columns)[0]
    return slotted, slotted_variances


@njit(parallel=True, nogil=True, cache=True)
def _band_extents(values, variances, with_variances, height, pad):
    """Where each band of _TILE_ROWS rows of the image has something to filter: in the
    block of its rows and their halo (`pad` rows above and below, every column of the
    padded frames), the first and last row holding a non-zero value (or, with
    `with_variances`, variance) in any frame and channel, relative to the block ((n, −1)
    where none does); and, for each column, whether it holds one."""
    bands = (height + _TILE_ROWS - 1) // _TILE_ROWS
    padded_width = values.shape[3]
    rows = np.empty((bands, 2), np.int64)
    columns = np.zeros((bands, padded_width), np.bool_)
    for band in prange(bands):
        y_begin = band * _TILE_ROWS
        y_end = min(y_begin + _TILE_ROWS, height) + 2 * pad
        first_row, last_row = y_end - y_begin, -1
        for s in range(values.shape[0]):
            for c in range(values.shape[1]):
                for y in range(y_begin, y_end):
                    for x in range(padded_width):
                        if values[s, c, y, x] != 0 or (with_variances and variances[s, c, y, x] != 0):
                            first_row = min(first_row, y - y_begin)
                            last_row = max(last_row, y - y_begin)
                            columns[band, x] = True
        rows[band, 0], rows[band, 1] = first_row, last_row
    return rows, columns


# error_model="numpy": Python's error model checks every division for zero, which
# stops LLVM from vectorising the inner loops (4x slower); here ε > 0, and the one
# division by a sum of weights is guarded (below). nogil, as every parallel function of
# the filter's: two components are filtered at once, from two threads (stage.py).
@njit(parallel=True, nogil=True, fastmath={"contract"}, cache=True, error_model="numpy")
def joint_nlmeans_kernel(values, variances, scale_floor, valid, features, feature_variances, group_start,
                         inv_feature_norm, height, width, pad, r, f, k_c, epsilon, want_variance, tile_columns,
                         centres_as_candidates):
    frames, channels = values.shape[0], values.shape[1]
    slots = _feature_slots(group_start)
    # Empty slots give Φ² = 0, which changes no weight: with none filled, the Φ² pass is skipped.
    compares_features = np.any(slots >= 0)
    k_c2 = np.float32(k_c * k_c)
    eps = np.float32(epsilon)
    patch_norm = np.float32(1.0 / (channels * (2 * f + 1) ** 2))
    out = np.zeros((height, width, channels), np.float32)
    out_variance = np.zeros((height, width, channels) if want_variance else (1, 1, channels), np.float32)
    tiles_y = (height + _TILE_ROWS - 1) // _TILE_ROWS
    tiles_x = (width + tile_columns - 1) // tile_columns
    # The rows are narrowed by band, over the whole width, and not by tile: where the
    # running sums down a tile start must not depend on its width (kernel.py's tile
    # width comes from the host's L2 cache), or the same frame filtered on two hosts
    # differs in its last bits wherever a band's components are sparse.
    band_rows, band_columns = _band_extents(values, variances, want_variance, height, pad)
    for tile in prange(tiles_y * tiles_x):
        y_begin = (tile // tiles_x) * _TILE_ROWS
        x_begin = (tile % tiles_x) * tile_columns
        rows = min(_TILE_ROWS, height - y_begin)
        cols = min(tile_columns, width - x_begin)
        # The tile narrowed to the pixels within r of a non-zero candidate: elsewhere
        # every candidate is 0, and so is the weighted mean, exactly (out stays 0). A
        # sparse component (the lamps, the glass, the metal) then costs its own extent.
        # Pixel (y, x) of the tile has its candidates at (y + pad + dy, x + pad + dx) of
        # the block that starts at (y_begin, x_begin).
        band = tile // tiles_x
        first_row, last_row = band_rows[band, 0], band_rows[band, 1]
        first_column, last_column = cols + 2 * pad, -1
        for x in range(cols + 2 * pad):
            if band_columns[band, x_begin + x]:
                first_column = min(first_column, x)
                last_column = x
        if last_row < 0 or last_column < 0:
            continue
        skip_rows = max(0, first_row - pad - r)
        skip_columns = max(0, first_column - pad - r)
        rows = min(rows, last_row - pad + r + 1) - skip_rows
        cols = min(cols, last_column - pad + r + 1) - skip_columns
        if rows <= 0 or cols <= 0:
            continue
        y_begin += skip_rows
        x_begin += skip_columns
        # The tile with its halo, every plane flattened with a row pitch of `pitch`: the
        # pixel (y, x) of the tile's padded copy is at y · pitch + x, and a candidate at
        # offset (dy, dx) is `shift` further on. Each step below is then one loop over
        # the whole tile per offset group; loops per row paid their set-up (slices, the
        # vectoriser's checks) 16 times as often, a quarter of the kernel's time.
        # Positions in the pad columns between rows are computed too and never read.
        pitch = cols + 2 * pad
        copy_rows = rows + 2 * pad
        # Copied out once per frame: rows of the full image are pages apart, and an
        # offset's reads over 18 planes of 30-odd rows each missed the TLB; the copies
        # are contiguous and stay in cache for all (2r+1)² offsets.
        p_values = _tile_planes(values[0], y_begin, x_begin, copy_rows, pitch)
        p_variances = _tile_planes(variances[0], y_begin, x_begin, copy_rows, pitch)
        p_floor = _tile_planes(scale_floor[0:1], y_begin, x_begin, copy_rows, pitch)[0]
        p_features, p_feature_variances = _slotted_tile(features[0], feature_variances[0], group_start, slots,
                                                        y_begin, x_begin, copy_rows, pitch)
        # 1 / (k_f² max(τ, ‖∇f_j[p]‖², s Var_j[p])) at the tile's pixels by slot, in the same pitch
        # (0 in the pad columns and in empty slots)
        norms = np.zeros((_SLOTS, rows * pitch), np.float32)
        for slot in range(_SLOTS):
            if slots[slot] >= 0:
                for ly in range(rows):
                    norms[slot, ly * pitch:ly * pitch + cols] = inv_feature_norm[slots[slot], y_begin + ly,
                                                                                 x_begin:x_begin + cols]
        # Δ² is needed for the patch rows and columns around the tile's pixels: from
        # (pad − f, pad − f) on, `span` columns in each of rows + 2f rows.
        span = cols + 2 * f
        delta_start = (pad - f) * pitch + (pad - f)
        delta_count = (rows + 2 * f - 1) * pitch + span
        # the tile's pixels: from (pad, pad) on, cols columns in each of `rows` rows
        pixel_start = pad * pitch + pad
        pixel_count = (rows - 1) * pitch + cols
        # per member of an offset group: Σ_i Δ_i²(p, q) per pixel, the patch distance, the weight
        delta2 = np.empty((_OFFSET_GROUP, (rows + 2 * f) * pitch), np.float32)
        vertical = np.empty(rows * pitch, np.float32)  # sums over 2f + 1 rows (_patch_sums)
        numerator = np.zeros((channels, pixel_count), np.float32)
        numerator_var = np.zeros((channels, pixel_count) if want_variance else (channels, 1), np.float32)
        denominator = np.zeros(pixel_count, np.float32)
        distance = np.empty((_OFFSET_GROUP, pixel_count), np.float32)
        w = np.empty((_OFFSET_GROUP, pixel_count), np.float32)
        in_window = np.empty(_OFFSET_GROUP, np.float32)  # 1 for a group's members inside the window, 0 past it
        for s in range(frames):
            q_valid = _tile_planes(valid[s:s + 1], y_begin, x_begin, copy_rows, pitch)[0]
            if not np.any(q_valid):
                continue  # no candidate of frame s may contribute to this tile
            q_variances = _tile_planes(variances[s], y_begin, x_begin, copy_rows, pitch)
            if s == centres_as_candidates:
                # frame t's pixels as candidates: all but their variances are the
                # centres' planes, already copied (nlmeans.PackedWindow). Read from the
                # one copy, the pass over this frame streams 12 planes fewer (the dense
                # 1280x720 frame's compute 7% faster on a Zen 5, `docs/MEASUREMENTS.md`).
                q_values, q_floor = p_values, p_floor
                q_features, q_feature_variances = p_features, p_feature_variances
            else:
                q_values = _tile_planes(values[s], y_begin, x_begin, copy_rows, pitch)
                q_floor = _tile_planes(scale_floor[s:s + 1], y_begin, x_begin, copy_rows, pitch)[0]
                q_features, q_feature_variances = _slotted_tile(features[s], feature_variances[s], group_start,
                                                                slots, y_begin, x_begin, copy_rows, pitch)
            for dy in range(-r, r + 1):
                # The offsets of a row of the window in groups of _OFFSET_GROUP, (dx, dx + 1,
                # ...): every pass reads p's planes and writes the sums once for the group,
                # and each member's candidates are the first's one element on, in the
                # cache lines just read (see _OFFSET_GROUP). Where 2r + 1 is not a multiple
                # of the group, the last group runs past the window and its members there
                # are weighed 0 (their reads stay inside the copies, made longer for that):
                # 0 exactly, and so no change to any sum, for the finite values the stage
                # gives (clamped at 1e30); an Inf there would make 0 · Inf a NaN.
                for dx in range(-r, r + 1, _OFFSET_GROUP):
                    for member in range(_OFFSET_GROUP):
                        in_window[member] = 1.0 if dx + member <= r else 0.0
                    shift = dy * pitch + dx
                    # Δ² for every pixel pair (p + n, q + n) the tile's patches touch.
                    p0, q0, n = delta_start, delta_start + shift, delta_count
                    q_end = q0 + n + _OFFSET_GROUP - 1
                    fl_p, fl_q = p_floor[p0:p0 + n], q_floor[q0:q_end]
                    if channels == 3:  # colour, the three channels in one pass
                        a_p, a_q = p_values[0, p0:p0 + n], q_values[0, q0:q_end]
                        b_p, b_q = p_values[1, p0:p0 + n], q_values[1, q0:q_end]
                        c_p, c_q = p_values[2, p0:p0 + n], q_values[2, q0:q_end]
                        va_p, va_q = p_variances[0, p0:p0 + n], q_variances[0, q0:q_end]
                        vb_p, vb_q = p_variances[1, p0:p0 + n], q_variances[1, q0:q_end]
                        vc_p, vc_q = p_variances[2, p0:p0 + n], q_variances[2, q0:q_end]
                        for i in range(n):
                            for member in range(_OFFSET_GROUP):
                                q = i + member  # the member's candidate
                                floor_pq = fl_p[i] + fl_q[q]
                                delta2[member, i] = (
                                    _delta2(a_p[i], a_q[q], va_p[i], va_q[q], floor_pq, k_c2, eps)
                                    + _delta2(b_p[i], b_q[q], vb_p[i], vb_q[q], floor_pq, k_c2, eps)
                                    + _delta2(c_p[i], c_q[q], vc_p[i], vc_q[q], floor_pq, k_c2, eps))
                    else:
                        delta2[:, :n] = 0.0
                        for c in range(channels):
                            u_p, u_q = p_values[c, p0:p0 + n], q_values[c, q0:q_end]
                            var_p, var_q = p_variances[c, p0:p0 + n], q_variances[c, q0:q_end]
                            for i in range(n):
                                for member in range(_OFFSET_GROUP):
                                    q = i + member
                                    delta2[member, i] += _delta2(u_p[i], u_q[q], var_p[i], var_q[q],
                                                                 fl_p[i] + fl_q[q], k_c2, eps)
                    # From here on, one entry per pixel p of the tile.
                    p0, q0, n = pixel_start, pixel_start + shift, pixel_count
                    q_end = q0 + n + _OFFSET_GROUP - 1
                    for member in range(_OFFSET_GROUP):
                        _patch_sums(delta2[member], vertical, distance[member], rows, pitch, span, n, f)
                    contributes = q_valid[q0:q_end]
                    if not compares_features:  # no feature in any slot (the features' own prefilter): w = w_c
                        for i in range(n):
                            for member in range(_OFFSET_GROUP):
                                q = i + member
                                w[member, i] = (exp_neg(max(np.float32(0.0), distance[member, i] * patch_norm))
                                                * (contributes[q] * in_window[member]))
                    else:
                        # Φ_j²(p,q) = [‖f_j(p) − f_j(q)‖² − (Var_j[p] + min(Var_j[p], Var_j[q]))]
                        #             · norm_j(p),
                        # Var_j the variance summed over the feature's channels (the expected
                        # noise in a squared vector difference), each capped at the cap;
                        # min(w_c, w_f) = exp(−max(max(0, d_c²), max_j Φ_j²)). Two loops,
                        # the 3-channel slots (into w) and then the rest: in one, the arrays
                        # it reads outnumbered the registers that hold their addresses (4%
                        # slower).
                        a_p, a_q = p_features[0, p0:p0 + n], q_features[0, q0:q_end]
                        b_p, b_q = p_features[1, p0:p0 + n], q_features[1, q0:q_end]
                        c_p, c_q = p_features[2, p0:p0 + n], q_features[2, q0:q_end]
                        d_p, d_q = p_features[3, p0:p0 + n], q_features[3, q0:q_end]
                        e_p, e_q = p_features[4, p0:p0 + n], q_features[4, q0:q_end]
                        g_p, g_q = p_features[5, p0:p0 + n], q_features[5, q0:q_end]
                        h_p, h_q = p_features[6, p0:p0 + n], q_features[6, q0:q_end]
                        k_p, k_q = p_features[7, p0:p0 + n], q_features[7, q0:q_end]
                        v0_p, v0_q = p_feature_variances[0, p0:p0 + n], q_feature_variances[0, q0:q_end]
                        v1_p, v1_q = p_feature_variances[1, p0:p0 + n], q_feature_variances[1, q0:q_end]
                        v2_p, v2_q = p_feature_variances[2, p0:p0 + n], q_feature_variances[2, q0:q_end]
                        v3_p, v3_q = p_feature_variances[3, p0:p0 + n], q_feature_variances[3, q0:q_end]
                        norm_0, norm_1, norm_2, norm_3 = norms[0, 0:n], norms[1, 0:n], norms[2, 0:n], norms[3, 0:n]
                        for i in range(n):
                            for member in range(_OFFSET_GROUP):
                                q = i + member
                                w[member, i] = max(_phi2_vector(a_p[i], b_p[i], c_p[i], v0_p[i], norm_0[i],
                                                                a_q[q], b_q[q], c_q[q], v0_q[q]),
                                                   _phi2_vector(d_p[i], e_p[i], g_p[i], v1_p[i], norm_1[i],
                                                                d_q[q], e_q[q], g_q[q], v1_q[q]))
                        for i in range(n):
                            for member in range(_OFFSET_GROUP):
                                q = i + member
                                phi2 = max(w[member, i],
                                           max(_phi2_scalar(h_p[i], v2_p[i], norm_2[i], h_q[q], v2_q[q]),
                                               _phi2_scalar(k_p[i], v3_p[i], norm_3[i], k_q[q], v3_q[q])))
                                # w = exp(−distance), 0 where the candidate may not contribute
                                d_c2 = max(np.float32(0.0), distance[member, i] * patch_norm)
                                w[member, i] = exp_neg(max(d_c2, phi2)) * (contributes[q] * in_window[member])
                    if channels == 3 and not want_variance:  # the common case, fused
                        u_0, u_1, u_2 = q_values[0, q0:q_end], q_values[1, q0:q_end], q_values[2, q0:q_end]
                        acc_0, acc_1, acc_2 = numerator[0], numerator[1], numerator[2]
                        for i in range(n):
                            for member in range(_OFFSET_GROUP):
                                q = i + member
                                denominator[i] += w[member, i]
                                acc_0[i] += w[member, i] * u_0[q]
                                acc_1[i] += w[member, i] * u_1[q]
                                acc_2[i] += w[member, i] * u_2[q]
                        continue
                    for i in range(n):
                        for member in range(_OFFSET_GROUP):
                            denominator[i] += w[member, i]
                    for c in range(channels):
                        u_q = q_values[c, q0:q_end]
                        acc = numerator[c]
                        for i in range(n):
                            for member in range(_OFFSET_GROUP):
                                q = i + member
                                acc[i] += w[member, i] * u_q[q]
                        if want_variance:
                            var_q = q_variances[c, q0:q_end]
                            acc_var = numerator_var[c]
                            for i in range(n):
                                for member in range(_OFFSET_GROUP):
                                    q = i + member
                                    acc_var[i] += w[member, i] * w[member, i] * var_q[q]
        for ly in range(rows):
            for x in range(cols):
                i = ly * pitch + x
                # Where the centre is a candidate of its own (as in every window the
                # stage makes) its weight is 1 (d_c² ≤ 0, Φ² ≤ 0) and this is ≥ 1; where
                # it is not and no candidate may contribute, the pixel stays as it is.
                norm_x = denominator[i]
                for c in range(channels):
                    if norm_x > 0:
                        out[y_begin + ly, x_begin + x, c] = numerator[c, i] / norm_x
                        if want_variance:
                            out_variance[y_begin + ly, x_begin + x, c] = numerator_var[c, i] / (norm_x * norm_x)
                    else:
                        out[y_begin + ly, x_begin + x, c] = values[0, c, y_begin + ly + pad, x_begin + x + pad]
                        if want_variance:
                            out_variance[y_begin + ly, x_begin + x, c] = variances[0, c, y_begin + ly + pad,
                                                                                   x_begin + x + pad]
    return out, out_variance
