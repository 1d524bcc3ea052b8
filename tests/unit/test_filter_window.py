"""The window of a component packed straight into the kernel's layout
(`window.WindowPacker`) is, bit for bit, the window built of WindowFrames (frame t as
centres and as candidates, each neighbour's layers warped by `warp_with_variance`)
and packed by `nlmeans.pack_window`: the definition it replaces."""
from __future__ import annotations

import re
from dataclasses import replace

import numpy as np
import pytest

from services.filter import NLMeansParams
from services.filter.kernel import HOST_LEVEL2_BYTES, joint_nlmeans_kernel, widest_fitting_tile
from services.filter.nlmeans import (WindowFrame, feature_gradient_norm, joint_nlmeans, local_variance_floor,
                                     pack_window)
from services.filter.stage import filter_component, filter_inputs, read_filter_inputs
from services.filter.variance import centre_variance, pooled_variance, without_fireflies
from services.filter.window import Motion, Neighbour, PreparedFrame, WindowPacker
from services.flow.inputs import RenderFrame
from services.flow.stage import flow_frames, flow_pair
from services.flow.warp import warp_with_variance
from services.pipeline.spec import JobSpec
from services.quality.synthetic import SyntheticScene
from services.store.exr import write_exr
from services.store.layout import JobLayout

SHAPE = (37, 45)
NAMES = ["albedo", "normal", "depth", "visibility"]
K_F, TAU, VARIANCE_SCALE = 0.6, 0.001, 10.0


def render_of(rng, t, component_scale=1.0):
    """A render of one component, `light`, at 4 spp: its variance a sample variance."""
    light = (component_scale * rng.uniform(0.1, 2.0, SHAPE + (3,))).astype(np.float32)
    variance = rng.uniform(0, 0.05, SHAPE + (3,)).astype(np.float32)
    variance.flat[::7], variance.flat[3::11], variance.flat[5::13] = 0.0, -0.0, -1e-3  # as a render may give them
    layers = {"light": light, "light.var": variance, "color": light}
    return RenderFrame.from_layers(layers, {"components": "light", "frame": str(t), "spp": "4"})


def prepared(rng, t, visibility=None, component_scale=1.0):
    """A frame with the four features, already 'prefiltered'."""
    render = render_of(rng, t, component_scale)
    y, x = np.mgrid[0:SHAPE[0], 0:SHAPE[1]][..., None] / 9.0
    smooth = lambda channels: (0.5 + 0.3 * np.sin(x + np.arange(channels)) * np.cos(y)
                               + rng.normal(0, 0.01, SHAPE + (channels,)))
    features = {"albedo": smooth(3), "normal": smooth(3), "depth": smooth(1),
                "visibility": np.ones(SHAPE + (1,)) if visibility is None else visibility}
    features = {n: f.astype(np.float32) for n, f in features.items()}
    variances = {n: rng.uniform(-1e-4, 1e-3, f.shape).astype(np.float32) for n, f in features.items()}
    gradients = {n: feature_gradient_norm(f) for n, f in features.items()}
    return PreparedFrame(t, render, features, variances, gradients)


def motion(rng, valid_fraction=0.8):
    """Smooth motion with a part that leaves the image, and a random validity mask."""
    height, width = SHAPE
    y, x = np.mgrid[0:height, 0:width].astype(np.float32)
    vectors = np.stack([2.5 * np.sin(y / 7) + 0.3 * x / width * 8, 1.5 * np.cos(x / 5) - 0.2], axis=-1)
    vectors += rng.normal(0, 0.2, vectors.shape)
    valid = (rng.uniform(size=SHAPE) < valid_fraction).astype(np.float32)
    return Motion(vectors.astype(np.float32), valid, "flow")


def reference_window(centre, value, variance, pooled, neighbours):
    """The window as WindowFrames: frame t twice (centres with valid 0, then
    candidates), then every neighbour with each layer warped on its own."""
    features = lambda frame: ({n: frame.features[n] for n in NAMES}, {n: frame.feature_variances[n] for n in NAMES})
    candidates = WindowFrame(value, pooled, np.ones(SHAPE, np.float32), *features(centre),
                             {n: centre.feature_gradients[n] for n in NAMES})
    centres = WindowFrame(value, centre_variance(variance, pooled), np.zeros(SHAPE, np.float32),
                          candidates.features, candidates.feature_variances, candidates.feature_gradients)
    window = [centres, candidates]
    for neighbour in neighbours:
        warped_value, warped_variance, inside = warp_with_variance(neighbour.value, neighbour.variance,
                                                                   neighbour.motion.vectors)
        warped_features, warped_feature_variances = {}, {}
        for n in NAMES:
            warped_features[n], warped_feature_variances[n], _ = warp_with_variance(
                neighbour.frame.features[n], neighbour.frame.feature_variances[n], neighbour.motion.vectors)
        valid = ((neighbour.motion.valid > 0) & inside).astype(np.float32)
        window.append(WindowFrame(warped_value, warped_variance, valid, warped_features, warped_feature_variances))
    return window


def signal(frame):
    value, variance = frame.render.filtered_signal("light")
    pooled = pooled_variance(value, variance)
    return value, variance, pooled


def neighbour_of(rng, frame):
    value, _, pooled = signal(frame)
    return Neighbour(without_fireflies(value, pooled), pooled, frame, motion(rng))


def assert_packed_alike(packed, expected):
    for name in ("values", "variances", "valid", "features", "feature_variances", "group_start", "inv_feature_norm"):
        got, want = getattr(packed, name), getattr(expected, name)
        assert got.shape == want.shape and got.dtype == want.dtype, name
        assert np.array_equal(got.view(np.uint8), want.view(np.uint8)), name  # the bits, signed zeros included
    assert (packed.height, packed.width, packed.pad) == (expected.height, expected.width, expected.pad)


def test_packed_windows_are_the_window_frames_packed_for_every_component_in_turn():
    """Components in a row through one packer, so that each finds the buffers of the
    one before: two neighbours, then one (fewer frames, same buffers), then none
    (frame t alone, another pad), then two again with frame t prepared with other
    features (as the components that keep their features exact have it), then back."""
    rng = np.random.default_rng(3)
    centre, other_centre = prepared(rng, 1), prepared(rng, 1)
    frames = [prepared(rng, 0), prepared(rng, 2)]
    packer = WindowPacker(2, NAMES, K_F, TAU, VARIANCE_SCALE)
    for count, pad, centre in ((2, 8, centre), (1, 8, centre), (0, 13, centre), (0, 13, other_centre),
                               (2, 8, centre)):
        centre.render = render_of(rng, 1)  # another component, the same features
        value, variance, pooled = signal(centre)
        neighbours = [neighbour_of(rng, frame) for frame in frames[:count]]
        packed = packer.pack(centre, value, variance, pooled, neighbours, pad)
        expected = pack_window(reference_window(centre, value, variance, pooled, neighbours), pad, K_F, TAU, NAMES,
                               VARIANCE_SCALE)
        assert_packed_alike(packed, expected)
        assert packed.values.shape[0] == 2 + count


def test_frame_t_as_candidates_is_read_from_the_centres_tile_copies_to_the_same_bits():
    """The packer's window[1] holds frame t's pixels again, with the centres' values
    and features (`nlmeans.PackedWindow.centres_as_candidates`): the kernel reads all
    of its planes but the variances from the centres' tile copies, and must give the
    bits it gives copying them anew."""
    rng = np.random.default_rng(6)
    centre = prepared(rng, 1)
    value, variance, pooled = signal(centre)
    neighbours = [neighbour_of(rng, prepared(rng, t)) for t in (0, 2)]
    packed = WindowPacker(2, NAMES, K_F, TAU, VARIANCE_SCALE).pack(centre, value, variance, pooled, neighbours, 8)
    assert packed.centres_as_candidates == 1
    for name in ("values", "features", "feature_variances"):
        assert np.array_equal(getattr(packed, name)[1], getattr(packed, name)[0]), name
    arguments = (packed.values, packed.variances, local_variance_floor(packed, 3, 0.1), packed.valid,
                 packed.features, packed.feature_variances, packed.group_start, packed.inv_feature_norm,
                 packed.height, packed.width, packed.pad, 5, 3, np.float32(0.45), np.float32(1e-4), True,
                 widest_fitting_tile(HOST_LEVEL2_BYTES, packed.pad))
    shared, copied = joint_nlmeans_kernel(*arguments, 1), joint_nlmeans_kernel(*arguments, 0)
    assert np.any(shared[0])
    for got, want in zip(shared, copied):
        assert np.array_equal(got.view(np.uint8), want.view(np.uint8))


@pytest.mark.parametrize("broken", [False, True])
def test_a_feature_constant_in_frame_t_is_compared_only_where_a_neighbour_breaks_it(broken):
    """Visibility 0 everywhere (a frame in shadow) warps to exactly 0 and is left
    out; lit in part of frame t+1, it is compared. (A constant 1 would not do: the
    bilinear weights sum to 1 only to within rounding.)"""
    rng = np.random.default_rng(4)
    shadow = np.zeros(SHAPE + (1,), np.float32)
    centre = prepared(rng, 1, visibility=shadow)
    visibility = shadow.copy()
    if broken:
        visibility[10:20, 5:30] = 1.0
    frames = [prepared(rng, 0, visibility=shadow), prepared(rng, 2, visibility=visibility)]
    neighbours = [neighbour_of(rng, frame) for frame in frames]
    packer = WindowPacker(2, NAMES, K_F, TAU, VARIANCE_SCALE)
    assert packer.compared_features(centre, neighbours) == (NAMES if broken else NAMES[:3])
    value, variance, pooled = signal(centre)
    packed = packer.pack(centre, value, variance, pooled, neighbours, 8)
    expected = pack_window(reference_window(centre, value, variance, pooled, neighbours), 8, K_F, TAU, NAMES,
                           VARIANCE_SCALE)
    assert_packed_alike(packed, expected)


@pytest.mark.parametrize("lit", [None, 0, 2])
def test_a_component_black_in_frame_t_is_zero_only_where_its_whole_window_is(lit):
    """The component is checked for zeros before its window is built: black in frame
    t but lit in a neighbour, it is filtered (the neighbour's light is a candidate),
    and matches the kernel run on the window of WindowFrames."""
    rng = np.random.default_rng(5)
    frames = {t: prepared(rng, t, component_scale=0.0 if t != lit else 0.1) for t in (0, 1, 2)}
    motions = {d: motion(rng) for d in ("prev", "next")}
    flows = {d: {"light." + ("flow_bwd" if d == "prev" else "flow_fwd"): m.vectors,
                 "light." + ("flow_bwd" if d == "prev" else "flow_fwd") + "_valid": m.valid[..., None]}
             for d, m in motions.items()}
    params = NLMeansParams()
    packer = WindowPacker(2, NAMES, params.k_f, params.tau, params.feature_variance_scale)
    filtered, described, radius = filter_component("light", frames, 1, flows, packer, params)
    assert described == ["1", "0:flow", "2:flow"] and radius == params.radius
    if lit is None:
        assert np.array_equal(filtered, np.zeros(SHAPE + (3,), np.float32))
        return
    value, variance, pooled = signal(frames[1])
    neighbours = [neighbour_of(rng, frames[s]) for s in (0, 2)]
    for neighbour, direction in zip(neighbours, ("prev", "next")):
        neighbour.motion = motions[direction]
    expected, _ = joint_nlmeans(reference_window(frames[1], value, variance, pooled, neighbours), params.radius,
                                params.patch, params.k_c, params.k_f, params.tau, params.epsilon, NAMES)
    assert np.any(expected)
    np.testing.assert_array_equal(filtered, expected)


def reference_scatter_level(luminance, median, floor, radius):
    """`_scatter_level` written out: where the 3x3 median is below the floor, the mean
    luminance of the window's pixels whose median is below it too, less the two
    largest, where there are more than two."""
    from numpy.lib.stride_tricks import sliding_window_view

    dark = np.pad(median < floor, radius, constant_values=False)
    samples = np.where(dark, np.pad(luminance.astype(np.float64), radius), 0.0)
    side = 2 * radius + 1
    windows = np.sort(sliding_window_view(samples, (side, side)).reshape(*luminance.shape, -1), axis=-1)
    count = sliding_window_view(dark, (side, side)).sum(axis=(-2, -1))
    trimmed = (windows.sum(axis=-1) - windows[..., -1] - windows[..., -2]) / np.maximum(count - 2, 1)
    level = np.where(count > 2, np.maximum(trimmed, median), median)
    return np.where(median < floor, level, median).astype(np.float32)


def reference_pooled_variance(value, variance, sigma=5.0, radius=10, h=1.0, from_spread=False):
    """The pooled variance of `variance.py` written out in numpy: the separable
    bilateral of the relative variance (of the variance as it is, `from_spread`; rows
    with the outlier penalty, then columns), the same tabled weights, sums in
    float64."""
    import cv2

    from services.filter import variance as pooling
    luminance = np.maximum(value.astype(np.float64), 0).mean(axis=-1).astype(np.float32)
    median = cv2.medianBlur(luminance, 3)
    level = float(median.mean(dtype=np.float64)) or float(luminance.mean(dtype=np.float64))
    floor = np.float32(max(pooling.GUIDE_FLOOR * level, float(np.finfo(np.float32).tiny)))
    guide = np.log(median + floor)
    surroundings = np.log(reference_scatter_level(luminance, median, floor, pooling.SCATTER_RADIUS) + floor)
    above = np.maximum(np.log(luminance + floor) - surroundings, 0)
    step = pooling._TABLE_SIZE / pooling._TABLE_END
    penalty = above * above * np.float32(step / (2.0 * pooling.OUTLIER_RANGE ** 2))
    spatial = np.exp(-np.arange(-radius, radius + 1) ** 2 / (2.0 * sigma * sigma)).astype(np.float32)
    table, last = pooling._RANGE_TABLE, pooling._TABLE_SIZE - 1
    scale = np.float32(step / (2.0 * h * h))

    def weight(guide_p, guide_q, penalty_q, k):
        position = (guide_q - guide_p) ** 2 * scale + penalty_q
        return spatial[k + radius] * table[np.minimum(position, last).astype(np.int32)]

    def pool(signal, guide, penalty):  # along axis 1 of (H, W, C), taps inside the image only
        numerator, denominator = np.zeros(signal.shape), np.zeros(signal.shape[:2])
        width = signal.shape[1]
        for k in range(-radius, radius + 1):
            p = slice(max(0, -k), min(width, width - k))
            q = slice(max(0, k), min(width, width + k))
            w = weight(guide[:, p], guide[:, q], penalty[:, q], k).astype(np.float64)
            numerator[:, p] += w[..., None] * signal[:, q]
            denominator[:, p] += w
        return np.where(denominator[..., None] > 0, numerator / np.maximum(denominator, 1e-300)[..., None], signal)

    brightness_squared = np.ones_like(guide, np.float64) if from_spread else np.exp(2.0 * guide.astype(np.float64))
    relative = np.maximum(variance, 0) / brightness_squared[..., None]
    rows = pool(relative, guide, penalty)
    columns = pool(rows.transpose(1, 0, 2), guide.T, np.zeros_like(penalty.T)).transpose(1, 0, 2)
    return columns * brightness_squared[..., None]


@pytest.mark.parametrize("from_spread", [False, True])
def test_pooled_variance_of_a_sparse_component_is_the_bilateral_written_out(from_spread):
    """A mirror-like component: a lit band of rows, nothing elsewhere, with variance
    in part of the band only. Rows without variance are skipped by the pass along
    rows; the pass down the columns must still pool those near the variance."""
    rng = np.random.default_rng(6)
    value = np.zeros((90, 70, 3), np.float32)
    variance = np.zeros_like(value)
    value[10:46, 10:50] = rng.uniform(0.5, 2.0, (36, 40, 3))
    variance[20:31, 10:50] = 0.01 * value[20:31, 10:50] ** 2
    pooled = pooled_variance(value, variance, from_spread=from_spread)
    expected = reference_pooled_variance(value, variance, from_spread=from_spread)
    np.testing.assert_allclose(pooled, expected, rtol=1e-5, atol=1e-30)
    assert np.all(pooled[12:20, 12:48] > 0) and np.all(pooled[31:39, 12:48] > 0)  # rows pooled from their taps
    assert np.all(pooled[:10] == 0) and np.all(pooled[46:] == 0)  # no tap reaches the light: nothing pooled


def test_pooled_variance_of_a_scatter_of_samples_is_the_bilateral_written_out():
    """Hits among zeros, one pixel in 7, beside a lit block: the scatter's level, which
    the hits' outlier penalty is measured from there, follows the reference."""
    rng = np.random.default_rng(7)
    value = np.where(rng.uniform(size=(40, 50, 1)) < 1 / 7, rng.uniform(5.0, 15.0, (40, 50, 3)), 0.0)
    value[:, 35:] = rng.uniform(0.5, 2.0, (40, 15, 3))
    value = value.astype(np.float32)
    variance = (0.3 * value ** 2).astype(np.float32)
    np.testing.assert_allclose(pooled_variance(value, variance), reference_pooled_variance(value, variance),
                               rtol=1e-5, atol=1e-30)


@pytest.mark.parametrize("spp", ["0", "-2", "2.5", "x"])
def test_a_render_whose_spp_is_no_count_of_samples_is_refused_by_name(spp):
    """Read as 0 the variance of the mean was divided by zero and the frame filtered to black."""
    layers = {"light": np.ones(SHAPE + (3,), np.float32), "light.var": np.zeros(SHAPE + (3,), np.float32),
              "color": np.ones(SHAPE + (3,), np.float32)}
    with pytest.raises(ValueError, match=f"the attribute 'spp' is '{re.escape(spp)}', not a whole number"):
        RenderFrame.from_layers(layers, {"components": "light", "spp": spp})


def test_flows_made_in_memory_filter_as_those_read_from_their_files(tmp_path):
    """`flow_frames` returns the layers flow/TTTT.exr holds, valid masks (H, W, 1)
    included (in-memory (H, W) masks raised a TypingError in the filter)."""
    layout, scene = JobLayout(tmp_path), SyntheticScene(12, 10)
    for t in range(3):
        write_exr(layout.render(t), *scene.noisy(t, 4))
    for t in range(2):
        flow_pair(layout, t)
    spec = JobSpec(frames="0:3", spp=4)
    from_files = read_filter_inputs(layout, spec, 1)
    renders = from_files.renders
    in_memory = replace(from_files, flows={"prev": flow_frames(renders[0], renders[1])[0],
                                           "next": flow_frames(renders[1], renders[2])[0]})
    assert in_memory.flows["next"]["diffuse_direct.flow_fwd_valid"].shape == (12, 10, 1)
    expected, _, _ = filter_inputs(from_files, spec)
    got, _, _ = filter_inputs(in_memory, spec)
    for name, layer in expected.items():
        np.testing.assert_array_equal(got[name], layer, err_msg=name)
