"""Variational optical flow between two HDR images (seed-notes §3, after Brox et al.
2004), built from OpenCV: DIS gives the coarse-to-fine start, and
`cv2.VariationalRefinement` minimises the robust energy at full resolution.

The paper's energy and OpenCV's, side by side:

    paper:   E(v) = ∫ Ψ(|I1(x+v) − I0(x)|²) + λ Ψ(|∇v|²) dx,      Ψ(s²) = sqrt(s² + ε²)
    OpenCV:  E(v) = ∫ δ Ψ(E_I) + γ Ψ(E_G) + α Ψ(E_S) dx,         same Ψ, same ε

so δ = 1 (brightness constancy), γ = 0 (the paper has no gradient-constancy term),
α = λ and epsilon = ε = 0.001. OpenCV divides the brightness term by |∇I|² + ζ²
(ζ = 0.1), the normalisation of Zimmer, Bruhn and Weickert 2011 that seed-notes §3
asks for: the data term then measures a displacement in pixels, independent of image
contrast, so λ carries over without rescaling as long as the grey values span
0..255 (where ζ = 0.1 is small against real gradients). λ = 0.75 by default, 0.25
for indirect irradiance that carries caustics.

OpenCV wants grey, not HDR colour: `log_grey` takes log luminance and maps it to
0..255 with one affine map shared by both frames (brightness constancy needs the
same map), without clipping, so highlights keep their gradients. Only DIS, which
takes 8 bits, sees a clipped copy; the refinement works on the float image.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from services.flow.warp import warp

LUMINANCE = np.array([0.2126, 0.7152, 0.0722], np.float32)  # Rec. 709
DEFAULT_SMOOTHNESS = 0.75
CAUSTIC_SMOOTHNESS = 0.25
# DIS needs a few patches per side; below this the refinement starts from zero motion.
DIS_MIN_SIDE = 16


@dataclass(frozen=True)
class FlowParams:
    smoothness: float = DEFAULT_SMOOTHNESS  # λ
    epsilon: float = 0.001  # ε of the robust penaliser Ψ
    # One fixed-point pass of five SOR sweeps at full resolution: on the 512x512 bench
    # pair it takes DIS's 0.086 px to 0.068 px in ~7 ms; a second pass (0.058 px)
    # costs another ~4 ms, over the 25 ms per pair budget on two cores.
    fixed_point_iterations: int = 1
    sor_iterations: int = 5
    # DIS's ultrafast preset stops at 1/4 resolution (finest scale 2), which misses
    # small moving objects: a 30x36 px square moving 6 px came out 0.6 px slow.
    # Stopping at 1/2 resolution recovers it to 0.07 px for ~4 ms more at 512x512.
    dis_finest_scale: int = 1
    # Noise left in the grey image (in grey levels of 0..255) after pre-smoothing. The
    # cap is low on purpose: on noisy synthetic pairs a Gaussian of 1-1.5 px lowered
    # the endpoint error by up to ~10%, wider ones erased texture and raised it.
    noise_target: float = 1.0
    max_presmooth_sigma: float = 1.5

    def __post_init__(self):
        if not (self.smoothness > 0 and self.epsilon > 0):
            raise ValueError(f"flow smoothness and epsilon must be positive, got {self.smoothness}, {self.epsilon}")
        if self.fixed_point_iterations < 1 or self.sor_iterations < 1:
            raise ValueError("flow iteration counts must be at least 1")


@dataclass
class FlowResult:
    forward: np.ndarray  # (H, W, 2) motion t -> t+1 at the pixels of t
    backward: np.ndarray  # (H, W, 2) motion t+1 -> t at the pixels of t+1
    forward_valid: np.ndarray  # (H, W) 1 where forward-backward consistent
    backward_valid: np.ndarray
    presmooth_sigma: float  # Gaussian sigma (px) applied against sampling noise


def luminance(image: np.ndarray) -> np.ndarray:
    return np.maximum(np.asarray(image, np.float32)[..., :3] @ LUMINANCE, 0.0)


def log_grey(image_t: np.ndarray, image_t1: np.ndarray,
             var_t: np.ndarray | None = None, var_t1: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, float]:
    """Both frames as float32 grey on a common 0..255 scale of log luminance, and the
    median per-pixel noise of that grey (in grey levels) from the variance layers."""
    lum_t, lum_t1 = luminance(image_t), luminance(image_t1)
    mean = float(np.mean(lum_t) + np.mean(lum_t1)) / 2
    # The offset keeps log finite at black pixels and stops the noise of near-black
    # pixels from dominating: 0.1% of the mean is below anything visible.
    offset = 1e-3 * mean + 1e-12
    log_t, log_t1 = np.log(lum_t + offset), np.log(lum_t1 + offset)
    # The robust range from at most ~2^16 evenly spaced pixels: as good as all of them.
    both = np.concatenate([log_t.ravel(), log_t1.ravel()])
    lo, hi = np.percentile(both[:: max(1, both.size >> 16)], [0.1, 99.9])
    if not hi - lo > 1e-6:
        return np.zeros_like(log_t), np.zeros_like(log_t1), 0.0
    scale = 255.0 / (hi - lo)
    grey_t = ((log_t - lo) * scale).astype(np.float32)
    grey_t1 = ((log_t1 - lo) * scale).astype(np.float32)
    noise = 0.0
    if var_t is not None and var_t1 is not None:
        # d log(L + o) = dL / (L + o); var L = Σ w_i² var_i for independent channels.
        sigma = [np.sqrt(np.maximum(np.asarray(v, np.float32)[..., :3], 0) @ (LUMINANCE ** 2)) / (lum + offset)
                 for v, lum in ((var_t, lum_t), (var_t1, lum_t1))]
        noise = float(np.median(np.concatenate([s.ravel() for s in sigma])[:: max(1, both.size >> 16)])) * scale
    return grey_t, grey_t1, noise


def presmooth_sigma(noise: float, params: FlowParams) -> float:
    """Gaussian sigma that brings white noise of std `noise` down to the target: a
    Gaussian of sigma s (s ≳ 1 px) divides its std by 2·sqrt(π)·s. A blur commutes
    with translation, so it does not bias the motion it lets through."""
    if noise <= params.noise_target:
        return 0.0
    return float(min(params.max_presmooth_sigma, noise / (2 * math.sqrt(math.pi) * params.noise_target)))


def _blur(grey: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return grey
    return cv2.GaussianBlur(grey, (0, 0), sigmaX=sigma, sigmaY=sigma, borderType=cv2.BORDER_REPLICATE)


def estimate_flow(grey_0: np.ndarray, grey_1: np.ndarray, params: FlowParams = FlowParams()) -> np.ndarray:
    """Motion v with grey_1(x + v(x)) ≈ grey_0(x), (H, W, 2) float32, x right, y down."""
    height, width = grey_0.shape
    if min(height, width) >= DIS_MIN_SIDE:
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        dis.setFinestScale(params.dis_finest_scale)
        dis.setVariationalRefinementIterations(0)  # refined once, below, with the paper's energy
        to_8bit = lambda g: np.clip(np.rint(g), 0, 255).astype(np.uint8)
        flow = dis.calc(to_8bit(grey_0), to_8bit(grey_1), None)
    else:
        flow = np.zeros((height, width, 2), np.float32)
    refine = cv2.VariationalRefinement_create()
    refine.setDelta(1.0)
    refine.setGamma(0.0)
    refine.setAlpha(params.smoothness)
    refine.setEpsilon(params.epsilon)
    refine.setFixedPointIterations(params.fixed_point_iterations)
    refine.setSorIterations(params.sor_iterations)
    flow = refine.calc(np.ascontiguousarray(grey_0), np.ascontiguousarray(grey_1), flow)
    return np.nan_to_num(flow, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)


def consistency_mask(flow_ab: np.ndarray, flow_ba: np.ndarray) -> np.ndarray:
    """1 where going a -> b and back lands near the start (Sundaram, Brox and Keutzer
    2010): |v_ab + v_ba(x + v_ab)|² < 0.01 (|v_ab|² + |v_ba(x + v_ab)|²) + 0.5.
    Occluded and disoccluded pixels fail it, as do targets outside the image. (Their
    second test, on the flow gradient, rejected ~10% of a static, noise-free
    background and far more at low spp, so it is left out.)"""
    back, inside = warp(flow_ba, flow_ab)
    return _consistent(np.ascontiguousarray(flow_ab, np.float32), back, inside)


@njit(parallel=True, fastmath=False, cache=True)
def _consistent(flow_ab, back, inside):
    height, width = inside.shape
    valid = np.zeros((height, width), np.float32)
    for y in prange(height):
        for x in range(width):
            ux, uy, bx, by = flow_ab[y, x, 0], flow_ab[y, x, 1], back[y, x, 0], back[y, x, 1]
            loop = (ux + bx) ** 2 + (uy + by) ** 2
            if inside[y, x] and loop < 0.01 * (ux * ux + uy * uy + bx * bx + by * by) + 0.5:
                valid[y, x] = 1.0
    return valid


def flow_between(image_t: np.ndarray, image_t1: np.ndarray,
                 var_t: np.ndarray | None = None, var_t1: np.ndarray | None = None,
                 params: FlowParams = FlowParams()) -> FlowResult:
    """Forward and backward flow of one component between frames t and t+1, with
    their occlusion masks. The variances, when given, set the pre-smoothing that keeps
    sampling noise from being read as motion at low spp."""
    grey_t, grey_t1, noise = log_grey(image_t, image_t1, var_t, var_t1)
    sigma = presmooth_sigma(noise, params)
    grey_t, grey_t1 = _blur(grey_t, sigma), _blur(grey_t1, sigma)
    forward = estimate_flow(grey_t, grey_t1, params)
    backward = estimate_flow(grey_t1, grey_t, params)
    return FlowResult(forward, backward, consistency_mask(forward, backward),
                      consistency_mask(backward, forward), sigma)
