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

The deviation is also spread over its 5x5 neighbourhood (twice its mean there,
where that is more): where a pixel's paths land on two surfaces at random, as at the
edge of the lamp's highlight in the metal ball, the pixels of the majority match
their median exactly and so were taken as noise-free, and weighed only each other;
each pixel then came out as its own samples' kind, a new pattern every frame.
Spread, the whole scatter is noise, and straight edges with no jump within two
pixels stay exact. From 2 spp on, over five frames at 640x360 (512-spp reference),
the flicker fell 14% at 2 spp and 8% at 4, the relMSE 5% at both; at 320x240 the
relMSE 0.4-5% at 2-16 spp; at 160x120, where edges are more of the image, it rose
2-2.5% at 2-4 spp and stayed within 0.5% from 8 to 256 spp.

The components that hold an emitter's outline keep their features unspread
(`stage.keeps_exact_features`): there the hit-or-miss pattern is the outline itself,
between a lamp and a surface far darker, which the colour cannot hold apart (the
pooled variance of such a mix is as large as its contrast), and spread, the lamp bled
over its edge. That is the emission, the emitter seen directly, at every spp, and at
1 spp also the residual, which holds the lamp seen through the balls (at 1 spp every
pixel of that blob's outline is one sample's hit or miss). Measured on cornell-glass
with the spread for every component, then without it for these (relMSE): at 1 spp,
at 320x240 0.0346 against 0.0111 (the emission's error 12x), at 160x120 0.110
against 0.0256; the residual spread at 1 spp as well took the flicker
over five frames at 640x360 from 0.072 to 0.048, but put 12% on the relMSE at
320x240 and 2.9x at 160x120. Against the spread for none at 1 spp, this took 13%,
10%, 5% off the relMSE at 640x360, 320x240, 160x120 (and 6%, 3%, 2% off the
flicker). From 2 spp on, the emission's features unspread took 1.7% off the relMSE
and 10% off the flicker at 2 spp at 320x240, and elsewhere moved the relMSE by at
most 1.1% (always down) and the flicker by -4.5% to +1.8%.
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


# A feature's deviation from its median counts over this neighbourhood, at this
# multiple of its mean there (the module's docstring says why and what it measured).
SCATTER_SIDE = 5
SCATTER_WEIGHT = np.float32(2.0)


def feature_noise_floor(feature: np.ndarray, spp: int, spread: bool = True) -> np.ndarray:
    """The least variance a feature of a render of `spp` samples per pixel is taken to
    have, (H, W, C): `one_sample_variance` over the spp, where `spread` at least
    SCATTER_WEIGHT times its mean over the SCATTER_SIDE² pixels around."""
    deviation = one_sample_variance(feature)
    if spread:
        scatter = np.stack([cv2.blur(np.ascontiguousarray(deviation[..., c]), (SCATTER_SIDE, SCATTER_SIDE),
                                     borderType=cv2.BORDER_REPLICATE) for c in range(deviation.shape[-1])], axis=-1)
        deviation = np.maximum(deviation, SCATTER_WEIGHT * scatter)
    return deviation / np.float32(spp)


def prefiltered_features(layers: dict[str, np.ndarray], names: list[str], params: NLMeansParams,
                         scale_of_depth: float, spp: int = 1, spread: bool = True
                         ) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Each feature NL-means filtered on its own frame; returns (features, variances).
    A feature that is constant over the frame passes through unchanged (the filter
    would return it exactly); the others' variance is at least `feature_noise_floor`
    for `spp`, the render's samples per pixel, and `spread`."""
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
        variance = np.maximum(variance, feature_noise_floor(value, spp, spread))
        frame = WindowFrame(value, variance, np.ones(value.shape[:2], np.float32), {}, {})
        filtered, filtered_variance = joint_nlmeans([frame], params.feature_radius, params.feature_patch,
                                                    params.feature_k_c, params.k_f, params.tau, params.epsilon,
                                                    want_variance=True)
        features[name], variances[name] = filtered, filtered_variance
    return features, variances
