"""relMSE, temporal error and the equal-error spp on inputs with known answers."""
from __future__ import annotations

import numpy as np
import pytest

import math

from services.quality.metrics import (against_truth, component_rel_mse, equal_error_spp, reference_rel_mse,
                                      rel_mse, temporal_error)


def test_rel_mse_by_hand():
    reference = np.array([[0.0, 1.0], [2.0, 0.1]])
    x = reference + np.array([[0.1, 0.1], [0.0, -0.1]])
    expected = np.mean([0.01 / 0.01, 0.01 / 1.01, 0.0, 0.01 / 0.02])
    assert rel_mse(x, reference) == pytest.approx(expected, rel=1e-12)
    assert rel_mse(reference, reference) == 0.0


def test_component_shares_add_up_to_the_colour_error_where_their_errors_do_not_overlap():
    rng = np.random.default_rng(1)
    first, second = rng.uniform(0, 1, (2, 6, 6, 3))
    color = first + second
    first_error, second_error = np.zeros_like(color), np.zeros_like(color)
    first_error[:3], second_error[3:] = 0.2, -0.1
    shares = [component_rel_mse(first + first_error, first, color),
              component_rel_mse(second + second_error, second, color)]
    assert sum(shares) == pytest.approx(rel_mse(color + first_error + second_error, color), rel=1e-12)
    with pytest.raises(ValueError, match="differ in shape"):
        component_rel_mse(first, first, color[:3])


def test_rel_mse_is_relative():
    rng = np.random.default_rng(0)
    reference = rng.uniform(1, 2, (8, 8, 3))
    relative_noise = rng.normal(0, 0.05, reference.shape)
    x = reference * (1 + relative_noise)
    # Bright enough that the 1e-2 is negligible: relMSE is the mean squared relative error.
    assert rel_mse(100 * x, 100 * reference) == pytest.approx(np.mean(relative_noise ** 2), rel=1e-4)


def test_rel_mse_rejects_bad_input():
    with pytest.raises(ValueError, match="shape"):
        rel_mse(np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="NaN"):
        rel_mse(np.array([np.nan]), np.array([1.0]))


def test_the_reference_own_error_from_its_halves_and_taken_off():
    # A truth, a reference of 3 + 1 samples per pixel (unequal halves) and an input of
    # 2 samples, each sample the truth plus Gaussian noise of σ = 0.1.
    rng = np.random.default_rng(7)
    truth = rng.uniform(0.5, 2.0, (200, 300, 3))
    half_a = truth + 0.1 * rng.standard_normal(truth.shape) / np.sqrt(3)
    half_b = truth + 0.1 * rng.standard_normal(truth.shape)
    reference = (3 * half_a + half_b) / 4
    x = truth + 0.1 * rng.standard_normal(truth.shape) / np.sqrt(2)
    own, standard_error = reference_rel_mse(half_a, half_b, 3, 1, reference)
    # Var(ref) = σ²/4 per pixel, against the weights 1 / (ref² + 0.01)
    assert own == pytest.approx(np.mean(0.0025 / (reference ** 2 + 1e-2)), rel=0.02)
    assert 0 < standard_error < own / 100
    measured = rel_mse(x, reference)
    # x's error against the truth, in the relMSE's weights (which the reference sets)
    against_the_truth = np.mean((x - truth) ** 2 / (reference ** 2 + 1e-2))
    assert measured > against_the_truth * 1.4  # the reference's noise is a third of what is measured
    assert against_truth(measured, own) == pytest.approx(against_the_truth, rel=0.02)


@pytest.mark.parametrize("channels", [3, 1], ids=["channels apart", "grey, one noise a pixel"])
def test_the_reference_error_s_standard_error_is_its_spread_over_renders(channels):
    """Forty references of the same truth, each from two halves of 2 and 2 samples:
    their estimates of their own relMSE spread as the standard error each reports,
    whether a pixel's channels have noises of their own or, as a path tracer's on a
    grey surface, one (counted as three independent terms, its error came out 0.65x)."""
    rng = np.random.default_rng(11)
    noise_shape = (40, 50, channels)
    truth = rng.uniform(0.5, 2.0, noise_shape) * np.ones(3)
    estimates, standard_errors = [], []
    for _ in range(40):
        half_a, half_b = (truth + 0.1 * rng.standard_normal(noise_shape) / np.sqrt(2) for _ in range(2))
        own, standard_error = reference_rel_mse(half_a, half_b, 2, 2, (half_a + half_b) / 2)
        estimates.append(own)
        standard_errors.append(standard_error)
    assert np.std(estimates) == pytest.approx(np.mean(standard_errors), rel=0.3)


def test_an_error_within_the_reference_noise_is_unresolved():
    assert math.isnan(against_truth(1e-4, 2e-4))
    assert math.isnan(against_truth(1e-4, 1e-4))
    assert against_truth(3e-4, 1e-4) == pytest.approx(2e-4)
    # within two standard errors of the reference's estimate: its noise, not a result
    assert math.isnan(against_truth(1.1e-4, 1e-4, standard_error=1e-5))
    assert against_truth(1.3e-4, 1e-4, standard_error=1e-5) == pytest.approx(3e-5)
    with pytest.raises(ValueError, match="each half of the reference needs samples"):
        reference_rel_mse(np.ones((2, 2, 3)), np.ones((2, 2, 3)), 0, 4, np.ones((2, 2, 3)))


def test_temporal_error_sees_flicker_not_a_constant_bias():
    reference = [np.full((4, 4), v) for v in (1.0, 1.5, 2.0)]
    biased = [r + 0.3 for r in reference]  # wrong, but steady
    flicker = [r + s for r, s in zip(reference, (0.1, -0.1, 0.1))]
    assert temporal_error(biased, reference) == pytest.approx(0.0, abs=1e-15)
    # Each difference is off by 0.2 where the reference moves by 0.5.
    assert temporal_error(flicker, reference) == pytest.approx(0.04 / 0.26)
    with pytest.raises(ValueError, match="two frames"):
        temporal_error(reference[:1], reference[:1])


def test_equal_error_spp_on_a_one_over_spp_curve():
    spp = [1, 2, 4, 8, 16, 32]
    noisy = [0.8 / s for s in spp]
    inside = equal_error_spp(spp, noisy, 0.8 / 10)
    assert inside.spp == pytest.approx(10, rel=1e-9) and not inside.extrapolated
    assert inside.slope == pytest.approx(-1.0)
    beyond = equal_error_spp(spp, noisy, 0.8 / 500)
    assert beyond.spp == pytest.approx(500, rel=1e-9) and beyond.extrapolated
    below = equal_error_spp(spp, noisy, 1.6)
    assert below.spp == pytest.approx(0.5, rel=1e-9) and below.extrapolated


def test_equal_error_spp_fits_through_noise():
    spp = [1, 2, 4, 8, 16]
    wobble = [1.2, 0.8, 1.1, 0.9, 1.0]  # a firefly more or less per point
    noisy = [0.5 / s * w for s, w in zip(spp, wobble)]
    found = equal_error_spp(spp, noisy, 0.5 / 64)
    assert 40 < found.spp < 100 and found.extrapolated


def test_equal_error_spp_of_a_flat_curve_is_undefined():
    result = equal_error_spp([1, 2, 4], [0.5, 0.6, 0.5], 0.1)
    assert np.isnan(result.spp)
