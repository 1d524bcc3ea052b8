"""The variances the filter compares pixels with (filter/variance.py): the pooled
variance of candidates, the centre's, and the neighbours' fireflies."""
from __future__ import annotations

import numpy as np
import pytest

from services.filter.variance import (CENTRE_FIREFLY_SIGMAS, brightness_of, centre_variance, pooled_variance,
                                      without_fireflies)


def test_noise_in_proportion_to_the_signal_pools_to_itself():
    """Brightness ramps and steps (a 3x3 median keeps both): a pixel's variance is
    averaged relative to its brightness², so a relative noise that is the same
    everywhere comes back unchanged, bright pixels beside dark ones included."""
    ramp = np.linspace(0.5, 3.0, 40, dtype=np.float32)[None, :].repeat(30, 0)
    ramp[:, 25:] *= 4.0
    value = np.repeat(ramp[..., None], 3, axis=2)
    floor = 1e-3 * value.mean()
    variance = 0.02 * (value + floor) ** 2
    np.testing.assert_allclose(pooled_variance(value, variance), variance, rtol=1e-4)


def test_a_one_spp_spread_is_pooled_as_it_is():
    """At 1 spp a pixel's variance is the spread of its 3x3 neighbourhood, which beside
    the edge of a light holds the edge's contrast, the same on both sides of it. The
    two sides, 10 and 4, are alike enough in brightness to pool together; relative to
    the dark side's brightness² and scaled back by the bright side's, that spread came
    out as 2.9x itself at the bright side's last pixel: pooled as it is, it stays
    itself."""
    value = np.full((30, 40, 3), 10.0, np.float32)
    value[:, 20:] = 4.0
    spread = np.full_like(value, 20.0)
    np.testing.assert_allclose(pooled_variance(value, spread, from_spread=True), spread, rtol=1e-4)
    assert pooled_variance(value, spread)[:, 17:20].mean() > 2.0 * 20.0


def test_pooling_steadies_a_two_sample_variance():
    """From 2 samples a pixel's variance has one degree of freedom (relative spread
    sqrt(2)); pooled over ~80 pixels it is within a few percent of the truth."""
    rng = np.random.default_rng(1)
    samples = 0.5 + 0.1 * rng.standard_normal((2, 64, 64, 3))
    value = samples.mean(axis=0).astype(np.float32)
    variance = (samples.var(axis=0, ddof=1) / 2).astype(np.float32)
    truth = 0.1 ** 2 / 2
    inner = (slice(10, -10), slice(10, -10))
    assert np.std(variance[inner] / truth) > 1.0
    pooled = pooled_variance(value, variance)
    assert np.std(pooled[inner] / truth) < 0.1
    assert abs(pooled[inner].mean() / truth - 1) < 0.05


def test_no_variance_leaks_off_the_edge_of_a_light():
    """Zero outside a light, 17 inside, the noise only on its edge pixels. Pooled
    blindly, the edge's noise would reach 10 px into the dark, where every patch
    would then match every other (Δ² < 0 at each pixel): the light's edge would be
    blurred out."""
    value = np.zeros((20, 40, 3), np.float32)
    value[:, 20:] = 17.0
    variance = np.zeros_like(value)
    value[:, 19] = 8.0
    variance[:, 19] = 4.8
    pooled = pooled_variance(value, variance)
    assert pooled[:, :17].max() < 1e-3 * 4.8
    assert pooled[:, 19].min() > 0.1 * 4.8


def test_a_firefly_is_judged_by_its_neighbours_noise():
    rng = np.random.default_rng(2)
    value = (0.2 + 0.07 * rng.standard_normal((32, 32, 3))).astype(np.float32)
    variance = np.full_like(value, 0.005)
    value[16, 16], variance[16, 16] = 1e6, 1e12
    pooled = pooled_variance(value, variance)
    assert pooled[16, 16].max() < 1e-3 * 1e12  # far outside it: rejected as a candidate
    assert centre_variance(variance, pooled)[16, 16].min() == 1e12  # as a centre: replaced
    value[16, 16], variance[16, 16] = 0.2, 0.005
    np.testing.assert_allclose(pooled[:, :4], pooled_variance(value, variance)[:, :4], rtol=1e-5)  # 12 px away


def test_caustic_samples_count_as_noise_where_they_are_common():
    """One pixel in 20 with a sample 30x the rest: that is the noise there, and the
    pooled variance must keep it (left out, the indirect light loses its caustics)."""
    rng = np.random.default_rng(3)
    value = np.full((48, 48, 3), 0.1, np.float32)
    variance = np.full_like(value, 1e-4)
    hits = rng.uniform(size=(48, 48)) < 0.05
    value[hits], variance[hits] = 3.0, 9.0
    expected = variance.mean()
    inner = (slice(12, -12), slice(12, -12))
    assert pooled_variance(value, variance)[inner].mean() > 0.5 * expected


def test_a_scatter_of_samples_among_zeros_pools_to_its_noise():
    """2 spp of a component whose sample is 14.7 with probability 1/14 and 0 else
    (the lamp through a glass ball): one pixel in 7 has a hit, every 3x3 median is
    0. The pixels' noise is that of the scatter, hits and zeros alike, not the
    zeros' 0 (with which no two patches were alike and nothing was filtered)."""
    rng = np.random.default_rng(5)
    samples = np.where(rng.uniform(size=(2, 96, 96, 1)) < 1 / 14, 14.7, 0.0)
    value = np.repeat(samples.mean(axis=0), 3, axis=2).astype(np.float32)
    variance = np.repeat(samples.var(axis=0, ddof=1) / 2, 3, axis=2).astype(np.float32)
    truth = (14.7 ** 2 / 14 - (14.7 / 14) ** 2) / 2
    inner = (slice(12, -12), slice(12, -12))
    pooled = pooled_variance(value, variance)[inner]
    hits = value[inner] > 0
    assert 0.7 < np.median(pooled[~hits]) / truth < 1.4
    assert 0.7 < np.median(pooled[hits]) / truth < 2.0


def test_an_edge_of_scattered_samples_stays_an_edge():
    """Zeros beside a lit region whose edge pixels have a 3x3 median of 0 too (the
    corners) or above it: the lit side's samples are no scatter of the dark side."""
    value = np.zeros((30, 40, 3), np.float32)
    value[8:22, 20:] = 5.0
    variance = np.where(value > 0, np.float32(0.5), np.float32(0))
    assert pooled_variance(value, variance)[:, :20].max() < 2e-3 * 0.5  # 0.011 * 0.5 with the lit side counted


@pytest.mark.parametrize("shape", [(1, 1, 3), (2, 3, 3), (3, 2, 1)])
def test_tiny_images_and_extreme_values_stay_finite(shape):
    value = np.full(shape, 3e38, np.float32)
    variance = np.full(shape, np.finfo(np.float32).max, np.float32)
    pooled = pooled_variance(value, variance)
    assert pooled.shape == shape and np.isfinite(pooled).all() and (pooled > 0).all()
    assert np.array_equal(pooled_variance(np.zeros(shape, np.float32), np.zeros(shape, np.float32)),
                          np.zeros(shape, np.float32))


def test_isolated_samples_among_zeros_pool_to_finite_values():
    """A component of a few samples among zeros (the light seen through glass at
    1 spp): every 3x3 median is 0, and the brightness floor must still be one."""
    for shape in ((18, 24, 3), (2, 3, 3)):
        value = np.zeros(shape, np.float32)
        variance = np.zeros(shape, np.float32)
        value[0, 0], variance[0, 0] = 17.0, 32.0
        value[-1, -1], variance[-1, -1] = 3e-30, 1e-38
        pooled = pooled_variance(value, variance)
        assert np.isfinite(pooled).all() and pooled[0, 0].min() > 0


def test_a_neighbours_firefly_becomes_its_median_and_nothing_else_changes():
    rng = np.random.default_rng(4)
    value = (0.2 + 0.07 * rng.standard_normal((24, 24, 3))).astype(np.float32)
    variance = np.full_like(value, 0.005)
    assert np.array_equal(without_fireflies(value, pooled_variance(value, variance)), value)
    value[5, 7], variance[5, 7] = 1e6, 1e12
    cleaned = without_fireflies(value, pooled_variance(value, variance))
    assert 0.0 < cleaned[5, 7].mean() < 0.5
    cleaned[5, 7] = value[5, 7]
    assert np.array_equal(cleaned, value)


def test_a_centre_firefly_is_told_from_noise_three_pooled_sigmas_above_its_median():
    """What the filter weighs by colour alone (filter/stage.py): a 4-spp firefly of 8.2
    on cornell-glass, two lamp hits among four paths, and nothing of ordinary noise."""
    rng = np.random.default_rng(6)
    value = (0.2 + 0.07 * rng.standard_normal((32, 40, 3))).astype(np.float32)
    variance = np.full_like(value, 0.07 ** 2)
    brightness = brightness_of(value)
    assert not brightness.fireflies(pooled_variance(value, variance, brightness=brightness),
                                    CENTRE_FIREFLY_SIGMAS)[2:-2, 2:-2].any()
    value[9, 30], variance[9, 30] = 8.2, 22.3
    brightness = brightness_of(value)
    fireflies = brightness.fireflies(pooled_variance(value, variance, brightness=brightness), CENTRE_FIREFLY_SIGMAS)
    assert fireflies[9, 30] and fireflies.sum() == 1
