"""The features' prefilter (filter/features.py) when the render gives them no
variance (1 spp): isolated jumps, as behind glass, are noise; straight edges are not."""
from __future__ import annotations

import numpy as np

from services.filter import NLMeansParams
from services.filter.features import feature_noise_floor, one_sample_variance, prefiltered_features


def depth_with_an_edge_and_jumps():
    """Depth 4 left, 6 right; a few isolated pixels at 0.5, as where one path was
    reflected off glass instead of refracted."""
    depth = np.where(np.arange(24) < 12, 4.0, 6.0).astype(np.float32)[None, :, None].repeat(16, 0)
    jumps = [(3, 4), (8, 18), (12, 6)]
    for y, x in jumps:
        depth[y, x] = 0.5
    return depth, jumps


def test_one_sample_variance_sees_jumps_not_edges():
    depth, jumps = depth_with_an_edge_and_jumps()
    variance = one_sample_variance(depth)
    for y, x in jumps:
        assert variance[y, x, 0] > 1.0
    variance[tuple(np.array(jumps).T)] = 0
    assert not np.any(variance)  # both sides of the edge, and the jumps' neighbours
    assert not np.any(one_sample_variance(np.ones((2, 5, 3), np.float32)))


def test_from_two_spp_a_scatter_of_two_surfaces_is_noise_on_both_sides_and_edges_are_not():
    """A highlight's edge in a metal ball: three pixels in ten, at random, are a second
    surface (depth 0.5 among 4), and the render saw no variance in any (a pixel's two
    paths went the same way). The majority's pixels equal their median, yet are noisy
    too from 2 spp on; at 1 spp, and on either side of a straight edge, nothing
    changes."""
    rng = np.random.default_rng(3)
    depth, _ = depth_with_an_edge_and_jumps()
    depth[:, :8] = np.where(rng.uniform(size=(16, 8)) < 0.3, 0.5, 4.0)[..., None]
    one_sample = one_sample_variance(depth)
    majority = np.zeros(depth.shape[:2], bool)  # the pixels of 4 that match their median exactly
    majority[2:-2, 2:6] = (depth[2:-2, 2:6, 0] == 4.0) & (one_sample[2:-2, 2:6, 0] == 0)
    assert majority.sum() > 20
    np.testing.assert_array_equal(feature_noise_floor(depth, 1), one_sample)
    at_two = feature_noise_floor(depth, 2)
    assert np.all(at_two[majority] > 0.1)
    assert np.all(at_two >= one_sample / 2)
    assert not np.any(at_two[:, 10:14])  # the edge at 11 | 12, no jump within two pixels


def test_a_feature_without_variance_loses_its_jumps_and_keeps_its_edge():
    depth, jumps = depth_with_an_edge_and_jumps()
    layers = {"depth": depth, "depth.var": np.zeros_like(depth)}
    features, _ = prefiltered_features(layers, ["depth"], NLMeansParams(), 1.0)
    filtered = features["depth"][..., 0]
    for y, x in jumps:  # the 3x3 prefilter keeps 1/9 of the jump at most
        side = 4.0 if x < 12 else 6.0
        assert abs(filtered[y, x] - side) < 0.2 * abs(0.5 - side)
    np.testing.assert_array_equal(filtered[:, 11], 4.0)
    np.testing.assert_array_equal(filtered[:, 12], 6.0)


def test_at_a_few_spp_jumps_the_render_saw_no_variance_in_are_noise_still():
    # Two paths per pixel, both reflected at the jumps: the render's variance is 0 there.
    depth, jumps = depth_with_an_edge_and_jumps()
    layers = {"depth": depth, "depth.var": np.zeros_like(depth)}
    features, variances = prefiltered_features(layers, ["depth"], NLMeansParams(), 1.0, spp=2)
    for y, x in jumps:
        side = 4.0 if x < 12 else 6.0
        assert abs(features["depth"][y, x, 0] - side) < 0.2 * abs(0.5 - side)
    np.testing.assert_array_equal(features["depth"][:, 11, 0], 4.0)
    np.testing.assert_array_equal(features["depth"][:, 12, 0], 6.0)
    # At many spp the jumps are taken as real: the deviation over 4096 spp is too small
    # a variance to explain them.
    features, _ = prefiltered_features(layers, ["depth"], NLMeansParams(), 1.0, spp=4096)
    for y, x in jumps:
        assert features["depth"][y, x, 0] < 1.0
