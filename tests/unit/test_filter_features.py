"""The features' prefilter (filter/features.py) when the render gives them no
variance (1 spp): isolated jumps, as behind glass, are noise; straight edges are not;
and which components keep their features unspread, and which centres go by colour
alone at 1 spp (filter/stage.py)."""
from __future__ import annotations

import numpy as np
import pytest

from services.filter import NLMeansParams
from services.filter.features import feature_noise_floor, one_sample_variance, prefiltered_features
from services.filter.stage import FilterInputs, filter_inputs, keeps_exact_features
from services.flow.inputs import RenderFrame
from services.pipeline.spec import JobSpec
from services.render.stage import variance_of_mean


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


def test_a_scatter_of_two_surfaces_is_noise_on_both_sides_and_edges_are_not():
    """A highlight's edge in a metal ball: three pixels in ten, at random, are a second
    surface (depth 0.5 among 4), and the render saw no variance in any (a pixel's one or
    two paths went the same way). The majority's pixels equal their median, yet are
    noisy too, spread; unspread, and on either side of a straight edge, they are not."""
    rng = np.random.default_rng(3)
    depth, _ = depth_with_an_edge_and_jumps()
    depth[:, :8] = np.where(rng.uniform(size=(16, 8)) < 0.3, 0.5, 4.0)[..., None]
    one_sample = one_sample_variance(depth)
    majority = np.zeros(depth.shape[:2], bool)  # the pixels of 4 that match their median exactly
    majority[2:-2, 2:6] = (depth[2:-2, 2:6, 0] == 4.0) & (one_sample[2:-2, 2:6, 0] == 0)
    assert majority.sum() > 20
    for spp in (1, 2):
        np.testing.assert_array_equal(feature_noise_floor(depth, spp, spread=False), one_sample / spp)
        spread = feature_noise_floor(depth, spp) * spp
        assert np.all(spread[majority] > 0.2)
        assert np.all(spread >= one_sample)
        assert not np.any(spread[:, 10:14])  # the edge at 11 | 12, no jump within two pixels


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


@pytest.mark.parametrize("spp", [1, 2, 16])
def test_the_emitters_outline_keeps_its_features_exact_and_the_residual_at_one_spp(spp):
    frame = RenderFrame.from_layers(
        {name: np.zeros((1, 1, 3), np.float32) for c in ("emission", "residual", "reflection") for name in (c, c + ".var")}
        | {"color": np.zeros((1, 1, 3), np.float32)},
        {"components": "reflection,emission,residual", "emission_components": "emission", "spp": str(spp)})
    assert keeps_exact_features("emission", frame)
    assert keeps_exact_features("residual", frame) == (spp == 1)
    assert not keeps_exact_features("reflection", frame)


def lamp_and_its_mirror_image(mirror="reflection", size=48, seed=0):
    """1 spp, one frame: a lamp seen directly (emission 17), the pixels of whose outline
    are each one sample's hit or miss; beside it the lamp seen in a mirror (`mirror`:
    the reflection, or the residual, where a lamp seen through specular chains goes), a
    scatter of hits (13.4) among the misses that saw the ceiling. A hit's features are
    the lamp's (albedo 0), a miss's the ceiling's (0.8)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size]
    box = lambda lo, hi: (y >= lo) & (y < hi) & (x >= lo) & (x < hi)
    outline = box(7, 25) & ~box(9, 23)
    lamp = np.where(outline, rng.uniform(size=(size, size)) < 0.5, box(8, 24))
    mirrored = box(28, 44) & (rng.uniform(size=(size, size)) < 0.6)
    three = lambda a: np.repeat(a[..., None], 3, -1).astype(np.float32)
    layers = {"emission": three(17.0 * lamp), mirror: three(13.4 * mirrored)}
    for c in ("emission", mirror):  # at 1 spp the render's variance is the 3x3 spread
        layers[f"{c}.var"] = variance_of_mean(layers[c], layers[c] ** 2, 1).astype(np.float32)
    layers["color"] = layers["emission"] + layers[mirror]
    layers["albedo"] = three(np.where(lamp | mirrored, 0.0, 0.8))
    layers["normal"] = np.broadcast_to(np.array([0, -1, 0], np.float32), (size, size, 3)).copy()
    layers["depth"] = np.full((size, size, 1), 2.0, np.float32)
    layers["visibility"] = np.ones((size, size, 1), np.float32)
    for feature in ("albedo", "normal", "depth", "visibility"):
        layers[f"{feature}.var"] = np.zeros_like(layers[feature])
    attributes = {"components": f"emission,{mirror}", "emission_components": "emission", "spp": "1", "frame": "0"}
    return RenderFrame.from_layers(layers, attributes), box


@pytest.mark.parametrize("mirror", ["reflection", "residual"])
def test_at_one_spp_a_mirrored_scatter_is_smoothed_and_the_lamp_stays_within_its_outline(mirror):
    """The lamp in a mirror: the reflection's features spread, its hits and misses are
    one noisy surface; the residual's kept exact, but its centres near a miss weighed by
    colour alone; either way they average out (before, each kept its kind: the core's
    spread 4.8 of the input's 6.7). The emission's features kept exact, no light leaves
    the lamp's outline and none of its inside is lost (spread, 0.21 leaked two pixels
    out and the inside fell to 16.25)."""
    frame, box = lamp_and_its_mirror_image(mirror)
    inputs = FilterInputs(0, {0: frame}, {"prev": None, "next": None}, 0, 0, 0.0)
    filtered, _, _ = filter_inputs(inputs, JobSpec(frames="0:1", spp=1, resolution=(48, 48)))
    emission, mirrored = filtered["emission"][..., 0], filtered[mirror][..., 0]
    assert emission[box(4, 28) & ~box(6, 26)].max() < 1e-3
    assert emission[box(10, 22)].min() > 16.99
    core = box(31, 41)
    assert mirrored[core].std() < 0.25 * frame.layers[mirror][..., 0][core].std()


def test_the_emitter_seen_directly_is_the_mean_of_the_renders_samples_and_the_primary_pass():
    """Below 16 spp the render adds the lamp as 16 primary rays a pixel saw it: with
    the render's own sample, the mean of the 17 is the emission, unweighed, and the
    lamp's outline needs no second feature set."""
    frame, box = lamp_and_its_mirror_image("reflection")
    from_pass = np.repeat(np.where(box(8, 24), 17.0, 0.0)[..., None], 3, -1).astype(np.float32)
    frame.layers["primary_emission"] = from_pass
    frame.attributes["primary_pass_spp"] = "16"
    inputs = FilterInputs(0, {0: frame}, {"prev": None, "next": None}, 0, 0, 0.0)
    filtered, attributes, _ = filter_inputs(inputs, JobSpec(frames="0:1", spp=1, resolution=(48, 48)))
    np.testing.assert_allclose(filtered["emission"], (16 * from_pass + frame.layers["emission"]) / 17, rtol=1e-6)
    assert attributes["filter.emission.window"] == "0:primary pass" and attributes["filter.emission.radius"] == "0"
