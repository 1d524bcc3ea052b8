"""The filter and flow at the extremes: 1 spp, 1x1 and 3x2 images, one frame, black
frames, fireflies, NaN/Inf in the inputs, zero variance, zero albedo, parameters at
their bounds. Every output finite and of the right size; black stays exactly black;
non-finite inputs are replaced and counted, never propagated."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from services.filter import NLMeansParams, filter_frame
from services.flow import flow_pair
from services.pipeline.spec import FilterSpec, JobSpec
from services.quality.synthetic import SyntheticScene
from services.store.exr import channel_letters, read_exr, write_exr
from services.store.layout import JobLayout

COMPONENTS = ("diffuse_direct", "reflection", "residual")
DIFFUSE = ("diffuse_direct",)


def contract_frame(height, width, value=0.5, variance=0.01, albedo=0.6, seed=0, t=0):
    """A frame with every layer the contract names, noisy around `value`."""
    rng = np.random.default_rng([seed, t])
    shape = (height, width, 3)
    noisy = lambda: (value + np.sqrt(variance) * rng.standard_normal(shape)).astype(np.float32)
    layers = {}
    for c in COMPONENTS:
        if c in DIFFUSE:
            layers[f"{c}.albedo"] = np.full(shape, albedo, np.float32)
            layers[f"{c}.irradiance"] = noisy()
            layers[f"{c}.irradiance.var"] = np.full(shape, variance, np.float32)
            layers[c] = layers[f"{c}.albedo"] * layers[f"{c}.irradiance"]
            layers[f"{c}.var"] = layers[f"{c}.albedo"] ** 2 * variance
        else:
            layers[c] = noisy()
            layers[f"{c}.var"] = np.full(shape, variance, np.float32)
    layers["color"] = np.sum([layers[c] for c in COMPONENTS], axis=0).astype(np.float32)
    layers["albedo"] = np.full(shape, albedo, np.float32)
    layers["normal"] = np.broadcast_to(np.array([0, 0, 1], np.float32), shape).copy()
    layers["depth"] = np.full((height, width, 1), 3.0, np.float32)
    layers["visibility"] = np.ones((height, width, 1), np.float32)
    for feature in ("albedo", "normal", "depth", "visibility"):
        layers[f"{feature}.var"] = np.zeros_like(layers[feature])
    attributes = {"components": ",".join(COMPONENTS), "diffuse_components": ",".join(DIFFUSE),
                  "spp": "1", "frame": str(t)}
    return layers, attributes


def write_raw_exr(path: Path, layers, attributes):
    """An EXR as another tool might write it: NaN and Inf kept (write_exr replaces them)."""
    channels = {}
    for name, array in layers.items():
        array = array if array.ndim == 3 else array[..., None]
        for i, letter in enumerate(channel_letters(name, array.shape[2])):
            channels[f"{name}.{letter}"] = np.ascontiguousarray(array[..., i], np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
              **{f"pathfarm.{k}": v for k, v in attributes.items()}}
    path.parent.mkdir(parents=True, exist_ok=True)
    with OpenEXR.File(header, channels) as exr:
        exr.write(str(path))


def run_job(root: Path, frames: list[tuple[dict, dict]], temporal: bool = True,
            params: NLMeansParams = NLMeansParams(), writer=write_exr):
    layout = JobLayout(root)
    for t, (layers, attributes) in enumerate(frames):
        writer(layout.render(t), layers, attributes)
    spec = JobSpec(frames=f"0:{len(frames)}", spp=1, filter=FilterSpec(temporal=temporal))
    if temporal:
        for t in range(len(frames) - 1):
            flow_pair(layout, t)
    results = [read_exr(filter_frame(layout, spec, t, params)) for t in range(len(frames))]
    return layout, results


def assert_sound(results, height, width):
    for layers, _ in results:
        assert set(layers) == {"color", *COMPONENTS}
        for name, array in layers.items():
            assert array.shape == (height, width, 3), name
            assert np.isfinite(array).all(), name


def test_one_sample_per_pixel(tmp_path):
    scene = SyntheticScene(24, 32, relative_std=1.5)
    frames = [scene.noisy(t, spp=1) for t in range(3)]
    _, results = run_job(tmp_path, frames)
    for (layers, _), t in zip(results, range(3)):
        assert np.isfinite(layers["color"]).all() and layers["color"].shape == (24, 32, 3)
        reference = scene.clean(t)["color"]
        error = lambda x: float(np.mean((x - reference) ** 2 / (reference ** 2 + 1e-2)))
        assert error(layers["color"]) < error(frames[t][0]["color"]) / 4


@pytest.mark.parametrize("height,width", [(1, 1), (3, 2), (2, 3)])
@pytest.mark.parametrize("temporal", [True, False])
def test_tiny_images(tmp_path, height, width, temporal):
    frames = [contract_frame(height, width, t=t) for t in range(3)]
    _, results = run_job(tmp_path, frames, temporal=temporal)
    assert_sound(results, height, width)


def test_single_frame_job_is_spatial_with_the_wide_window(tmp_path):
    layout, results = run_job(tmp_path, [contract_frame(16, 20)])
    assert_sound(results, 16, 20)
    attributes = results[0][1]
    assert attributes["filter.residual.window"] == "0" and attributes["filter.residual.radius"] == "10"
    assert not layout.flow(0).exists()


def test_a_neighbour_whose_motion_is_invalid_everywhere_is_no_neighbour(tmp_path):
    """The radius counts the frames that can contribute: with the render's motion of a
    component known but valid nowhere (its path-space walk failed everywhere), the
    component is filtered as a frame alone, at r = 10, not at r = 5 over frame t."""
    frames = []
    for t in range(3):
        layers, attributes = contract_frame(12, 12, t=t)
        for key in ("reflection.motion", "reflection.motion_prev"):
            layers[key] = np.zeros((12, 12, 2), np.float32)
            layers[f"{key}_valid"] = np.zeros((12, 12, 1), np.float32)
        frames.append((layers, attributes))
    _, results = run_job(tmp_path, frames)
    assert_sound(results, 12, 12)
    attributes = results[1][1]
    assert attributes["filter.reflection.window"] == "1,0:no valid motion,2:no valid motion"
    assert attributes["filter.reflection.radius"] == "10"
    assert attributes["filter.residual.radius"] == "5"  # flowed, valid: a window of three frames


def test_black_stays_exactly_black(tmp_path):
    frames = []
    for t in range(3):
        layers, attributes = contract_frame(12, 14, value=0.0, variance=0.0, albedo=0.0, t=t)
        layers = {k: np.zeros_like(v) for k, v in layers.items()}
        frames.append((layers, attributes))
    layout, results = run_job(tmp_path, frames)
    assert_sound(results, 12, 14)
    for layers, _ in results:
        for name, array in layers.items():
            assert np.all(array == 0.0), name
    assert not np.any(read_exr(layout.flow(0))[0]["residual.flow_fwd"])


def test_fireflies_stay_finite_and_are_not_spread(tmp_path):
    """A 1e6 sample among pixels of 0.2 ± 0.07 is far outside the noise pooled around
    it (filter/variance.py): no neighbour takes it as a candidate, in its own frame or
    warped from the next, and as a centre it is mostly replaced by its neighbours'
    mean. Nothing overflows, no value exceeds the firefly, its energy is removed
    rather than shared out over its neighbours (a bias the README reports), and the
    rest of the frame keeps its level. (With each pixel's own variance, each
    firefly was spread over ~100 pixels.)"""
    frames = []
    rng = np.random.default_rng(7)
    for t in range(3):
        layers, attributes = contract_frame(32, 32, value=0.2, variance=0.005, t=t)
        hot = rng.integers(0, 32, (6, 2))
        for y, x in hot:
            layers["reflection"][y, x] = 1e6
            layers["reflection.var"][y, x] = 1e12
        layers["color"] = np.sum([layers[c] for c in COMPONENTS], axis=0)
        frames.append((layers, attributes))
    _, results = run_job(tmp_path, frames)
    assert_sound(results, 32, 32)
    for t, (layers, _) in enumerate(results):
        filtered, noisy = layers["reflection"], frames[t][0]["reflection"]
        hot = noisy.max(axis=-1) == 1e6
        assert filtered.max() <= 1e6
        assert filtered.mean() < 0.05 * noisy.mean()
        assert np.all(filtered[hot] < 0.1 * 1e6)
        assert np.abs(filtered[~hot] - 0.2).max() < 0.1  # not one neighbour lit up
        assert np.isfinite(layers["color"]).all()


@pytest.mark.parametrize("value, variance", [(100.0, np.inf), (1e16, 2.5e31)])
def test_a_firefly_whose_variance_overflowed_is_still_replaced(tmp_path, value, variance):
    """A variance of inf (a second moment that overflowed float32, or a HALF file's) says
    nothing is known of the pixel, not that it is exact (it was made 0, and the firefly
    kept as it was); and a variance is a square, clamped far above the values' limit (at
    1e30, a 1e16 firefly at 4 spp, variance 2.5e31, came out as 3.5e15; now 5.9e13)."""
    frames = []
    for t in range(3):
        layers, attributes = contract_frame(11, 11, t=t)
        attributes["spp"] = "4"
        if t == 1:
            layers["reflection"][5, 5] = value
            layers["reflection.var"][5, 5] = variance
            layers["color"] = np.sum([layers[c] for c in COMPONENTS], axis=0)
        frames.append((layers, attributes))
    _, results = run_job(tmp_path, frames, writer=write_raw_exr)
    assert_sound(results, 11, 11)
    # as a centre it keeps only its own weight of 1 among its accepting candidates'
    assert np.all(results[1][0]["reflection"][5, 5] < 0.02 * value), results[1][0]["reflection"][5, 5]


@pytest.mark.parametrize("features_mark_the_hits", [False, True])
def test_a_scatter_of_samples_among_zeros_is_filtered_to_its_level(tmp_path, features_mark_the_hits):
    """The residual of a lamp seen through glass at 2 spp: each sample is 14.7 with
    probability 1/14, one pixel in 7 has a hit and every 3x3 median is 0. These hits
    are the signal's noise, not fireflies: they are averaged to their level, about
    1.05, in frame t and in its warped neighbours, and nothing of their light is
    lost. (With the zeros' noise taken for every pixel, nothing was filtered and the
    neighbours' hits were removed as fireflies: the mean fell to 0.4.) So too where
    the pixel's features, the mean of its paths', are the lamp's (albedo 0) for the
    path that hit it and the wall's for the other, as behind glass: compared, they
    kept each hit as it was."""
    rng = np.random.default_rng(8)
    frames = []
    for t in range(3):
        layers, attributes = contract_frame(48, 64, value=0.2, variance=0.005, t=t)
        hits = rng.uniform(size=(2, 48, 64, 1)) < 1 / 14
        samples = np.where(hits, 14.7, 0.0)
        layers["residual"] = np.repeat(samples.mean(axis=0), 3, axis=2).astype(np.float32)
        layers["residual.var"] = np.repeat(samples.var(axis=0, ddof=1) / 2, 3, axis=2).astype(np.float32)
        if features_mark_the_hits:
            albedo = np.where(hits, 0.0, 0.6)
            layers["albedo"] = np.repeat(albedo.mean(axis=0), 3, axis=2).astype(np.float32)
            layers["albedo.var"] = np.repeat(albedo.var(axis=0, ddof=1) / 2, 3, axis=2).astype(np.float32)
        layers["color"] = np.sum([layers[c] for c in COMPONENTS], axis=0)
        frames.append((layers, {**attributes, "spp": "2"}))
    _, results = run_job(tmp_path, frames)
    truth, inner = 14.7 / 14, (slice(5, -5), slice(5, -5))
    for t, (layers, _) in enumerate(results):
        filtered, noisy = layers["residual"][inner], frames[t][0]["residual"][inner]
        assert np.mean((filtered - truth) ** 2) < np.mean((noisy - truth) ** 2) / 20
        assert abs(filtered.mean() / noisy.mean() - 1) < 0.15


def test_a_tiny_steady_lamp_keeps_its_brightness(tmp_path):
    """A 2x2 lamp of 1e6 that every sample sees (low variance, in every frame) is
    signal, not a firefly: rejecting outliers must not put it out or spread it."""
    frames = []
    for t in range(3):
        layers, attributes = contract_frame(32, 32, value=0.2, variance=0.005, t=t)
        layers["reflection"][15:17, 15:17] = 1e6
        layers["reflection.var"][15:17, 15:17] = 1e6 * 1e-3
        layers["color"] = np.sum([layers[c] for c in COMPONENTS], axis=0)
        frames.append((layers, attributes))
    _, results = run_job(tmp_path, frames)
    assert_sound(results, 32, 32)
    for layers, _ in results:
        lamp = layers["reflection"][15:17, 15:17]
        np.testing.assert_allclose(lamp, 1e6, rtol=1e-3)
        around = layers["reflection"].copy()
        around[15:17, 15:17] = 0.2
        # A millionth of the lamp would add 1 to a neighbour. (Patches that hold the
        # lamp find no like patch, so its neighbours stay nearly as noisy as the input,
        # ±0.07: NL-means' rare-patch effect.)
        assert around.max() < 0.6 and around.min() > -0.3


# A -Inf normal, replaced by the largest magnitude a value may have, once overflowed
# the squares of the features' noise floor and gradient.
@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_nonfinite_inputs_are_replaced_and_counted(tmp_path):
    frames = []
    injected = 0
    for t in range(3):
        layers, attributes = contract_frame(10, 12, t=t)
        layers["reflection"][2, 3, 0] = np.nan
        layers["diffuse_direct.irradiance.var"][4, 4, 1] = np.inf
        layers["normal"][5, 6, 2] = -np.inf
        layers["residual"][0, 0] = np.nan  # three channels
        injected = 6
        frames.append((layers, attributes))
    layout, results = run_job(tmp_path, frames, writer=write_raw_exr)
    raw, _ = read_exr(layout.render(1))
    assert np.isnan(raw["reflection"][2, 3, 0])  # the input really held them
    assert_sound(results, 10, 12)
    for layers, attributes in results:
        # Frame 1 reads three renders; the ends read two; flows carry none.
        assert int(attributes["filter.nonfinite_inputs"]) in (2 * injected, 3 * injected)
    assert int(results[1][1]["filter.nonfinite_inputs"]) == 3 * injected


def test_zero_variance_everywhere(tmp_path):
    frames = []
    for t in range(2):
        layers, attributes = contract_frame(16, 16, variance=0.0, t=t)
        for name in list(layers):
            if name.endswith(".var"):
                layers[name] = np.zeros_like(layers[name])
        frames.append((layers, attributes))
    _, results = run_job(tmp_path, frames)
    assert_sound(results, 16, 16)
    # Noise-free constant input: the filter returns it unchanged.
    np.testing.assert_allclose(results[0][0]["residual"], frames[0][0]["residual"], rtol=1e-6)


def test_zero_albedo(tmp_path):
    frames = []
    for t in range(2):
        layers, attributes = contract_frame(12, 12, albedo=0.0, t=t)
        layers["diffuse_direct"] = np.zeros_like(layers["diffuse_direct"])
        frames.append((layers, attributes))
    _, results = run_job(tmp_path, frames)
    assert_sound(results, 12, 12)
    assert np.all(results[0][0]["diffuse_direct"] == 0.0)


@pytest.mark.parametrize("params", [NLMeansParams(k_c=1e-12), NLMeansParams(radius=0, spatial_radius=0),
                                    NLMeansParams(patch=0, feature_patch=0), NLMeansParams(k_f=1e-9, tau=1e-12),
                                    NLMeansParams(radius=12, spatial_radius=20, patch=6),
                                    NLMeansParams(feature_variance_scale=0.0),
                                    NLMeansParams(feature_variance_scale=1e30)])
def test_parameters_at_their_bounds(tmp_path, params):
    frames = [contract_frame(7, 9, t=t) for t in range(3)]
    _, results = run_job(tmp_path, frames, params=params)
    assert_sound(results, 7, 9)


def test_tiny_k_c_and_no_variance_keep_the_input():
    """With k_c → 0 and no noise, only identical patches would get weight: the input
    comes back unchanged."""
    from services.filter.nlmeans import WindowFrame, joint_nlmeans

    rng = np.random.default_rng(2)
    value = rng.uniform(0, 1, (9, 9, 3)).astype(np.float32)
    frame = WindowFrame(value, np.zeros_like(value), np.ones((9, 9), np.float32), {}, {})
    filtered, _ = joint_nlmeans([frame], 3, 1, 1e-6, 0.6, 0.001, 1e-10)
    np.testing.assert_array_equal(filtered, value)


def test_values_near_the_largest_float_are_clamped_and_counted_not_summed_to_inf(tmp_path):
    """A block of 3e38 is finite, but the kernel's weighted sum of it overflowed to inf,
    which the file held as black: clamped to 1e30 it stays the brightest thing there."""
    frames = []
    for t in range(3):
        layers, attributes = contract_frame(16, 16, t=t)
        layers["residual"][4:12, 4:12] = 3e38
        layers["color"] = np.sum([layers[c] for c in COMPONENTS], axis=0)
        frames.append((layers, attributes))
    _, results = run_job(tmp_path, frames, writer=write_raw_exr)
    assert_sound(results, 16, 16)
    for layers, attributes in results:
        block = layers["residual"][5:11, 5:11]
        assert np.isfinite(block).all() and block.min() > 1e29
        assert int(attributes["filter.clamped_inputs"]) >= 2 * 64 * 3
        assert attributes["filter.nonfinite_inputs"] == "0"


def test_a_flow_file_of_another_size_is_refused_by_name(tmp_path):
    """The warps read the flow at every pixel of frame t: a stale flow file of another
    size was read past its end, with no error."""
    layout, _ = run_job(tmp_path, [contract_frame(12, 16, seed=1, t=t) for t in range(3)])
    (tmp_path / "small").mkdir()
    small, _ = run_job(tmp_path / "small", [contract_frame(6, 8, seed=1, t=t) for t in range(3)])
    layout.flow(1).write_bytes(small.flow(1).read_bytes())
    spec = JobSpec(frames="0:3", spp=1)
    with pytest.raises(ValueError, match=r"flow/0001\.exr does not match the renders: .* \(6, 8\), the renders \(12, 16\)"):
        filter_frame(layout, spec, 1)


def test_a_missing_render_or_flow_of_the_window_is_named(tmp_path):
    """Whichever of the window's files is missing, the error names it and the stage
    that has not run, and nothing is written."""
    layout, _ = run_job(tmp_path, [contract_frame(12, 16, seed=2, t=t) for t in range(3)])
    spec = JobSpec(frames="0:3", spp=1)
    layout.filtered(1).unlink()
    layout.flow(1).unlink()
    with pytest.raises(FileNotFoundError, match=r"flow/0001\.exr does not exist \(its flow stage has not run\)"):
        filter_frame(layout, spec, 1)
    layout.render(2).unlink()
    with pytest.raises(FileNotFoundError, match=r"render/0002\.exr does not exist \(its render stage has not run\)"):
        filter_frame(layout, spec, 1)
    assert not layout.filtered(1).exists()
