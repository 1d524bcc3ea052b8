"""Error measures of the speed/accuracy harness (DESIGN.md, "The speed/accuracy
harness").

    relMSE(x, ref) = mean((x − ref)² / (ref² + 1e-2))          over pixels and channels
    component share = mean((x_c − ref_c)² / (ref² + 1e-2))     ref the colour's reference
    temporal error = relMSE(x_{t+1} − x_t, ref_{t+1} − ref_t)   pooled over the frame pairs

The temporal error is what flicker is: a filter whose frames each look fine but
disagree from frame to frame has a large one. The equal-error spp of a result is the
spp at which plain path tracing reaches the same relMSE, read off the noisy-input
curve in log-log (where relMSE ∝ 1/spp) and extrapolated along that law beyond the
largest spp measured.

The reference is itself a Monte Carlo estimate, so every relMSE measured against it
holds the reference's own error as well: E[(x − ref)²] = E[(x − truth)²] +
Var(ref) for an x rendered with other seeds. Two independent halves A and B of the
reference's samples (n_A and n_B of them) estimate that variance per pixel,

    Var(ref) ≈ (A − B)² · n_A n_B / (n_A + n_B)²,

and its mean over the relMSE's weights is the reference's own relMSE, which
`against_truth` takes off a measured relMSE: the estimate against the noise-free
image. Near the largest spp that term is a large part of the filter's error, and
left in, it makes the filter look worse than it is.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

REL_MSE_EPSILON = 1e-2


def _checked(x: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x, reference = np.asarray(x, np.float64), np.asarray(reference, np.float64)
    if x.shape != reference.shape:
        raise ValueError(f"image {x.shape} and reference {reference.shape} differ in shape")
    if x.size == 0:
        raise ValueError("relMSE of an empty image")
    if not (np.isfinite(x).all() and np.isfinite(reference).all()):
        raise ValueError("relMSE of an image with NaN or Inf")
    return x, reference


def rel_mse(x: np.ndarray, reference: np.ndarray) -> float:
    x, reference = _checked(x, reference)
    return float(np.mean((x - reference) ** 2 / (reference ** 2 + REL_MSE_EPSILON)))


def reference_rel_mse(half_a: np.ndarray, half_b: np.ndarray, samples_a: int, samples_b: int,
                      reference: np.ndarray) -> tuple[float, float]:
    """The reference's own expected relMSE against the noise-free image, from two
    independent halves of its samples (their means, and how many samples each), and
    the standard error of that estimate: the spread of its per-pixel terms over the
    root of their count, the pixels' noise being independent (a box filter) and a
    pixel's channels not (one path carries all three): their terms are one pixel's."""
    if samples_a < 1 or samples_b < 1:
        raise ValueError(f"each half of the reference needs samples, got {samples_a} and {samples_b}")
    half_a, reference = _checked(half_a, reference)
    half_b, _ = _checked(half_b, reference)
    variance = (half_a - half_b) ** 2 * (samples_a * samples_b / (samples_a + samples_b) ** 2)
    terms = variance / (reference ** 2 + REL_MSE_EPSILON)
    pixel_terms = terms.reshape(-1, terms.shape[-1]).mean(axis=1) if terms.ndim == 3 else terms.ravel()
    return float(np.mean(terms)), float(np.std(pixel_terms) / math.sqrt(pixel_terms.size))


# A relMSE less the reference's own is resolved only this many standard errors of
# that estimate above 0: closer, the difference is mostly the estimate's own noise,
# and the equal-error spp read from it any size at all.
RESOLVED_STANDARD_ERRORS = 2.0


def against_truth(measured: float, reference_error: float, standard_error: float = 0.0) -> float:
    """A relMSE measured against the reference, less the reference's own: the
    estimate against the noise-free image; nan where what is left is within
    RESOLVED_STANDARD_ERRORS of the reference's `standard_error` of 0, which the
    reference then cannot resolve."""
    corrected = measured - reference_error
    return corrected if corrected > max(0.0, RESOLVED_STANDARD_ERRORS * standard_error) else math.nan


def component_rel_mse(x: np.ndarray, reference: np.ndarray, color_reference: np.ndarray) -> float:
    """A component's error in the units of the colour's relMSE (its squared error over
    the colour reference's square): the components' shares add up to the colour's
    relMSE but for the cross terms of their errors, so they say which component the
    colour's error comes from."""
    x, reference = _checked(x, reference)
    _, color_reference = _checked(x, color_reference)
    return float(np.mean((x - reference) ** 2 / (color_reference ** 2 + REL_MSE_EPSILON)))


def temporal_error(frames: Sequence[np.ndarray], references: Sequence[np.ndarray]) -> float:
    """relMSE of the frame-to-frame differences against the reference's, over all
    consecutive pairs together."""
    if len(frames) != len(references):
        raise ValueError(f"{len(frames)} frames but {len(references)} references")
    if len(frames) < 2:
        raise ValueError("the temporal error needs at least two frames")
    total, count = 0.0, 0
    for t in range(len(frames) - 1):
        dx, dr = _checked(np.asarray(frames[t + 1]) - frames[t], np.asarray(references[t + 1]) - references[t])
        total += float(np.sum((dx - dr) ** 2 / (dr ** 2 + REL_MSE_EPSILON)))
        count += dx.size
    return total / count


@dataclass(frozen=True)
class EqualError:
    spp: float  # plain path tracing's spp at the same relMSE (nan: the curve does not fall)
    extrapolated: bool  # outside the measured spp, along the fitted power law
    slope: float  # of the fitted log relMSE against log spp; -1 for an ideal Monte Carlo curve


def noisy_curve_fit(spp: Sequence[float], noisy_error: Sequence[float]) -> tuple[float, float]:
    """(slope, intercept) of log relMSE against log spp, by least squares: −1 for an
    ideal Monte Carlo curve."""
    if len(spp) != len(noisy_error) or len(spp) < 2:
        raise ValueError("the noisy-error curve needs at least two (spp, relMSE) points")
    if not (all(e > 0 for e in noisy_error) and all(s > 0 for s in spp)):
        raise ValueError("spp and errors must be positive")
    log_spp = np.log(np.asarray(spp, np.float64))
    if np.ptp(log_spp) == 0:
        raise ValueError("the noisy-error curve needs at least two different spp")
    slope, intercept = np.polyfit(log_spp, np.log(np.asarray(noisy_error, np.float64)), 1)
    return float(slope), float(intercept)


def equal_error_spp(spp: Sequence[float], noisy_error: Sequence[float], target_error: float) -> EqualError:
    """The spp at which plain path tracing reaches `target_error`, from its measured
    curve (spp -> relMSE of the noisy input). The curve is fitted by least squares as
    relMSE = a · spp^b in log-log: the error of a Monte Carlo mean falls as 1/spp
    (b ≈ −1), and a fit through every point is steadier than interpolating between two
    neighbours whose own relMSE is noisy (one firefly more or less). A curve that
    does not fall (b > −0.1, ten times flatter than Monte Carlo) has no equal-error
    spp: nan."""
    slope, intercept = noisy_curve_fit(spp, noisy_error)
    if not target_error > 0:
        raise ValueError("spp and errors must be positive")
    if slope > -0.1:
        return EqualError(math.nan, True, float(slope))
    found = math.exp((math.log(target_error) - intercept) / slope)
    return EqualError(found, not (min(spp) <= found <= max(spp)), float(slope))
