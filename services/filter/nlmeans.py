"""Joint NL-means of Rousselle, Manzi and Zwicker 2013 over a spatio-temporal window
(seed-notes §4): its parameters, the frames of the window, and their packing into the
layout of the kernel (`kernel.py`, where the equations are).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from services.filter.kernel import HOST_LEVEL2_BYTES, joint_nlmeans_kernel, widest_fitting_tile
from services.store.exr import FLOAT32_MAX


@dataclass(frozen=True)
class NLMeansParams:
    """The paper's parameters (seed-notes §4)."""

    radius: int = 5  # r with the temporal window of three frames
    spatial_radius: int = 10  # r when only one frame is available
    patch: int = 3  # f: patches of side 2f+1
    k_c: float = 0.45
    k_f: float = 0.6
    tau: float = 0.001
    epsilon: float = 1e-10  # ε in Δ², keeps 0/0 out where the variance is zero
    feature_radius: int = 1  # the features' own NL-means prefilter
    feature_patch: int = 3
    feature_k_c: float = 0.45
    # s in Φ_j²'s normaliser k_f² max(τ, ‖∇f_j[p]‖², s Var_j[p]) (kernel.py): a feature
    # difference within its own noise is not a different surface. seed-notes §4 has
    # only τ and the gradient, for features taken as noise-free; at a few spp they are
    # not (behind glass and in mirrors a pixel's paths reach different surfaces), and
    # there the features, compared pixel to pixel without a patch to average their
    # noise, kept each pixel to the few candidates whose paths went the same way. On
    # cornell-glass (docs/MEASUREMENTS.md), of s = 0 (the paper's), 1, 2, 3, 5, 10,
    # 30 and 1000, 10 came within 1% of the lowest relMSE at every spp measured at
    # 320x240 and 640x360; the flicker fell as s grew, but from 30 on the relMSE rose.
    feature_variance_scale: float = 10.0
    # β in Δ²'s denominator, ε + k_c² max(Var_i[p] + Var_i[q], β (V̄[p] + V̄[q])), V̄ the
    # pooled variance's local mean (kernel.py): pairs far less noisy than their
    # surroundings are no longer scored as alike within large noise. On cornell-glass
    # against β = 0 (docs/MEASUREMENTS.md, the same renders), from 2 spp on: at
    # 640x360 the flicker 1-6% lower (8, 32, 64 spp: 0.0192 -> 0.0186, 0.0107 -> 0.0101,
    # 0.0089 -> 0.0084, now below OIDN's) and the relMSE 2-4% lower; at 320x240 the
    # flicker 2-27% lower and the relMSE 0.4-3% lower but at 16 and 32 spp (2% and 0.3%
    # higher); at 1 spp both within 0.4%. β = 0.2 lowered the flicker more and raised
    # the 16-spp relMSE at 320x240 more (4%).
    variance_floor: float = 0.1

    def __post_init__(self):
        for name in ("radius", "spatial_radius", "patch", "feature_radius", "feature_patch"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0 or value > 64:
                raise ValueError(f"NL-means {name} must be an integer in 0..64, got {value!r}")
        for name in ("k_c", "k_f", "tau", "epsilon", "feature_k_c", "variance_floor", "feature_variance_scale"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"NL-means {name} must be a number, got {value!r}")
        for name in ("k_c", "k_f", "tau", "epsilon", "feature_k_c"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"NL-means {name} must be positive and finite, got {value!r}")
        if not (np.isfinite(self.variance_floor) and 0 <= self.variance_floor <= 1):
            raise ValueError(f"NL-means variance_floor must be in 0..1, got {self.variance_floor!r}")
        if not (np.isfinite(self.feature_variance_scale) and self.feature_variance_scale >= 0):
            raise ValueError(f"NL-means feature_variance_scale must be finite and at least 0, "
                             f"got {self.feature_variance_scale!r}")

    def radius_for(self, frames: int) -> int:
        """r for a window of `frames` frames. The paper gives three frames r = 5 (363
        candidates) and one frame r = 10 (441). Two frames, at a job's first and last
        frame or where a component's motion is known one way only, get the smallest r
        with at least the three frames' candidates (r = 7: 450), at most the one
        frame's r (but never below the three frames'). With r = 5 they had 242
        candidates: on cornell-glass, whose flicker is measured over frames 0-2, those
        end frames were worse than the spatial filter alone at 1-4 spp, and r = 7 took
        5-21% off the flicker at 1-16 spp at 640x360 (docs/MEASUREMENTS.md)."""
        if frames >= 3:
            return self.radius
        if frames <= 1:
            return self.spatial_radius
        candidates = 3 * (2 * self.radius + 1) ** 2
        radius = self.radius
        while frames * (2 * radius + 1) ** 2 < candidates and radius < self.spatial_radius:
            radius += 1
        return radius


@dataclass
class WindowFrame:
    """One frame of the window as seen from frame t (already warped to t): the
    signal u and its variance (H, W, C), the features and their variances
    (H, W, F, each a dict name -> (H, W, c)), and where it may contribute (H, W)."""

    value: np.ndarray
    variance: np.ndarray
    valid: np.ndarray
    features: dict[str, np.ndarray]
    feature_variances: dict[str, np.ndarray]
    # ‖∇f_j‖² per feature, needed of frame t only; computed when absent.
    feature_gradients: dict[str, np.ndarray] | None = None


@dataclass
class PackedWindow:
    """A window in the kernel's layout (`kernel.py`): frames first, every image
    channel-planar and padded by `pad` = r + f on each side with its edges replicated.
    The frames are window[0] (frame t, whose pixels are the centres) and then the
    frames whose pixels are candidates."""

    values: np.ndarray  # (S, C, H + 2 pad, W + 2 pad)
    variances: np.ndarray  # (S, C, ...), ≥ 0
    valid: np.ndarray  # (S, ...), 1 where a candidate may contribute, 0 elsewhere and in the pad
    features: np.ndarray  # (S, P, ...), the channels of every feature the window compares
    feature_variances: np.ndarray  # (S, F, ...), each feature's variance summed over its channels, ≥ 0
    group_start: np.ndarray  # (F + 1,) int64, the first plane of each feature in `features`
    inv_feature_norm: np.ndarray  # (F, H, W), 1 / (k_f² max(τ, ‖∇f_j[p]‖², s Var_j[p])) at frame t's p
    height: int
    width: int
    pad: int
    # The frame that holds frame t's pixels again, as candidates: the centres' values,
    # features and feature variances, with the pooled variances where window[0] holds
    # each centre's own (`WindowPacker`), 0 where no frame does. The centres take V̄
    # (kernel.py) from its variances, not from their own, which a firefly's would raise
    # all around it; the kernel reads the planes it shares with window[0] from the
    # centres' tile copies instead of copying them again.
    centres_as_candidates: int = 0


@njit(parallel=True, nogil=True, fastmath=False, cache=True)
def pack_into(out, image, pad, summed):
    """out (P, H + 2 pad, W + 2 pad) <- image (H, W, C), channel-planar with the edges
    replicated into the pad; with `summed`, one plane Σ_c max(image_c, 0) (a
    feature's total variance)."""
    height, width, channels = image.shape
    for yp in prange(height + 2 * pad):
        y = min(max(yp - pad, 0), height - 1)
        for xp in range(width + 2 * pad):
            x = min(max(xp - pad, 0), width - 1)
            if summed:
                total = np.float32(0.0)
                for c in range(channels):
                    total += max(image[y, x, c], np.float32(0.0))
                out[0, yp, xp] = total
            else:
                for c in range(channels):
                    out[c, yp, xp] = image[y, x, c]


def _planar_padded(arrays: list[np.ndarray], pad: int, summed: bool = False) -> np.ndarray:
    """Each frame's (H, W, C) arrays, concatenated along channels -> (S, P, H + 2 pad,
    W + 2 pad) with edges replicated; `summed` makes one plane per array."""
    height, width = arrays[0][0].shape[:2]
    planes = sum(1 if summed else a.shape[-1] for a in arrays[0])
    out = np.empty((len(arrays), planes, height + 2 * pad, width + 2 * pad), np.float32)
    # Frames of a window share arrays (frame t's features, or frame t as centres and
    # as candidates): those planes are copied, not packed again.
    packed: dict[int, np.ndarray] = {}
    for s, frame_arrays in enumerate(arrays):
        plane = 0
        for array in frame_arrays:
            count = 1 if summed else array.shape[-1]
            target = out[s, plane:plane + count]
            if id(array) in packed:
                target[...] = packed[id(array)]
            else:
                pack_into(target, np.asarray(array, np.float32), pad, summed)  # views packed as they are
                packed[id(array)] = target
            plane += count
    return out


def feature_gradient_norm(feature: np.ndarray) -> np.ndarray:
    """‖∇f[p]‖², central differences summed over the feature's channels, (H, W)."""
    feature = np.asarray(feature, np.float32)
    total = np.zeros(feature.shape[:2], np.float32)
    for axis in (0, 1):
        if feature.shape[axis] > 1:
            total += np.sum(np.gradient(feature, axis=axis) ** 2, axis=-1)
    return total


def inverse_feature_norm(gradient: np.ndarray, summed_variance: np.ndarray, k_f: float, tau: float,
                         variance_scale: float) -> np.ndarray:
    """1 / (k_f² max(τ, ‖∇f_j[p]‖², s Var_j[p])), the scale of Φ_j² at each pixel p of
    frame t, elementwise: (F, H, W) for the window's F features, or (H, W) for one;
    `summed_variance` is Var_j, the planes the window packs for Φ²."""
    noise = variance_scale * summed_variance
    return (1.0 / (k_f * k_f * np.maximum(tau, np.maximum(gradient, noise)))).astype(np.float32)


def group_starts(sizes: list[int]) -> np.ndarray:
    """The first plane of each feature, and the end, from their channel counts."""
    return np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)


def local_variance_floor(window: PackedWindow, patch: int, variance_floor: float) -> np.ndarray:
    """β V̄ of kernel.py for every frame of a packed window, (S, H + 2 pad, W + 2 pad):
    the variance's mean over its channels and over the (2f+1)² pixels around, edges
    replicated, times β = `variance_floor` (all 0 for β = 0); in the pad, the edge
    pixels' own, as the pad's values and variances are."""
    frames, pad = window.variances.shape[0], window.pad
    if variance_floor == 0:
        return np.zeros((frames,) + window.variances.shape[2:], np.float32)
    side = 2 * patch + 1

    def padded_floor(slot: int) -> np.ndarray:
        inside = window.variances[slot, :, pad:pad + window.height, pad:pad + window.width]
        # in float64: pooled variances reach the largest float32, whose sums overflow
        mean = inside.mean(axis=0, dtype=np.float64) * variance_floor
        floor = np.minimum(cv2.blur(mean, (side, side), borderType=cv2.BORDER_REPLICATE), FLOAT32_MAX)
        return cv2.copyMakeBorder(floor.astype(np.float32), pad, pad, pad, pad, cv2.BORDER_REPLICATE)

    floors = np.empty((frames,) + window.variances.shape[2:], np.float32)
    for slot in range(1, frames):
        floors[slot] = padded_floor(slot)
    # the centres' is made once: a candidates' slot's where that holds their noise
    floors[0] = floors[window.centres_as_candidates] if window.centres_as_candidates else padded_floor(0)
    return floors


def filter_packed(window: PackedWindow, radius: int, patch: int, k_c: float, epsilon: float,
                  want_variance: bool = False, variance_floor: float = 0.0,
                  tile_columns: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """Filter a packed window's frame t: (filtered (H, W, C), its variance or None);
    `variance_floor`: β of kernel.py (0: Δ² as RMZ13 has it); `tile_columns`: the
    kernel's tile width, by default the one for this host's L2 cache (the result is
    the same either way)."""
    if radius < 0 or patch < 0 or window.pad < radius + patch:
        raise ValueError(f"a window padded by {window.pad} pixels holds radius + patch up to {window.pad}, got radius "
                         f"{radius} and patch {patch}")
    if tile_columns is None:
        tile_columns = widest_fitting_tile(HOST_LEVEL2_BYTES, window.pad)
    out, out_variance = joint_nlmeans_kernel(window.values, window.variances,
                                             local_variance_floor(window, patch, variance_floor),
                                             window.valid, window.features,
                                             window.feature_variances, window.group_start, window.inv_feature_norm,
                                             window.height, window.width, window.pad, radius, patch,
                                             np.float32(k_c), np.float32(epsilon), want_variance, tile_columns,
                                             window.centres_as_candidates)
    return out, (out_variance if want_variance else None)


def _check_window(window: list[WindowFrame], feature_names: list[str]) -> None:
    """Raise ValueError naming the frame and the array whose shape does not fit the
    window's: the packing writes each into buffers sized from frame t's."""
    if not window:
        raise ValueError("a window needs frame t at least")
    value = window[0].value
    if value.ndim != 3 or value.shape[-1] < 1:
        raise ValueError(f"frame t's values must be (height, width, channels), got shape {value.shape}")
    expected = {"value": value.shape, "variance": value.shape, "valid": value.shape[:2]}
    for name in feature_names:
        feature = window[0].features.get(name)
        if (feature is None or feature.ndim != 3 or feature.shape[:2] != value.shape[:2]
                or feature.shape[-1] not in (1, 3)):
            raise ValueError(f"frame t's feature {name!r} must be ({value.shape[0]}, {value.shape[1]}, 1 or 3), got "
                             f"{None if feature is None else feature.shape}")
        expected[f"feature {name!r}"] = feature.shape
        expected[f"variance of feature {name!r}"] = feature.shape
    for s, frame in enumerate(window):
        arrays = {"value": frame.value, "variance": frame.variance, "valid": frame.valid,
                  **{f"feature {n!r}": frame.features.get(n) for n in feature_names},
                  **{f"variance of feature {n!r}": frame.feature_variances.get(n) for n in feature_names}}
        for what, array in arrays.items():
            shape = None if array is None else np.shape(array)
            if shape != expected[what]:
                raise ValueError(f"window frame {s}: {what} of shape {shape} does not fit frame t's {expected[what]}")


def pack_window(window: list[WindowFrame], pad: int, k_f: float, tau: float,
                feature_names: list[str] | None = None,
                feature_variance_scale: float = NLMeansParams.feature_variance_scale) -> PackedWindow:
    """WindowFrames (window[0] frame t) in the kernel's layout, padded by `pad`."""
    _check_window(window, feature_names or [])
    centre = window[0]
    height, width = centre.value.shape[:2]
    values = _planar_padded([[frame.value] for frame in window], pad)
    variances = _planar_padded([[np.maximum(frame.variance, 0)] for frame in window], pad)
    valid = np.zeros((len(window), height + 2 * pad, width + 2 * pad), np.float32)
    for s, frame in enumerate(window):
        valid[s, pad:pad + height, pad:pad + width] = frame.valid > 0  # 1 or 0: w is multiplied by it
    # A feature with one value over the whole window has Φ_j² ≤ 0 everywhere, which
    # never raises max(max(0, d_c²), Φ²): leaving it out changes no weight.
    first_value = lambda n: centre.features[n].flat[0]
    feature_names = [n for n in (feature_names or [])
                     if not all(np.all(frame.features[n] == first_value(n)) for frame in window)]
    if feature_names:
        features = _planar_padded([[frame.features[n] for n in feature_names] for frame in window], pad)
        feature_variances = _planar_padded([[frame.feature_variances[n] for n in feature_names]
                                            for frame in window], pad, summed=True)
        group_start = group_starts([centre.features[n].shape[-1] for n in feature_names])
        gradients = centre.feature_gradients or {}
        inv_feature_norm = inverse_feature_norm(
            np.stack([gradients[n] if n in gradients else feature_gradient_norm(centre.features[n])
                      for n in feature_names]),
            feature_variances[0, :, pad:pad + height, pad:pad + width], k_f, tau, feature_variance_scale)
    else:
        features = np.zeros((len(window), 0) + values.shape[2:], np.float32)
        feature_variances = features
        group_start = np.zeros(1, np.int64)
        inv_feature_norm = np.zeros((0, 1, 1), np.float32)
    return PackedWindow(values, variances, valid, features, feature_variances, group_start, inv_feature_norm,
                        height, width, pad)


def joint_nlmeans(window: list[WindowFrame], radius: int, patch: int, k_c: float, k_f: float,
                  tau: float, epsilon: float, feature_names: list[str] | None = None,
                  want_variance: bool = False,
                  feature_variance_scale: float = NLMeansParams.feature_variance_scale,
                  variance_floor: float = 0.0) -> tuple[np.ndarray, np.ndarray | None]:
    """Filter window[0] (frame t) with candidates from every frame of the window.
    Returns (filtered (H, W, C), its variance Σ w² Var / (Σ w)² or None)."""
    return filter_packed(pack_window(window, radius + patch, k_f, tau, feature_names, feature_variance_scale),
                         radius, patch, k_c, epsilon, want_variance, variance_floor)
