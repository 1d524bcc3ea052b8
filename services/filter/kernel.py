"""The kernel of the joint NL-means of Rousselle, Manzi and Zwicker 2013, over a spatio-temporal window
(seed-notes §4). For a pixel p and a candidate q in frame s of the window:

    û(p) = Σ_q w(p,q) u(q) / Σ_q w(p,q),        w = min(w_c, w_f)

    Δ_i²(p,q) = [(u_i(p) − u_i(q))² − (Var_i[p] + Var_i[q,p])] / [ε + k_c² (Var_i[p] + Var_i[q])]
    Var_i[q,p] = min(Var_i[q], Var_i[p])
    d_c²(P(p),P(q)) = 1 / (C (2f+1)²) · Σ_i Σ_{n∈P(0)} Δ_i²(p+n, q+n),   w_c = exp(−max(0, d_c²))

    Φ_j²(p,q) = Σ_k [(f_jk(p) − f_jk(q))² − (Var_jk[p] + min(Var_jk[p], Var_jk[q]))]
                / (k_f² · max(τ, ‖∇f_j[p]‖²)),                     w_f = exp(−max_j Φ_j²)

Since exp is decreasing, min(w_c, w_f) = exp(−max(max(0, d_c²), max_j Φ_j²)): one exp.

The patch distance is a box filter of the per-pixel distance Δ² for one offset
(q − p fixed), computed for a strip of rows at a time so the strip stays in cache.
The sums are direct (2f+1 taps each way), not running sums: a running sum of values
as different as a 1e6 firefly's and a dark pixel's loses the dark ones for the rest
of the row.

Layout: every image is channel-planar (frame, channel, row, column) and padded by
r + f pixels on each side (edge replicated) so that no index is ever clamped inside
the loops; a `valid` plane per frame is 0 in the pad and wherever the frame's
motion is unknown or occluded, so such q contribute nothing.

Components are sparse in real scenes (emission is the lamps, transmission the glass,
reflection the metal), so a tile whose window holds nothing but zeros is not
filtered at all, and a frame none of whose candidates may contribute to a tile is
skipped for it; both give the same result, bit for bit, as filtering.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange

# Δ² and Φ² above this are "no resemblance at all"; the cap keeps inf and NaN (from
# absurd inputs whose squares overflow float32) out of the sums. exp(−1e4) is 0.
_DISTANCE_CAP = np.float32(1e4)
# Tiles of 16 rows: many enough that the threads share them evenly (12 tiles of 64
# rows left one of two cores half idle at 720 rows: 2.0 s against 1.45 s).
# 320 columns, because a tile's inputs and halo for frame t and frame s (37 planes of
# 32 x 330 floats, 1.6 MB) must stay in a core's 2 MB L2 for all (2r+1)² offsets:
# full-width tiles (6 MB) streamed them from L3 at every offset, 1.5x the CPU time
# of these (1280x720, 3 frames, 4 features). Narrower tiles (128 columns) pay more
# for the reference counting of each row slice in the loops than they save.
_TILE_ROWS = 16
_TILE_COLUMNS = 320

_LN2_HI = np.float32(0.693145751953125)  # ln 2 split in two (Cody and Waite) so that
_LN2_LO = np.float32(1.428606765330187e-06)  # d − k ln 2 is exact in float32
_INV_LN2 = np.float32(1.4426950408889634)
_EXP_LIMIT = np.float32(87.0)  # exp(−87) ≈ 1.6e-38, the smallest normal float32


@njit(inline="always", fastmath=False, cache=True, error_model="numpy")
def exp_neg_parts(d):
    """exp(−d) for d ≥ 0 as (mantissa part, int32 bits of the float 2^−k): their
    product, once the bits are read as a float32, is exp(−d) to float32 precision
    (~4e-7 relative). Numba has no vector exp without SVML, and a scalar exp per pixel
    and offset was most of the filter's time; this vectorises. Range reduction
    d = k ln 2 + r, r in [0, ln 2); exp(−r) by its Taylor series to r⁸ (error
    < 1.5e-7); 2^−k written straight into a float's exponent bits. Callers give 0
    for d ≥ 87 (below the smallest normal float32)."""
    d = min(max(d, np.float32(0.0)), _EXP_LIMIT)
    k = np.floor(d * _INV_LN2)
    r = -((d - k * _LN2_HI) - k * _LN2_LO)
    p = np.float32(1.0 / 40320.0)
    p = p * r + np.float32(1.0 / 5040.0)
    p = p * r + np.float32(1.0 / 720.0)
    p = p * r + np.float32(1.0 / 120.0)
    p = p * r + np.float32(1.0 / 24.0)
    p = p * r + np.float32(1.0 / 6.0)
    p = p * r + np.float32(0.5)
    p = p * r + np.float32(1.0)
    p = p * r + np.float32(1.0)
    return p, (np.int32(127) - np.int32(k)) << np.int32(23)


@njit(inline="always", fastmath=False, cache=True, error_model="numpy")
def _delta2(u_p, u_q, var_p, var_q, k_c2, eps):
    """Δ_i²(p,q) of one channel, capped both ways (NaN fails the tests and goes to the
    cap: no resemblance)."""
    var_qp = min(var_q, var_p)
    diff = u_p - u_q
    d = (diff * diff - (var_p + var_qp)) / (eps + k_c2 * (var_p + var_q))
    return max(-_DISTANCE_CAP, d) if d < _DISTANCE_CAP else _DISTANCE_CAP


# error_model="numpy": Python's error model checks every division for zero, which
# stops LLVM from vectorising the inner loops (4x slower); here a zero denominator
# cannot occur (ε > 0, the centre weight is 1).
@njit(parallel=True, fastmath=False, cache=True, error_model="numpy")
def joint_nlmeans_kernel(values, variances, valid, features, feature_variances, group_start, inv_feature_norm,
                   height, width, pad, r, f, k_c, epsilon, want_variance):
    frames, channels = values.shape[0], values.shape[1]
    groups = group_start.shape[0] - 1
    k_c2 = np.float32(k_c * k_c)
    eps = np.float32(epsilon)
    patch_norm = np.float32(1.0 / (channels * (2 * f + 1) ** 2))
    cap = _DISTANCE_CAP
    out = np.zeros((height, width, channels), np.float32)
    out_variance = np.zeros((height, width, channels) if want_variance else (1, 1, channels), np.float32)
    tiles_y = (height + _TILE_ROWS - 1) // _TILE_ROWS
    tiles_x = (width + _TILE_COLUMNS - 1) // _TILE_COLUMNS
    for tile in prange(tiles_y * tiles_x):
        y_begin = (tile // tiles_x) * _TILE_ROWS
        x_begin = (tile % tiles_x) * _TILE_COLUMNS
        rows = min(_TILE_ROWS, height - y_begin)
        cols = min(_TILE_COLUMNS, width - x_begin)
        span = cols + 2 * f  # columns of Δ² the tile's patches touch
        px0 = pad  # local column of the tile's first pixel
        delta2 = np.empty((rows + 2 * f, span), np.float32)  # Σ_i Δ_i²(p, q) per pixel
        vertical = np.empty((rows, span), np.float32)
        numerator = np.zeros((channels, rows, cols), np.float32)
        numerator_var = np.zeros((channels, rows, cols) if want_variance else (channels, 1, 1), np.float32)
        denominator = np.zeros((rows, cols), np.float32)
        phi2 = np.empty(cols, np.float32)
        feature_distance = np.empty(cols, np.float32)
        distance = np.empty(cols, np.float32)
        w = np.empty(cols, np.float32)
        exponent_bits = np.empty(cols, np.int32)
        scale = exponent_bits.view(np.float32)  # 2^−k of exp_neg_parts
        # The tile and its halo copied out once per frame: rows of the full image are
        # pages apart, and an offset's reads over 18 planes of 30-odd rows each missed
        # the TLB; the copies are contiguous and stay in L2 for all (2r+1)² offsets.
        y_end = y_begin + rows + 2 * pad
        x_end = x_begin + cols + 2 * pad
        if not np.any(values[:, :, y_begin:y_end, x_begin:x_end]) and not (
                want_variance and np.any(variances[:, :, y_begin:y_end, x_begin:x_end])):
            continue  # every candidate is 0, so is the weighted mean: out stays 0, exactly
        p_values = values[0, :, y_begin:y_end, x_begin:x_end].copy()
        p_variances = variances[0, :, y_begin:y_end, x_begin:x_end].copy()
        p_features = features[0, :, y_begin:y_end, x_begin:x_end].copy()
        p_feature_variances = feature_variances[0, :, y_begin:y_end, x_begin:x_end].copy()
        for s in range(frames):
            q_values = values[s, :, y_begin:y_end, x_begin:x_end].copy()
            q_variances = variances[s, :, y_begin:y_end, x_begin:x_end].copy()
            q_features = features[s, :, y_begin:y_end, x_begin:x_end].copy()
            q_feature_variances = feature_variances[s, :, y_begin:y_end, x_begin:x_end].copy()
            q_valid = valid[s, y_begin:y_end, x_begin:x_end].copy()
            if not np.any(q_valid):
                continue  # no candidate of frame s may contribute to this tile
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    # Δ² for every pixel pair (p + n, q + n) the tile's patches touch.
                    for ly in range(rows + 2 * f):
                        py = pad - f + ly
                        qy = py + dy
                        row = delta2[ly]
                        if channels == 3:  # colour, the three channels in one pass
                            a_p = p_values[0, py, px0 - f:px0 - f + span]
                            b_p = p_values[1, py, px0 - f:px0 - f + span]
                            c_p = p_values[2, py, px0 - f:px0 - f + span]
                            a_q = q_values[0, qy, px0 - f + dx:px0 - f + dx + span]
                            b_q = q_values[1, qy, px0 - f + dx:px0 - f + dx + span]
                            c_q = q_values[2, qy, px0 - f + dx:px0 - f + dx + span]
                            va_p = p_variances[0, py, px0 - f:px0 - f + span]
                            vb_p = p_variances[1, py, px0 - f:px0 - f + span]
                            vc_p = p_variances[2, py, px0 - f:px0 - f + span]
                            va_q = q_variances[0, qy, px0 - f + dx:px0 - f + dx + span]
                            vb_q = q_variances[1, qy, px0 - f + dx:px0 - f + dx + span]
                            vc_q = q_variances[2, qy, px0 - f + dx:px0 - f + dx + span]
                            for lx in range(span):
                                row[lx] = (_delta2(a_p[lx], a_q[lx], va_p[lx], va_q[lx], k_c2, eps)
                                           + _delta2(b_p[lx], b_q[lx], vb_p[lx], vb_q[lx], k_c2, eps)
                                           + _delta2(c_p[lx], c_q[lx], vc_p[lx], vc_q[lx], k_c2, eps))
                            continue
                        row[:] = 0.0
                        for i in range(channels):
                            u_p = p_values[i, py, px0 - f:px0 - f + span]
                            u_q = q_values[i, qy, px0 - f + dx:px0 - f + dx + span]
                            var_p = p_variances[i, py, px0 - f:px0 - f + span]
                            var_q = q_variances[i, qy, px0 - f + dx:px0 - f + dx + span]
                            for lx in range(span):
                                row[lx] += _delta2(u_p[lx], u_q[lx], var_p[lx], var_q[lx], k_c2, eps)
                    # Vertical box sums, running down the tile: safe because every Δ² is
                    # capped, so no huge value can swamp the small ones it passes.
                    row = vertical[0]
                    row[:] = delta2[0]
                    for k in range(1, 2 * f + 1):
                        below = delta2[k]
                        for lx in range(span):
                            row[lx] += below[lx]
                    for ly in range(1, rows):
                        row = vertical[ly]
                        above = vertical[ly - 1]
                        leaving = delta2[ly - 1]
                        entering = delta2[ly + 2 * f]
                        for lx in range(span):
                            row[lx] = above[lx] + (entering[lx] - leaving[lx])
                    for ly in range(rows):
                        y = y_begin + ly
                        py = pad + ly
                        qy = py + dy
                        # Φ² = max_j Φ_j²  (x innermost in every loop here, so it vectorises)
                        phi2[:] = -cap
                        for j in range(groups):
                            # ‖f_j(p) − f_j(q)‖² − (Var_j[p] + min(Var_j[p], Var_j[q])), with Var_j
                            # the variance summed over the feature's channels: the expected
                            # noise in a squared vector difference.
                            fv_p = p_feature_variances[j, py, px0:px0 + cols]
                            fv_q = q_feature_variances[j, qy, px0 + dx:px0 + dx + cols]
                            norm = inv_feature_norm[j, y, x_begin:x_begin + cols]
                            first = group_start[j]
                            if group_start[j + 1] - first == 3:  # colour and vector features, fused
                                a_p = p_features[first, py, px0:px0 + cols]
                                a_q = q_features[first, qy, px0 + dx:px0 + dx + cols]
                                b_p = p_features[first + 1, py, px0:px0 + cols]
                                b_q = q_features[first + 1, qy, px0 + dx:px0 + dx + cols]
                                c_p = p_features[first + 2, py, px0:px0 + cols]
                                c_q = q_features[first + 2, qy, px0 + dx:px0 + dx + cols]
                                for x in range(cols):
                                    da = a_p[x] - a_q[x]
                                    db = b_p[x] - b_q[x]
                                    dc = c_p[x] - c_q[x]
                                    phi2_j = (da * da + db * db + dc * dc - (fv_p[x] + min(fv_p[x], fv_q[x]))) * norm[x]
                                    phi2[x] = max(phi2[x], phi2_j if phi2_j < cap else cap)
                            elif group_start[j + 1] - first == 1:  # depth, visibility
                                a_p = p_features[first, py, px0:px0 + cols]
                                a_q = q_features[first, qy, px0 + dx:px0 + dx + cols]
                                for x in range(cols):
                                    da = a_p[x] - a_q[x]
                                    phi2_j = (da * da - (fv_p[x] + min(fv_p[x], fv_q[x]))) * norm[x]
                                    phi2[x] = max(phi2[x], phi2_j if phi2_j < cap else cap)
                            else:
                                for x in range(cols):
                                    feature_distance[x] = -(fv_p[x] + min(fv_p[x], fv_q[x]))
                                for k in range(first, group_start[j + 1]):
                                    f_p = p_features[k, py, px0:px0 + cols]
                                    f_q = q_features[k, qy, px0 + dx:px0 + dx + cols]
                                    for x in range(cols):
                                        diff = f_p[x] - f_q[x]
                                        feature_distance[x] += diff * diff
                                for x in range(cols):
                                    phi2_j = feature_distance[x] * norm[x]
                                    phi2[x] = max(phi2[x], phi2_j if phi2_j < cap else cap)
                        # d_c² by the horizontal box sum; min(w_c, w_f) = exp(−max(max(0, d_c²), Φ²))
                        box = vertical[ly]
                        if f == 3:  # the paper's patch, its seven taps in one vectorised pass
                            for x in range(cols):
                                total = (box[x] + box[x + 1] + box[x + 2] + box[x + 3]
                                         + box[x + 4] + box[x + 5] + box[x + 6])
                                d_c2 = max(np.float32(0.0), total * patch_norm)
                                distance[x] = max(d_c2, phi2[x])
                                w[x], exponent_bits[x] = exp_neg_parts(distance[x])
                        else:
                            distance[:] = 0.0
                            for k in range(2 * f):
                                for x in range(cols):
                                    distance[x] += box[x + k]
                            last = box[2 * f:2 * f + cols]  # the last tap, added in the loop below
                            for x in range(cols):
                                d_c2 = max(np.float32(0.0), (distance[x] + last[x]) * patch_norm)
                                distance[x] = max(d_c2, phi2[x])
                                w[x], exponent_bits[x] = exp_neg_parts(distance[x])
                        # w = exp(−distance), 0 where the candidate may not contribute.
                        contributes = q_valid[qy, px0 + dx:px0 + dx + cols]
                        for x in range(cols):
                            w[x] = w[x] * scale[x] * contributes[x] if distance[x] < _EXP_LIMIT else np.float32(0.0)
                        den = denominator[ly]
                        if channels == 3 and not want_variance:  # the common case, fused
                            u_0 = q_values[0, qy, px0 + dx:px0 + dx + cols]
                            u_1 = q_values[1, qy, px0 + dx:px0 + dx + cols]
                            u_2 = q_values[2, qy, px0 + dx:px0 + dx + cols]
                            acc_0, acc_1, acc_2 = numerator[0, ly], numerator[1, ly], numerator[2, ly]
                            for x in range(cols):
                                den[x] += w[x]
                                acc_0[x] += w[x] * u_0[x]
                                acc_1[x] += w[x] * u_1[x]
                                acc_2[x] += w[x] * u_2[x]
                            continue
                        for x in range(cols):
                            den[x] += w[x]
                        for i in range(channels):
                            u_q = q_values[i, qy, px0 + dx:px0 + dx + cols]
                            acc = numerator[i, ly]
                            for x in range(cols):
                                acc[x] += w[x] * u_q[x]
                            if want_variance:
                                var_q = q_variances[i, qy, px0 + dx:px0 + dx + cols]
                                acc_var = numerator_var[i, ly]
                                for x in range(cols):
                                    acc_var[x] += w[x] * w[x] * var_q[x]
        for ly in range(rows):
            for x in range(cols):
                # The centre pixel has weight 1 (d_c² ≤ 0, Φ² ≤ 0), so this is ≥ 1.
                norm_x = denominator[ly, x]
                for i in range(channels):
                    out[y_begin + ly, x_begin + x, i] = numerator[i, ly, x] / norm_x
                    if want_variance:
                        out_variance[y_begin + ly, x_begin + x, i] = numerator_var[i, ly, x] / (norm_x * norm_x)
    return out, out_variance
