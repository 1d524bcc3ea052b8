"""Variational optical flow between two HDR images (seed-notes §3, after Brox et al.
2004), built from OpenCV: DIS gives the coarse-to-fine start, and
`cv2.VariationalRefinement` minimises the robust energy at full resolution.

The paper's energy and OpenCV's, side by side:

    paper:   E(v) = ∫ m Ψ(|I1(x+v) − I0(x)|²) + λ Ψ(|∇v|²) dx,    Ψ(s²) = sqrt(s² + ε²)
    OpenCV:  E(v) = ∫ δ Ψ(E_I) + γ Ψ(E_G) + α Ψ(E_S) dx,         same Ψ, same ε

OpenCV's energy has no mask m, which switches the data term off at occluded pixels:
there the data term stays on, bounded by Ψ ≈ |s| (a wrong match pulls linearly, not
quadratically), and the occlusions are found after the solve, by the round trip of
`consistency_mask`, whose pixels the filter then leaves out (a mask needs the motion
it is to correct; the solve would have to be run twice for it).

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
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit, prange

from services.float32_math import log_positive

LUMINANCE = np.array([0.2126, 0.7152, 0.0722], np.float32)  # Rec. 709
DEFAULT_SMOOTHNESS = 0.75
CAUSTIC_SMOOTHNESS = 0.25
# DIS needs a few patches per side; below this the refinement starts from zero motion.
DIS_MIN_SIDE = 16


@dataclass(frozen=True)
class FlowParams:
    smoothness: float = DEFAULT_SMOOTHNESS  # λ
    epsilon: float = 0.001  # ε of the robust penaliser Ψ
    # One fixed-point pass at full resolution with three SOR sweeps. Most of the
    # refinement's cost is its per-pass set-up (warp, eight derivative images): at
    # 512x512 on one core it takes 9.7 ms with one sweep, 10.7 with three, 11.4 with
    # five, 14.2 with a second pass. On the bench pair (after DIS, 0.043 px) three
    # sweeps give 0.037 px, five 0.035, a second pass 0.034: not worth their time
    # against the 25 ms budget for both directions, masks and grey on two cores.
    fixed_point_iterations: int = 1
    sor_iterations: int = 3
    # DIS's ultrafast preset stops at 1/4 resolution (finest scale 2), which misses
    # small moving objects: a 30x36 px square moving 6 px came out 0.6 px slow.
    # Stopping at 1/2 resolution recovers it to 0.07 px for ~4 ms more at 512x512.
    dis_finest_scale: int = 1
    # Patches every 5 px instead of the preset's 4: 36% fewer patches, DIS 9.4 -> 6.6 ms
    # at 512x512 on one core. After the refinement (three sweeps) the bench pair moves
    # from 0.034 to 0.037 px and the noisy one from 0.058 to 0.064 px; a 30x36 px square
    # moving 6 px in a 512 px frame came out 0.02 px off instead of 0.16 (0.08 instead
    # of 0.03 in the 96 px occlusion test). Stride 6 (5.5 ms) missed it by 0.25 px.
    dis_patch_stride: int = 5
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


@njit(parallel=True, nogil=True, fastmath={"contract"}, cache=True, error_model="numpy")
def _luminance_and_sum(image):
    """Rec. 709 luminance of an (H, W, ≥3) float32 image, negatives and NaN as 0, and
    its sum in float64 (a float32 sum of 1e30s overflows), in one pass."""
    height, width = image.shape[0], image.shape[1]
    lum = np.empty((height, width), np.float32)
    row_sums = np.empty(height, np.float64)
    for y in prange(height):
        row = lum[y]
        for x in range(width):
            value = (LUMINANCE[0] * image[y, x, 0] + LUMINANCE[1] * image[y, x, 1]) + LUMINANCE[2] * image[y, x, 2]
            row[x] = value if value > 0 else np.float32(0.0)
        # four running sums: one would wait on each add's latency (no reassociation here)
        s0 = s1 = s2 = s3 = 0.0
        for x in range(0, width - 3, 4):
            s0 += row[x]
            s1 += row[x + 1]
            s2 += row[x + 2]
            s3 += row[x + 3]
        for x in range(width - width % 4, width):
            s0 += row[x]
        row_sums[y] = (s0 + s1) + (s2 + s3)
    return lum, row_sums.sum()


@njit(parallel=True, nogil=True, fastmath={"contract"}, cache=True, error_model="numpy")
def _to_log_grey(lum, offset, lo, scale):
    """(log(lum + offset) − lo) · scale, in place."""
    for y in prange(lum.shape[0]):
        row = lum[y]
        for x in range(lum.shape[1]):
            row[x] = (log_positive(row[x] + offset) - lo) * scale
    return lum


# Fireflies the log's offset ignores however small the frame (see log_grey).
OUTLIER_SAMPLES = 16


def _sample_step(size: int) -> int:
    """Stride giving ~2^15 evenly spaced pixels of a frame (2^16 for a pair): robust
    statistics from them are as good as from all pixels, at a fraction of the cost."""
    return max(1, size >> 15)


def _ranked(sample: np.ndarray, ranks: tuple[int, ...]) -> list[float]:
    """Order statistics of the given ranks. A full sort of 2^16 values (SIMD) is ~5x
    faster here than np.percentile's or np.median's partition, and faster than one
    np.partition with three ranks."""
    ordered = np.sort(sample)
    return [float(ordered[rank]) for rank in ranks]


def _nearest_rank(fraction: float, size: int) -> int:
    return int(round(fraction * (size - 1)))


def log_grey(image_t: np.ndarray, image_t1: np.ndarray,
             var_t: np.ndarray | None = None, var_t1: np.ndarray | None = None
             ) -> tuple[np.ndarray, np.ndarray, float]:
    """Both frames as float32 grey on a common 0..255 scale of log luminance, and the
    median per-pixel noise of that grey (in grey levels) from the variance layers.
    Two numba passes a frame (luminance with its sum; log and scale) with a vector log:
    1.3 ms a 512x512 pair on two Zen 3 cores, where numpy's passes took 2.5; on a Zen 5
    with AVX-512 about 1 ms either way (numpy's on one core)."""
    for image in (image_t, image_t1):
        if image.ndim != 3 or image.shape[-1] < 3:
            raise ValueError(f"flow needs (height, width, ≥3) colour images, got shape {image.shape}")
    (lum_t, sum_t), (lum_t1, sum_t1) = (_luminance_and_sum(np.ascontiguousarray(image, np.float32))
                                        for image in (image_t, image_t1))
    mean = (sum_t / lum_t.size + sum_t1 / lum_t1.size) / 2
    step = _sample_step(lum_t.size)
    # The offset keeps log finite at black pixels and stops the noise of near-black
    # pixels from dominating: 0.1% of the mean is below anything visible. At most 0.1%
    # of the 99.99th percentile: a mean of a few fireflies (one of 1e14 in a 64x64
    # frame) lifted the offset above every other pixel, flattened the grey and gave
    # zero flow, consistent everywhere. The rank also stays OUTLIER_SAMPLES below the
    # top: in a small frame the 99.99th percentile is the second brightest sample, so
    # two fireflies (one per frame) still flattened it. The grey's range, the 0.1th to
    # 99.9th percentile of log(L + offset), is the log of those of L, log being
    # increasing: one sort of the sampled luminance gives all three.
    sample = np.concatenate([lum_t.ravel()[::step], lum_t1.ravel()[::step]])
    peak_rank = max(min(int(0.9999 * (sample.size - 1)), sample.size - 1 - OUTLIER_SAMPLES), 0)
    peak, lum_lo, lum_hi = _ranked(sample, (peak_rank, _nearest_rank(0.001, sample.size),
                                            _nearest_rank(0.999, sample.size)))
    offset = np.float32(1e-3 * min(mean, peak) + 1e-12)
    lo, hi = (math.log(float(np.float32(lum + offset))) for lum in (lum_lo, lum_hi))
    if not hi - lo > 1e-6:
        return np.zeros_like(lum_t), np.zeros_like(lum_t1), 0.0
    scale = 255.0 / (hi - lo)
    noise = 0.0
    if var_t is not None and var_t1 is not None:
        # d log(L + o) = dL / (L + o); var L = Σ w_i² var_i for independent channels.
        # Only the sampled pixels enter the median, so only they are converted.
        sampled_sigma = []
        for var, lum in ((var_t, lum_t), (var_t1, lum_t1)):
            var = np.asarray(var, np.float32)
            picked = var.reshape(-1, var.shape[-1])[::step, :3]
            sampled_sigma.append(np.sqrt(np.maximum(picked, 0) @ (LUMINANCE ** 2)) / (lum.ravel()[::step] + offset))
        sampled_sigma = np.concatenate(sampled_sigma)
        noise = _ranked(sampled_sigma, (_nearest_rank(0.5, sampled_sigma.size),))[0] * scale
    grey_t, grey_t1 = (_to_log_grey(lum, offset, np.float32(lo), np.float32(scale)) for lum in (lum_t, lum_t1))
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


def _dis_input(grey: np.ndarray) -> np.ndarray:
    """The 8-bit copy DIS takes: rounded and clipped to 0..255, NaN to 0."""
    return _round_to_bytes(np.ascontiguousarray(grey, np.float32))


@njit(cache=True)
def _round_to_bytes(grey):
    # One pass instead of numpy's three (rint, clip, astype): 0.3 -> 0.1 ms a pair at 512x512.
    flat = grey.ravel()
    out = np.empty(flat.size, np.uint8)
    for i in range(flat.size):
        value = np.rint(flat[i])
        out[i] = np.uint8(min(value if value >= 0 else np.float32(0), np.float32(255)))
    return out.reshape(grey.shape)


_SOLVERS = threading.local()


def _solvers() -> tuple[cv2.DISOpticalFlow, cv2.VariationalRefinement]:
    """This thread's DIS and refinement objects. They keep their work buffers between
    calls, ~140 bytes a pixel (38 MB at 512x512, 115 MB at 1280x720); made afresh for
    every solve, the page faults on new buffers doubled the refinement's time. They
    are not thread-safe, so each thread has its own pair, sized to the last image."""
    if not hasattr(_SOLVERS, "pair"):
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST)
        dis.setVariationalRefinementIterations(0)  # refined once, at full size, with the paper's energy
        refine = cv2.VariationalRefinement_create()
        refine.setDelta(1.0)
        refine.setGamma(0.0)
        _SOLVERS.pair = dis, refine
    return _SOLVERS.pair


def estimate_flow(grey_0: np.ndarray, grey_1: np.ndarray, params: FlowParams = FlowParams(),
                  dis_inputs: tuple[np.ndarray, np.ndarray] | None = None,
                  initial: np.ndarray | None = None) -> np.ndarray:
    """Motion v with grey_1(x + v(x)) ≈ grey_0(x), (H, W, 2) float32, x right, y down.
    `dis_inputs` are the 8-bit copies of the two greys, when the caller has them.
    `initial` (H, W, ≥2), where given, is the start the refinement minimises the
    energy from, instead of DIS's."""
    height, width = grey_0.shape
    dis, refine = _solvers()
    if initial is not None:
        flow = np.array(initial[..., :2], np.float32)
    elif min(height, width) >= DIS_MIN_SIDE:
        dis.setFinestScale(params.dis_finest_scale)
        dis.setPatchStride(params.dis_patch_stride)
        bytes_0, bytes_1 = dis_inputs or (_dis_input(grey_0), _dis_input(grey_1))
        flow = dis.calc(bytes_0, bytes_1, None)
    else:
        flow = np.zeros((height, width, 2), np.float32)
    refine.setAlpha(params.smoothness)
    refine.setEpsilon(params.epsilon)
    refine.setFixedPointIterations(params.fixed_point_iterations)
    refine.setSorIterations(params.sor_iterations)
    flow = refine.calc(np.ascontiguousarray(grey_0), np.ascontiguousarray(grey_1), flow)
    # A flat or degenerate image can leave NaN in the solve; checking is 10x cheaper
    # than an unconditional nan_to_num copy.
    if not np.isfinite(flow).all():
        flow = np.nan_to_num(flow, nan=0.0, posinf=0.0, neginf=0.0)
    return flow


def consistency_mask(flow_ab: np.ndarray, flow_ba: np.ndarray) -> np.ndarray:
    """1 where going a -> b and back lands near the start (Sundaram, Brox and Keutzer
    2010): |v_ab + v_ba(x + v_ab)|² < 0.01 (|v_ab|² + |v_ba(x + v_ab)|²) + 0.5.
    Occluded and disoccluded pixels fail it, as do targets outside the image. (Their
    second test, on the flow gradient, rejected ~10% of a static, noise-free
    background and far more at low spp, so it is left out.)"""
    flow_ab = np.ascontiguousarray(flow_ab, np.float32)
    flow_ba = np.ascontiguousarray(flow_ba, np.float32)
    if flow_ab.shape != flow_ba.shape or flow_ab.ndim != 3 or flow_ab.shape[2] != 2:
        raise ValueError(f"the round trip needs two flows of one shape (height, width, 2), got {flow_ab.shape} and "
                         f"{flow_ba.shape}")
    # The bilinear taps need two pixels a side; a replicated edge samples the same values.
    short = [(0, max(0, 2 - n)) for n in flow_ba.shape[:2]]
    if short[0][1] or short[1][1]:
        flow_ba = np.pad(flow_ba, short + [(0, 0)], mode="edge")
    return _round_trip(flow_ab, flow_ba)


@njit(parallel=True, fastmath=False, cache=True)
def _round_trip(flow_ab, flow_ba):
    # v_ba is sampled bilinearly in this loop (border replicated, as flow/warp.py
    # does) instead of warped first: one pass in float32 over flat indices, without
    # branches (`&`, clamps). Both masks of a 512x512 pair: 1.5 ms on two cores (2.3 ms
    # CPU) against 5.3 ms (10.6 ms CPU) for warp() then a test. A target outside the
    # image is sampled at the border and rejected.
    height, width = flow_ab.shape[:2]
    sample_width = flow_ba.shape[1]
    max_x0, max_y0 = sample_width - 2, flow_ba.shape[0] - 2
    last_x, last_y = np.float32(width - 1), np.float32(height - 1)
    a, b = flow_ab.ravel(), flow_ba.ravel()
    valid = np.empty(height * width, np.float32)
    for y in prange(height):
        for x in range(width):
            i = 2 * (y * width + x)
            ux, uy = a[i], a[i + 1]
            tx, ty = np.float32(x) + ux, np.float32(y) + uy
            inside = (tx >= 0) & (tx <= last_x) & (ty >= 0) & (ty <= last_y)
            # Clamped so that every tap lies inside; NaN fails `x >= 0` and so becomes 0.
            tx = min(tx if tx >= 0 else np.float32(0), last_x)
            ty = min(ty if ty >= 0 else np.float32(0), last_y)
            x0, y0 = min(int(tx), max_x0), min(int(ty), max_y0)
            wx, wy = tx - np.float32(x0), ty - np.float32(y0)
            top = 2 * (y0 * sample_width + x0)
            bottom = top + 2 * sample_width
            top_x = b[top] + wx * (b[top + 2] - b[top])
            top_y = b[top + 1] + wx * (b[top + 3] - b[top + 1])
            bottom_x = b[bottom] + wx * (b[bottom + 2] - b[bottom])
            bottom_y = b[bottom + 1] + wx * (b[bottom + 3] - b[bottom + 1])
            bx, by = top_x + wy * (bottom_x - top_x), top_y + wy * (bottom_y - top_y)
            ex, ey = ux + bx, uy + by
            tolerance = np.float32(0.01) * (ux * ux + uy * uy + bx * bx + by * by) + np.float32(0.5)
            valid[y * width + x] = np.float32(inside & (ex * ex + ey * ey < tolerance))
    return valid.reshape(height, width)


# The backward flow runs on this executor's one thread while the calling thread
# computes the forward one: DIS and the refinement release the GIL, and the two solves
# are independent, ~17 ms each on one core at 512x512. (Handing shorter steps, such as
# one frame's grey, to this thread cost as much in wake-up latency as it saved.)
# Concurrent pairs queue behind the one worker. OpenCV's thread count stays as it is:
# a parallel region entered while another thread is inside one runs serially, so the
# solves do not fight over OpenCV's pool, and one OpenCV thread per solve measured no
# faster while changing a setting of the whole process.
_BACKWARD_PASS: ThreadPoolExecutor


def _new_backward_pass() -> None:
    # Also after a fork: the child has no copy of the worker thread, yet an inherited
    # executor believes it has an idle one and would queue every backward solve forever.
    global _BACKWARD_PASS
    _BACKWARD_PASS = ThreadPoolExecutor(max_workers=1, thread_name_prefix="flow-backward")


_new_backward_pass()
os.register_at_fork(after_in_child=_new_backward_pass)


def flow_between(image_t: np.ndarray, image_t1: np.ndarray,
                 var_t: np.ndarray | None = None, var_t1: np.ndarray | None = None,
                 params: FlowParams = FlowParams(),
                 initial: tuple[np.ndarray, np.ndarray] | None = None) -> FlowResult:
    """Forward and backward flow of one component between frames t and t+1, with
    their occlusion masks. The variances, when given, set the pre-smoothing that keeps
    sampling noise from being read as motion at low spp. `initial`, where given, is
    (forward, backward) to start from instead of DIS (`estimate_flow`)."""
    grey_t, grey_t1, noise = log_grey(image_t, image_t1, var_t, var_t1)
    sigma = presmooth_sigma(noise, params)
    grey_t, grey_t1 = _blur(grey_t, sigma), _blur(grey_t1, sigma)
    start_forward, start_backward = initial or (None, None)
    dis_forward = dis_backward = None
    if initial is None:  # DIS starts both ways, from the same 8-bit copies
        bytes_t, bytes_t1 = _dis_input(grey_t), _dis_input(grey_t1)
        dis_forward, dis_backward = (bytes_t, bytes_t1), (bytes_t1, bytes_t)
    backward_job = _BACKWARD_PASS.submit(estimate_flow, grey_t1, grey_t, params, dis_backward, start_backward)
    forward = estimate_flow(grey_t, grey_t1, params, dis_forward, start_forward)
    backward = backward_job.result()
    return FlowResult(forward, backward, consistency_mask(forward, backward),
                      consistency_mask(backward, forward), sigma)
