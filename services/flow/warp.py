"""Bilinear warping by a motion field: the neighbour frame seen from frame t.

`warp(image, motion)[p] = image(p + motion(p))`, with the border replicated, plus
whether p + motion(p) lies inside the image. Warping a noisy image blends up to four
independent pixels with weights w_i, so the variance of the warped value is
Σ w_i² Var_i, less than the plain interpolation of the variances; the filter's
variance-cancelling distance needs the right one.
"""
from __future__ import annotations

import numpy as np
from numba import njit, prange


@njit(inline="always", cache=True)
def _taps(position: float, size: int):
    """Left tap index, right tap index and the right tap's weight, border replicated."""
    if not np.isfinite(position):
        position = 0.0
    position = min(max(position, 0.0), size - 1.0)
    left = min(int(np.floor(position)), size - 1)
    right = min(left + 1, size - 1)
    # Unsigned, so that numba does not guard every pixel read for a negative index.
    return np.uint64(left), np.uint64(right), position - left


@njit(inline="always", cache=True)
def bilinear_taps(motion, y, x, height, width):
    """The four taps of p + motion(p), p = (y, x): rows y0, y1, columns x0, x1, their
    weights w00 (y0, x0), w01 (y0, x1), w10 (y1, x0), w11 (y1, x1), and whether the
    target lies inside the image. Shared by every warp, the filter's included, so that
    all of them sample a layer the same way, to the bit."""
    target_x = x + motion[y, x, 0]
    target_y = y + motion[y, x, 1]
    inside = 0.0 <= target_x <= width - 1 and 0.0 <= target_y <= height - 1
    x0, x1, wx = _taps(target_x, width)
    y0, y1, wy = _taps(target_y, height)
    # float32 weights, as the pixels: float64 ones made every tap a conversion
    # (a 1280x720 single-channel warp took 21 ms on one core, 14 ms this way).
    wx, wy = np.float32(wx), np.float32(wy)
    one = np.float32(1.0)
    return y0, y1, x0, x1, (one - wx) * (one - wy), wx * (one - wy), (one - wx) * wy, wx * wy, inside


@njit(inline="always", cache=True)
def bilinear(image, c, y0, y1, x0, x1, w00, w01, w10, w11):
    """Channel c of image (H, W, C) interpolated with the taps of `bilinear_taps`."""
    return w00 * image[y0, x0, c] + w01 * image[y0, x1, c] + w10 * image[y1, x0, c] + w11 * image[y1, x1, c]


@njit(inline="always", cache=True)
def bilinear_variance(variance, c, y0, y1, x0, x1, w00, w01, w10, w11):
    """Σ w_i² Var_i of channel c: the variance of `bilinear` of independent pixels."""
    return (w00 * w00 * variance[y0, x0, c] + w01 * w01 * variance[y0, x1, c]
            + w10 * w10 * variance[y1, x0, c] + w11 * w11 * variance[y1, x1, c])


@njit(parallel=True, fastmath=False, cache=True)
def _warp(image, variance, motion, with_variance):
    height, width, channels = image.shape
    variance_channels = variance.shape[2]
    warped = np.empty((height, width, channels), np.float32)
    warped_variance = np.empty((height, width, variance_channels) if with_variance else (1, 1, 1), np.float32)
    inside = np.empty((height, width), np.bool_)
    for y in prange(height):
        for x in range(width):
            y0, y1, x0, x1, w00, w01, w10, w11, target_inside = bilinear_taps(motion, y, x, height, width)
            inside[y, x] = target_inside
            for c in range(channels):
                warped[y, x, c] = bilinear(image, c, y0, y1, x0, x1, w00, w01, w10, w11)
            if with_variance:
                for c in range(variance_channels):
                    warped_variance[y, x, c] = bilinear_variance(variance, c, y0, y1, x0, x1, w00, w01, w10, w11)
    return warped, warped_variance, inside


def _as_hwc(array: np.ndarray) -> np.ndarray:
    array = np.ascontiguousarray(array, np.float32)
    return array[:, :, None] if array.ndim == 2 else array


def warp(image: np.ndarray, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(image(p + motion(p)) as (H, W, C), inside mask (H, W)); `motion` (H, W, ≥2)."""
    image = _as_hwc(image)
    if motion.ndim != 3 or motion.shape[:2] != image.shape[:2] or motion.shape[2] < 2:
        raise ValueError(f"a motion of shape {motion.shape} cannot warp an image of shape {image.shape}: it needs "
                         f"({image.shape[0]}, {image.shape[1]}, 2)")
    warped, _, inside = _warp(image, image[:1, :1, :1], np.ascontiguousarray(motion, np.float32), False)
    return warped, inside


def warp_with_variance(image: np.ndarray, variance: np.ndarray, motion: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(warped image, Σ w_i² Var_i, inside mask). The variance may have other channels
    than the image (several layers warped in one pass share the taps)."""
    image, variance = _as_hwc(image), _as_hwc(variance)
    if image.shape[:2] != variance.shape[:2] or image.shape[:2] != motion.shape[:2]:
        raise ValueError(f"image {image.shape}, variance {variance.shape} and motion {motion.shape} differ in size")
    return _warp(image, variance, np.ascontiguousarray(motion, np.float32), True)
