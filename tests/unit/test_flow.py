"""Flow stage: endpoint error on synthetic pairs with known motion, occlusion masks,
HDR handling, tiny images, and the flow/TTTT.exr layout."""
from __future__ import annotations

import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from services.flow import FlowParams, flow_between, flow_pair
from services.flow.estimate import consistency_mask, log_grey, presmooth_sigma
from services.flow.warp import warp
from services.quality.synthetic import MovingTexture, SyntheticScene, endpoint_error
from services.store.exr import read_exr, write_exr
from services.store.layout import JobLayout

BORDER = 12  # motion near the edges partly leaves the image


@pytest.mark.parametrize("shift,rotation,bound", [((0.37, -0.61), 0.6, 0.1), ((0.3, 0.45), 0.0, 0.1),
                                                  ((-1.7, 2.2), 1.5, 0.15)])  # up to 4 px
def test_subpixel_shift_and_rotation_is_recovered(shift, rotation, bound):
    texture = MovingTexture(192, 224, shift=shift, rotation_deg=rotation)
    result = flow_between(texture.frame(0), texture.frame(1))
    assert result.forward.shape == (192, 224, 2) and result.forward.dtype == np.float32
    assert endpoint_error(result.forward, texture.forward_motion(), BORDER) < bound
    assert endpoint_error(result.backward, texture.backward_motion(), BORDER) < bound
    # Without occlusions nearly every pixel passes the forward-backward check.
    assert result.forward_valid[BORDER:-BORDER, BORDER:-BORDER].mean() > 0.97
    assert result.backward_valid[BORDER:-BORDER, BORDER:-BORDER].mean() > 0.97


def test_flow_does_not_depend_on_exposure_and_keeps_highlights():
    texture = MovingTexture(128, 128, dynamic_range=12.0)  # e^12: highlights 1.6e5x the shadows
    frame_0, frame_1 = texture.frame(0), texture.frame(1)
    dim = flow_between(frame_0, frame_1)
    bright = flow_between(frame_0 * 1e4, frame_1 * 1e4)
    assert endpoint_error(bright.forward, texture.forward_motion(), BORDER) < 0.1
    assert np.abs(bright.forward - dim.forward).max() < 1e-2
    grey_0, grey_1, _ = log_grey(frame_0, frame_1)
    # No clamp: the brightest pixels are still distinct values above the 0..255 range.
    assert grey_0.max() > 255 and len(np.unique(grey_0[grey_0 > 255])) > 10


def test_occlusion_mask_marks_pixels_that_get_covered():
    height, width, speed = 96, 96, 6
    background = MovingTexture(height, width, shift=(0, 0), rotation_deg=0, seed=3).frame(0)
    square = MovingTexture(height, width, shift=(speed, 0), rotation_deg=0, seed=4, dynamic_range=3)
    frames = []
    for step in (0, 1):
        image = background.copy()
        left = 30 + speed * step
        image[30:66, left:left + 30] = square.frame(step)[30:66, left:left + 30] * 4
        frames.append(image)
    result = flow_between(*frames)
    # Background columns 60..65 are covered at t+1; the smoothness term smears the
    # square's motion a few pixels either side, and the round trip catches that band.
    occlusion_band = result.forward_valid[34:62, 58:74]
    background_far = result.forward_valid[75:90, 10:85]
    assert occlusion_band.mean() < 0.5
    assert background_far.mean() > 0.95
    inside_square = result.forward[36:60, 36:54]
    assert np.abs(inside_square[..., 0] - speed).mean() < 0.2


def test_noise_sets_presmoothing_and_flow_stays_close():
    texture = MovingTexture(160, 160)
    rng = np.random.default_rng(5)
    clean = [texture.frame(0), texture.frame(1)]
    variance = [(0.1 * f) ** 2 for f in clean]
    noisy = [f + np.sqrt(v) * rng.standard_normal(f.shape).astype(np.float32) for f, v in zip(clean, variance)]
    _, _, noise = log_grey(*noisy, *variance)
    assert presmooth_sigma(0.0, FlowParams()) == 0.0
    assert 0 < presmooth_sigma(noise, FlowParams()) <= FlowParams().max_presmooth_sigma
    result = flow_between(*noisy, *variance)
    assert result.presmooth_sigma > 0
    assert endpoint_error(result.forward, texture.forward_motion(), BORDER) < 0.15


def _round_trip_through_warp(flow_ab, flow_ba):
    back, inside = warp(flow_ba, flow_ab)
    loop = ((flow_ab + back) ** 2).sum(-1)
    size = (flow_ab ** 2).sum(-1) + (back ** 2).sum(-1)
    return (inside & (loop < 0.01 * size + 0.5)).astype(np.float32)


@pytest.mark.parametrize("height,width", [(1, 1), (1, 5), (3, 2), (40, 50)])
def test_consistency_mask_is_the_round_trip_through_warp(height, width):
    rng = np.random.default_rng(height * 100 + width)
    # Motion of about a pixel (some targets leave the image), backward flows off by
    # about the tolerance, so both outcomes are common.
    forward = (rng.normal(0, 0.4, (height, width, 2)) + [1.0, -0.6]).astype(np.float32)
    backward = -forward + rng.normal(0, 0.5, (height, width, 2)).astype(np.float32)
    forward.ravel()[rng.integers(0, forward.size, 2)] = np.nan  # a broken solve fails, never crashes
    backward.ravel()[rng.integers(0, backward.size, 2)] = np.inf
    for flow_ab, flow_ba in ((forward, backward), (backward, forward)):
        mask = consistency_mask(flow_ab, flow_ba)
        assert mask.shape == (height, width) and mask.dtype == np.float32
        np.testing.assert_array_equal(mask, _round_trip_through_warp(flow_ab, flow_ba))
    if height * width > 100:
        assert 0.2 < consistency_mask(forward, backward).mean() < 0.9


def test_pairs_flowed_from_two_threads_match_pairs_flowed_one_by_one():
    # Each thread keeps its own OpenCV solvers and the backward flows share one helper
    # thread: neither may leak between pairs of different sizes.
    textures = [MovingTexture(96, 128), MovingTexture(80, 64, shift=(1.2, -0.4), rotation_deg=0.0)]
    pairs = [(t.frame(0), t.frame(1)) for t in textures]
    alone = [flow_between(*pair) for pair in pairs]
    with ThreadPoolExecutor(max_workers=2) as pool:
        together = list(pool.map(lambda pair: flow_between(*pair), pairs * 2))
    for first, second in zip(alone * 2, together):
        for field in ("forward", "backward", "forward_valid", "backward_valid"):
            np.testing.assert_array_equal(getattr(first, field), getattr(second, field))


# A parent that has flowed a pair forks a child that flows it again: as a prefork worker's
# children are forked from a process that imported pathfarm. In an interpreter of its
# own: forked from the suite's process, which holds the thread pools of every library
# the suite ran before (Dr.Jit's, OIDN's, numba's), the child once hung for 60 s in a
# full CI run, whatever pool's lock the fork had copied mid-step; 100 forks from a fresh
# interpreter after a flow and a parallel numba kernel never did.
_FORK_AFTER_A_PAIR = """
import multiprocessing, sys
import numpy as np
from services.filter.variance import pooled_variance
from services.flow import flow_between
from services.quality.synthetic import MovingTexture

texture = MovingTexture(48, 64)
pair = (texture.frame(0), texture.frame(1))
pooled_variance(pair[0], pair[0] * 0.01)  # numba's thread pool running too
parent = flow_between(*pair)

def child():
    again = flow_between(*pair)
    raise SystemExit(0 if np.array_equal(again.backward, parent.backward) else 3)

process = multiprocessing.get_context("fork").Process(target=child)
process.start()
process.join(60)
if process.is_alive():
    process.kill()
    process.join()
    sys.exit("the forked child hung")
sys.exit(process.exitcode)
"""


def test_a_process_forked_after_a_pair_can_still_flow_pairs():
    # The backward flow runs on a helper thread, which a forked child (a prefork
    # worker) does not inherit.
    result = subprocess.run([sys.executable, "-c", _FORK_AFTER_A_PAIR], cwd=Path(__file__).resolve().parents[2],
                            capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stderr[-2000:]


@pytest.mark.parametrize("height,width", [(1, 1), (2, 3), (3, 2), (9, 40)])
def test_tiny_images_give_finite_flow_of_the_right_size(height, width):
    rng = np.random.default_rng(0)
    frame_0 = rng.uniform(0, 2, (height, width, 3)).astype(np.float32)
    result = flow_between(frame_0, frame_0.copy())
    for array in (result.forward, result.backward):
        assert array.shape == (height, width, 2) and np.isfinite(array).all()
    assert result.forward_valid.shape == (height, width)


def test_black_and_constant_images_have_zero_flow():
    black = np.zeros((32, 32, 3), np.float32)
    result = flow_between(black, black)
    assert np.all(result.forward == 0) and np.all(result.backward == 0)


@pytest.mark.parametrize("firefly", [1e6, 1e14, 1e20])
@pytest.mark.parametrize("places", [
    [(0, 5, 5)], [(0, 5, 5), (1, 40, 20)], [(0, 5, 5), (0, 30, 7), (1, 40, 20)]])
def test_fireflies_do_not_flatten_the_image_into_zero_flow(firefly, places):
    """The log's offset follows the frame's level, the brightest samples ignored: from
    the plain mean, one pixel of 1e14 lifted it over every other and the flow was 0;
    from the 99.99th percentile of a 64x48 pair, two fireflies still did."""
    texture = MovingTexture(48, 64, shift=(3.2, -1.7), rotation_deg=0.0)
    frames = [texture.frame(0).copy(), texture.frame(1).copy()]
    for t, y, x in places:
        frames[t][y, x] = firefly
    frame_0, frame_1 = frames
    result = flow_between(frame_0, frame_1)
    assert endpoint_error(result.forward, texture.forward_motion(), 8) < 0.15
    assert result.forward_valid.mean() < 0.95  # the texture entering at the edge has no match


def _write_render(layout: JobLayout, scene: SyntheticScene, t: int, spp: int = 4096):
    layers, attributes = scene.noisy(t, spp)
    write_exr(layout.render(t), layers, attributes)


def test_flow_pair_writes_the_flow_file(tmp_path):
    layout = JobLayout(tmp_path)
    scene = SyntheticScene(64, 80, shift=(0.6, -0.3), rotation_deg=0.0)
    for t in (0, 1):
        _write_render(layout, scene, t)
    path = flow_pair(layout, 0)
    assert path == layout.flow(0)
    layers, attributes = read_exr(path)
    # No path-space motion in these renders, so reflection, transmission and emission
    # are flowed on their own images too.
    flowed = attributes["flowed_components"].split(",")
    assert flowed == list(scene.components)
    for c in flowed:
        assert layers[f"{c}.flow_fwd"].shape == (64, 80, 2)
        assert layers[f"{c}.flow_bwd"].shape == (64, 80, 2)
        assert layers[f"{c}.flow_fwd_valid"].shape == (64, 80, 1)
        assert set(np.unique(layers[f"{c}.flow_bwd_valid"])) <= {0.0, 1.0}
    assert attributes["flow.diffuse_direct.source"] == "irradiance"
    assert attributes["flow.residual.source"] == "color"
    # The scene has reflection and transmission, so indirect irradiance may carry caustics.
    assert attributes["flow.diffuse_indirect.smoothness"] == "0.25"
    assert attributes["flow.diffuse_direct.smoothness"] == "0.75"
    truth = scene._signal["diffuse_direct"].forward_motion()
    assert endpoint_error(layers["diffuse_direct.flow_fwd"], truth, 8) < 0.2


def test_components_with_render_motion_are_not_flowed(tmp_path):
    layout = JobLayout(tmp_path)
    scene = SyntheticScene(48, 48, with_motion=True)
    for t in (0, 1):
        _write_render(layout, scene, t)
    _, attributes = read_exr(flow_pair(layout, 0))
    assert attributes["flowed_components"] == "diffuse_direct,diffuse_indirect,residual"


def test_flow_pair_names_a_missing_frame(tmp_path):
    layout = JobLayout(tmp_path)
    _write_render(layout, SyntheticScene(16, 16), 0)
    with pytest.raises(FileNotFoundError, match="0001.exr"):
        flow_pair(layout, 0)


def test_a_pair_whose_components_all_have_render_motion_still_gets_its_file(tmp_path):
    layout = JobLayout(tmp_path)
    scene = SyntheticScene(32, 40, components=("reflection", "emission"), diffuse=(), with_motion=True)
    for t in (0, 1):
        layers, attributes = scene.noisy(t, 256)
        write_exr(layout.render(t), layers, attributes)
    layers, attributes = read_exr(flow_pair(layout, 0))
    assert attributes["flowed_components"] == ""
    assert set(layers) == {"color.flow_fwd", "color.flow_bwd", "color.flow_fwd_valid", "color.flow_bwd_valid"}


def test_irradiance_flow_starts_from_the_render_motion_where_lighting_has_no_texture(tmp_path):
    """Lighting is smooth and mostly moves with the surface it falls on: here a broad
    glow the camera drifts across by (2, 1) px, at 4 spp. DIS finds little to match in
    it, so the flow starts from the render's primary motion and refines that (from
    DIS's start: 2.3 px off, 14% of the pixels consistent)."""
    height, width, motion = 64, 96, np.array([2.0, 1.0], np.float32)
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    layout = JobLayout(tmp_path)
    scene = SyntheticScene(height, width, components=("diffuse_direct", "residual"), diffuse=("diffuse_direct",))
    for t in (0, 1):
        layers, attributes = scene.noisy(t, 4)
        glow = 0.2 + np.exp(-((xx - 40 - motion[0] * t) ** 2 + (yy - 30 - motion[1] * t) ** 2) / (2 * 30.0 ** 2))
        variance = np.repeat((0.8 * glow[..., None]) ** 2 / 4, 3, axis=-1).astype(np.float32)
        irradiance = glow[..., None] + np.sqrt(variance) * rng.standard_normal((height, width, 3)).astype(np.float32)
        layers["diffuse_direct.irradiance"], layers["diffuse_direct.irradiance.var"] = irradiance, variance
        layers["diffuse_direct.motion"] = np.broadcast_to(motion, (height, width, 2)).copy()
        layers["diffuse_direct.motion_prev"] = np.broadcast_to(-motion, (height, width, 2)).copy()
        write_exr(layout.render(t), layers, attributes)
    layers, attributes = read_exr(flow_pair(layout, 0))
    assert attributes["flow.diffuse_direct.start"] == "render motion"
    assert attributes["flow.residual.start"] == "DIS"  # the render gives the residual no motion
    truth = np.broadcast_to(motion, (height, width, 2))
    assert endpoint_error(layers["diffuse_direct.flow_fwd"], truth, 8) < 0.2
    assert layers["diffuse_direct.flow_fwd_valid"].mean() > 0.9


def test_the_round_trip_of_flows_of_two_sizes_is_refused():
    with pytest.raises(ValueError, match=r"two flows of one shape .* \(4, 4, 2\) and \(2, 2, 2\)"):
        consistency_mask(np.zeros((4, 4, 2), np.float32), np.zeros((2, 2, 2), np.float32))
