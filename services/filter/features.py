"""The features of the joint filter (seed-notes §4): albedo, normal, depth and
visibility of the first non-specular vertex. They are assumed noise-free, so each is
first denoised by NL-means on its own (r = 1, f = 3, k_c = 0.45); the variance left
after that, Σ w² Var / (Σ w)², is what the feature distance subtracts.

At 1 spp the render has no sample variance to give a feature and gives it 0, yet the
features are noisy there too: behind glass, each pixel's one path was refracted or
reflected at random, so the first non-specular vertex, and with it every feature,
jumps between two surfaces from pixel to pixel. Taken as exact, that noise stopped
the filter at every other pixel (cornell-glass, 1 spp: the light seen through the
glass ball, the residual, kept its single-sample hits; relMSE 0.28). The squared
deviation from the 3x3 median stands in for the variance then (relMSE 0.032): it
is large at such isolated pixels but zero on either side of a straight edge, which
the render's alternative, the spread over the neighbourhood, counts as noise.

A few spp do not end it: of a pixel's two paths behind glass, both go the same way
half of the time, and the render's sample variance is then 0 at a pixel whose
feature is one surface's where its neighbours' are a mix. So the variance is at least
that deviation over the spp (the variance of a mean of spp samples each that far
off), which fades as the render's own estimate becomes sound. On cornell-glass
(16384-spp reference) it took 12% off the filtered relMSE at 2 spp, 2-3% at 4-16 and
nothing measurable from 64 on, at 320x240 and 640x360.
"""
from __future__ import annotations

import cv2
import numpy as np

from services.filter.nlmeans import NLMeansParams, WindowFrame, joint_nlmeans

# Position is left out: depth carries the same geometric edges in one channel.
FEATURE_NAMES = ("albedo", "normal", "depth", "visibility")


def available_features(layers: dict[str, np.ndarray]) -> list[str]:
    return [name for name in FEATURE_NAMES if name in layers and f"{name}.var" in layers]


def depth_scale(layers: dict[str, np.ndarray]) -> float:
    """Depth divided by the largest depth of frame t, so that its differences are on
    the same footing as the other features and τ means the same in every scene."""
    depth = layers.get("depth")
    if depth is None:
        return 1.0
    finite = depth[np.isfinite(depth) & (depth > 0)]
    return float(finite.max()) if finite.size else 1.0


def one_sample_variance(feature: np.ndarray) -> np.ndarray:
    """(f − median₃ₓ₃(f))² per channel, (H, W, C): the variance of a feature that the
    render could not estimate (1 spp)."""
    feature = np.asarray(feature, np.float32)
    if min(feature.shape[:2]) < 3:
        return np.zeros_like(feature)
    median = np.stack([cv2.medianBlur(np.ascontiguousarray(feature[..., c]), 3) for c in range(feature.shape[-1])],
                      axis=-1)
    return (feature - median) ** 2


def prefiltered_features(layers: dict[str, np.ndarray], names: list[str], params: NLMeansParams,
                         scale_of_depth: float, spp: int = 1) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Each feature NL-means filtered on its own frame; returns (features, variances).
    A feature that is constant over the frame passes through unchanged (the filter
    would return it exactly); the others' variance is at least `one_sample_variance`
    over `spp`, the render's samples per pixel."""
    features, variances = {}, {}
    for name in names:
        value = np.asarray(layers[name], np.float32)
        variance = np.maximum(np.asarray(layers[f"{name}.var"], np.float32), 0.0)
        if name == "depth":
            value = value / scale_of_depth
            variance = variance / (scale_of_depth * scale_of_depth)
        if np.ptp(value) == 0:
            features[name], variances[name] = value, variance
            continue
        variance = np.maximum(variance, one_sample_variance(value) / np.float32(spp))
        frame = WindowFrame(value, variance, np.ones(value.shape[:2], np.float32), {}, {})
        filtered, filtered_variance = joint_nlmeans([frame], params.feature_radius, params.feature_patch,
                                                    params.feature_k_c, params.k_f, params.tau, params.epsilon,
                                                    want_variance=True)
        features[name], variances[name] = filtered, filtered_variance
    return features, variances
