"""Joint NL-means: the kernel against a direct transcription of the equations, its
building blocks, and the filter stage on synthetic frames with a known reference."""
from __future__ import annotations

import numpy as np
import pytest

from services.filter import NLMeansParams, WindowFrame, filter_frame, joint_nlmeans
from services.filter.kernel import TILE_WIDTHS, host_level2_bytes, widest_fitting_tile
from services.filter.nlmeans import feature_gradient_norm, filter_packed, pack_window
from services.flow import flow_pair
from services.flow.warp import warp, warp_with_variance
from services.pipeline.spec import FilterSpec, JobSpec
from services.quality.metrics import rel_mse
from services.quality.synthetic import SyntheticScene
from services.store.exr import read_exr, write_exr
from services.store.layout import JobLayout
from services.store.png import read_png

CAP = 1e4


def reference_nlmeans(window, r, f, k_c, k_f, tau, eps, names, variance_scale=NLMeansParams.feature_variance_scale,
                      variance_floor=0.0):
    """seed-notes §4 pixel by pixel, in float64, with the kernel's edge replication, the
    feature's own variance in Φ²'s normaliser (`NLMeansParams.feature_variance_scale`)
    and Δ²'s scale floored at β times the variance's local mean (`variance_floor`)."""
    centre = window[0]
    height, width, channels = centre.value.shape
    clamp = lambda v, n: min(max(v, 0), n - 1)

    def local_mean(s, p):  # over the channels and the (2f+1)² pixels around p, edges replicated
        return np.mean([window[s].variance[clamp(p[0] + ny, height), clamp(p[1] + nx, width)]
                        for ny in range(-f, f + 1) for nx in range(-f, f + 1)])

    def delta2(s, p, q):
        total = 0.0
        floor = variance_floor * (local_mean(0, p) + local_mean(s, q))
        for i in range(channels):
            u_p, u_q = centre.value[p + (i,)], window[s].value[q + (i,)]
            v_p, v_q = centre.variance[p + (i,)], window[s].variance[q + (i,)]
            d = ((u_p - u_q) ** 2 - (v_p + min(v_q, v_p))) / (eps + k_c ** 2 * max(v_p + v_q, floor))
            total += min(max(d, -CAP), CAP)
        return total

    gradients = {n: feature_gradient_norm(centre.features[n]) for n in names}
    out = np.zeros_like(centre.value, dtype=np.float64)
    for y in range(height):
        for x in range(width):
            weights, values = [], []
            for s, frame in enumerate(window):
                for dy in range(-r, r + 1):
                    for dx in range(-r, r + 1):
                        qy, qx = y + dy, x + dx
                        if not (0 <= qy < height and 0 <= qx < width) or not frame.valid[qy, qx]:
                            continue
                        patch = 0.0
                        for ny in range(-f, f + 1):
                            for nx in range(-f, f + 1):
                                p = (clamp(y + ny, height), clamp(x + nx, width))
                                q = (clamp(qy + ny, height), clamp(qx + nx, width))
                                patch += delta2(s, p, q)
                        d_c2 = patch / (channels * (2 * f + 1) ** 2)
                        w_c = np.exp(-max(0.0, d_c2))
                        phi2 = [((np.sum((centre.features[n][y, x] - frame.features[n][qy, qx]) ** 2)
                                  - (centre.feature_variances[n][y, x].sum()
                                     + min(centre.feature_variances[n][y, x].sum(),
                                           frame.feature_variances[n][qy, qx].sum())))
                                 / (k_f ** 2 * max(tau, gradients[n][y, x],
                                                   variance_scale * centre.feature_variances[n][y, x].sum())))
                                 for n in names]
                        w_f = np.exp(-max(phi2)) if phi2 else np.inf
                        weights.append(min(w_c, w_f))
                        values.append(frame.value[qy, qx])
            weights = np.array(weights)
            out[y, x] = (weights[:, None] * np.array(values)).sum(0) / weights.sum()
    return out


def random_window(rng, height, width, frames, channels=3, invalid_fraction=0.3):
    window = []
    base = rng.uniform(0.2, 1.0, (height, width, channels))
    albedo = rng.uniform(0, 1, (height, width, 3))
    for s in range(frames):
        value = base + rng.normal(0, 0.1, base.shape)
        variance = rng.uniform(0.001, 0.02, base.shape)
        valid = np.ones((height, width)) if s == 0 else (rng.uniform(size=(height, width)) > invalid_fraction)
        features = {"albedo": albedo + rng.normal(0, 0.05, albedo.shape),
                    "depth": rng.uniform(1, 1.2, (height, width, 1))}
        feature_variances = {"albedo": rng.uniform(0, 1e-3, albedo.shape), "depth": rng.uniform(0, 1e-4, (height, width, 1))}
        window.append(WindowFrame(*(np.asarray(a, np.float32) for a in (value, variance, valid)),
                                  {k: v.astype(np.float32) for k, v in features.items()},
                                  {k: v.astype(np.float32) for k, v in feature_variances.items()}))
    return window


@pytest.mark.parametrize("r,f,frames,names", [(2, 1, 3, ["albedo", "depth"]), (1, 2, 1, []), (0, 0, 2, ["depth"]),
                                              (3, 3, 2, ["albedo"])])
def test_kernel_matches_the_equations(r, f, frames, names):
    rng = np.random.default_rng(r * 10 + f)
    window = random_window(rng, 9, 11, frames)
    k_c, k_f, tau, eps = 0.45, 0.6, 0.001, 1e-10
    filtered, _ = joint_nlmeans(window, r, f, k_c, k_f, tau, eps, names)
    expected = reference_nlmeans(window, r, f, k_c, k_f, tau, eps, names)
    assert filtered.shape == (9, 11, 3)
    np.testing.assert_allclose(filtered, expected, rtol=2e-4, atol=2e-5)


def test_kernel_matches_the_equations_with_the_features_taken_as_noise_free():
    rng = np.random.default_rng(5)
    window = random_window(rng, 9, 11, 2)
    filtered, _ = joint_nlmeans(window, 2, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo", "depth"],
                                feature_variance_scale=0.0)
    expected = reference_nlmeans(window, 2, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo", "depth"], variance_scale=0.0)
    np.testing.assert_allclose(filtered, expected, rtol=2e-4, atol=2e-5)


def test_kernel_matches_the_equations_with_the_variance_floor():
    rng = np.random.default_rng(7)
    window = random_window(rng, 9, 11, 2)
    for frame in window:  # pixels far less noisy than their surroundings, where the floor binds
        frame.variance[rng.uniform(size=frame.variance.shape[:2]) < 0.3] = 1e-6
    filtered, _ = joint_nlmeans(window, 2, 2, 0.45, 0.6, 0.001, 1e-10, ["albedo"], variance_floor=0.5)
    expected = reference_nlmeans(window, 2, 2, 0.45, 0.6, 0.001, 1e-10, ["albedo"], variance_floor=0.5)
    np.testing.assert_allclose(filtered, expected, rtol=2e-4, atol=2e-5)
    unfloored = reference_nlmeans(window, 2, 2, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    assert np.abs(unfloored - expected).max() > 1e-3  # the floor changed the weights


def test_exact_zeros_beside_a_noisy_highlight_neither_match_it_nor_take_its_edge():
    """The lamp's highlight in the glass ball at 64 spp: hits of 0.25 (a mean of 1,
    variance 0.25) beside exact zeros (pooled variance 1e-7). Pairs of zeros scored
    −1/k_c², as alike as noisy pixels can be, so patches half on the zeros matched the
    highlight's edge, which came out 18% darker than its noisy mean, and the zeros took
    a quarter of its light. With the floor of Δ²'s scale (NLMeansParams.variance_floor)
    the edge loses 6% and the zeros under a tenth."""
    rng = np.random.default_rng(2)
    value = np.zeros((32, 40, 3), np.float32)
    variance = np.full((32, 40, 3), 1e-7, np.float32)
    value[:, 20:] = (rng.poisson(4, (32, 20)) * 0.25)[..., None]
    variance[:, 20:] = 0.25
    frame = WindowFrame(value, variance, np.ones((32, 40), np.float32), {}, {})
    params = NLMeansParams()
    filtered, _ = joint_nlmeans([frame], params.radius, params.patch, params.k_c, params.k_f, params.tau,
                                params.epsilon, variance_floor=params.variance_floor)
    edge, noisy_edge = filtered[:, 20:22].mean(), value[:, 20:22].mean()
    assert edge > 0.9 * noisy_edge, (edge, noisy_edge)
    assert filtered[:, :20].max() < 0.12


def test_a_feature_difference_within_its_own_noise_does_not_keep_pixels_apart():
    """Columns alternate between a path that found the light (1) and one that did not
    (0), and the albedo alternates with them by about its own noise (its variance is
    the square of the step), as it does where a pixel's paths reach different
    surfaces. The colour's variance makes every candidate match by colour. Taken as
    noise-free (the gradient of an alternation is 0, so τ normalises), the albedo keeps
    each column to its own kind and the alternation stays; judged against its noise,
    the columns are averaged."""
    height, width, step = 12, 12, 0.05
    alternation = (np.arange(width) % 2).astype(np.float32)
    value = np.broadcast_to(alternation[None, :, None], (height, width, 3)).astype(np.float32)
    albedo = (0.5 + step * (2 * alternation - 1))[None, :, None] * np.ones((height, 1, 3), np.float32)
    frame = WindowFrame(value, np.ones_like(value), np.ones((height, width), np.float32), {"albedo": albedo},
                        {"albedo": np.full_like(albedo, step * step)})
    amplitude = lambda out: float(np.ptp(out[4:-4, 4:-4, 0]))
    as_noise_free, _ = joint_nlmeans([frame], 3, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"], feature_variance_scale=0.0)
    against_noise, _ = joint_nlmeans([frame], 3, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    assert amplitude(as_noise_free) > 0.95
    assert amplitude(against_noise) < 0.3


def test_sparse_component_matches_the_equations_where_tiles_are_skipped():
    """A component that is 0 but for a blob in the top rows, and a neighbour whose
    motion is valid only there: the kernel skips the lower tile (of 32 rows) for both
    reasons and must still agree with the equations everywhere."""
    rng = np.random.default_rng(7)
    window = random_window(rng, 40, 12, 2)
    for frame in window:
        frame.value[6:] = 0.0
    window[1].valid[10:] = 0.0
    filtered, _ = joint_nlmeans(window, 2, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    expected = reference_nlmeans(window, 2, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    np.testing.assert_allclose(filtered, expected, rtol=2e-4, atol=2e-5)
    assert np.all(filtered[12:] == 0.0) and np.any(filtered[:6])


def test_a_blob_is_filtered_as_the_equations_say_and_nothing_beyond_its_reach():
    """A component that is 0 but for a blob in the middle of the tile: the kernel
    filters only the pixels within r of it, which must agree with the equations, and
    leaves the rows and columns on every side 0. Asked for the variance too, which is
    non-zero everywhere, it filters the whole tile, to the same values."""
    rng = np.random.default_rng(11)
    window = random_window(rng, 30, 36, 2)
    for frame in window:
        blob = frame.value[12:18, 14:21].copy()
        frame.value[:] = 0.0
        frame.value[12:18, 14:21] = blob
        frame.variance[:] = 0.5  # so noisy that the pixels at r from it still weigh it
    r = 2
    filtered, _ = joint_nlmeans(window, r, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    expected = reference_nlmeans(window, r, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    np.testing.assert_allclose(filtered, expected, rtol=2e-4, atol=2e-5)
    reach = np.zeros((30, 36), bool)
    reach[12 - r:18 + r, 14 - r:21 + r] = True
    assert np.all(filtered[~reach] == 0.0) and np.all(filtered[reach] > 0)
    whole_tile, variance = joint_nlmeans(window, r, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"], want_variance=True)
    np.testing.assert_allclose(whole_tile, filtered, rtol=1e-5, atol=1e-7)
    assert np.all(variance[~reach] > 0)


def test_the_tile_width_is_the_widest_whose_feature_pass_fits_in_l2():
    pad = NLMeansParams().radius + NLMeansParams().patch
    assert widest_fitting_tile(4 << 20, pad) == 640
    assert widest_fitting_tile(2 << 20, pad) == 320  # the Xeon's 2 MB
    assert widest_fitting_tile(1 << 20, pad) == 640  # the Zen 5's 1 MB: none fits, the least halo
    assert widest_fitting_tile(512 << 10, pad) == 640
    assert widest_fitting_tile(0, pad) == 640  # unknown


def test_the_level2_cache_is_read_as_linux_describes_it(tmp_path):
    for index, (level, kind, size) in enumerate([("1", "Data", "48K"), ("1", "Instruction", "32K"),
                                                 ("2", "Unified", "1024K"), ("3", "Unified", "32768K")]):
        folder = tmp_path / f"index{index}"
        folder.mkdir()
        for name, text in (("level", level), ("type", kind), ("size", size)):
            (folder / name).write_text(text + "\n")
    assert host_level2_bytes(tmp_path) == 1 << 20
    (tmp_path / "index2" / "size").write_text("a lot\n")
    assert host_level2_bytes(tmp_path) == 0
    assert host_level2_bytes(tmp_path / "missing") == 0


def test_every_tile_width_gives_the_same_pixels():
    """The tile width is chosen by the host's cache; the result must not depend on it,
    to the bit, across tile edges and with some candidates invalid."""
    rng = np.random.default_rng(5)
    window = random_window(rng, 40, 2 * max(TILE_WIDTHS) + 17, 3)
    packed = pack_window(window, 3, 0.6, 0.001, ["albedo", "depth"])
    results = [filter_packed(packed, 2, 1, 0.45, 1e-10, want_variance=True, tile_columns=columns)
               for columns in TILE_WIDTHS]
    for filtered, variance in results[1:]:
        np.testing.assert_array_equal(filtered, results[0][0])
        np.testing.assert_array_equal(variance, results[0][1])


def test_a_sparse_component_gives_the_same_pixels_at_every_tile_width():
    """Two blobs in one band of tiles, at different rows, the second in a tile of its
    own at the narrower width: where each tile's rows were narrowed by its own blobs,
    the running sums around the second started at another row at each width, and 24
    pixels differed in their last bits."""
    rng = np.random.default_rng(3)
    window = random_window(rng, 40, 2 * max(TILE_WIDTHS) + 17, 3)
    for frame in window:
        frame.value[:] = 0
        frame.value[5:8, 100:110] = 1 + rng.normal(0, 0.1, (3, 10, 3))
        frame.value[20:25, 400:410] = 1 + rng.normal(0, 0.1, (5, 10, 3))
    packed = pack_window(window, 3, 0.6, 0.001, ["albedo", "depth"])
    results = [filter_packed(packed, 2, 1, 0.45, 1e-10, tile_columns=columns)[0] for columns in TILE_WIDTHS]
    assert np.count_nonzero(results[0][20:25, 400:410]) > 0
    for filtered in results[1:]:
        np.testing.assert_array_equal(filtered, results[0])


def _frame(height=8, width=8, channels=3, variance_channels=None, features=None):
    ones = lambda *shape: np.ones(shape, np.float32)
    features = features or {}
    return WindowFrame(ones(height, width, channels), ones(height, width, variance_channels or channels) / 100,
                       ones(height, width), features, {n: np.zeros_like(f) for n, f in features.items()})


@pytest.mark.parametrize("window,names,message", [
    ([_frame(), _frame(16, 16)], [], "window frame 1: value of shape (16, 16, 3) does not fit frame t's (8, 8, 3)"),
    ([_frame(), _frame(channels=1)], [], "window frame 1: value of shape (8, 8, 1)"),
    ([_frame(variance_channels=1)], [], "window frame 0: variance of shape (8, 8, 1)"),
    ([_frame(features={"albedo": np.ones((8, 8, 2), np.float32)})], ["albedo"],
     "frame t's feature 'albedo' must be (8, 8, 1 or 3), got (8, 8, 2)"),
    ([_frame(features={"depth": np.ones((8, 8, 1), np.float32)}), _frame()], ["depth"],
     "window frame 1: feature 'depth' of shape None"),
])
def test_a_window_that_does_not_fit_frame_t_is_refused_by_name(window, names, message):
    """The packing writes every frame into buffers sized from frame t's: a frame of
    another size or channel count overran them (the heap corrupted) or left planes
    uninitialised."""
    with pytest.raises(ValueError) as error:
        joint_nlmeans(window, 1, 1, 0.45, 0.6, 0.001, 1e-10, names)
    assert message in str(error.value)


def test_a_pad_narrower_than_the_window_is_refused():
    packed = pack_window([_frame()], 2, 0.6, 0.001)
    with pytest.raises(ValueError, match="padded by 2 pixels .* radius 5 and patch 3"):
        filter_packed(packed, 5, 3, 0.45, 1e-10)


def test_a_centre_with_no_candidate_at_all_stays_as_it_is():
    """Frame t's own pixel is no candidate where its valid is 0; with no other
    candidate either, the sum of weights is 0, which gave NaN."""
    rng = np.random.default_rng(0)
    frame = WindowFrame(rng.uniform(0, 1, (8, 8, 3)).astype(np.float32), np.full((8, 8, 3), 1e-4, np.float32),
                        np.ones((8, 8), np.float32), {}, {})
    frame.valid[4, 4] = 0
    disagreeing = WindowFrame(frame.value + 50, frame.variance, np.ones((8, 8), np.float32), {}, {})
    filtered, variance = joint_nlmeans([frame, disagreeing], 1, 1, 0.45, 0.6, 0.001, 1e-10, want_variance=True)
    assert np.isfinite(filtered).all() and np.isfinite(variance).all()
    np.testing.assert_array_equal(filtered[4, 4], frame.value[4, 4])
    np.testing.assert_array_equal(variance[4, 4], frame.variance[4, 4])


def test_output_variance_is_that_of_a_weighted_mean():
    rng = np.random.default_rng(1)
    window = random_window(rng, 24, 24, 1)
    flat = WindowFrame(np.full((24, 24, 1), 0.5, np.float32), np.full((24, 24, 1), 0.04, np.float32),
                       np.ones((24, 24), np.float32), {}, {})
    _, variance = joint_nlmeans([flat], 1, 1, 0.45, 0.6, 0.001, 1e-10, want_variance=True)
    # A flat image: all 9 weights are 1 inside, so Var = 0.04 / 9 there.
    np.testing.assert_allclose(variance[5:-5, 5:-5], 0.04 / 9, rtol=1e-5)
    assert window  # the helper stays exercised


def test_warp_by_whole_and_half_pixels():
    image = np.arange(30, dtype=np.float32).reshape(5, 6, 1)
    motion = np.zeros((5, 6, 2), np.float32)
    motion[..., 0] = 1.0
    shifted, inside = warp(image, motion)
    np.testing.assert_array_equal(shifted[:, :-1, 0], image[:, 1:, 0])
    assert not inside[:, -1].any() and inside[:, :-1].all()
    motion[..., 0] = 0.5
    value, variance, _ = warp_with_variance(image, np.ones_like(image), motion)
    np.testing.assert_allclose(value[:, :-1, 0], image[:, :-1, 0] + 0.5)
    # Two independent pixels averaged with weights 1/2: variance 1/4 + 1/4.
    np.testing.assert_allclose(variance[:, :-1, 0], 0.5)


def test_a_motion_of_another_size_is_refused():
    with pytest.raises(ValueError, match=r"a motion of shape \(2, 2, 2\) cannot warp an image of shape \(4, 4, 1\)"):
        warp(np.ones((4, 4), np.float32), np.zeros((2, 2, 2), np.float32))


def test_invalid_neighbours_contribute_nothing():
    rng = np.random.default_rng(3)
    window = random_window(rng, 12, 12, 2)
    window[1].valid[:] = 0
    spatial, _ = joint_nlmeans(window[:1], 2, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    with_dead_neighbour, _ = joint_nlmeans(window, 2, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    np.testing.assert_array_equal(spatial, with_dead_neighbour)


def test_features_keep_an_edge_that_colour_alone_blurs():
    height, width = 32, 32
    rng = np.random.default_rng(4)
    # A faint edge under strong noise: the patches alone cannot tell its sides apart.
    clean = np.where(np.arange(width) < 16, 0.4, 0.6).astype(np.float32)[None, :, None].repeat(height, 0).repeat(3, 2)
    variance = np.full_like(clean, 0.05)
    noisy = clean + rng.normal(0, np.sqrt(0.05), clean.shape).astype(np.float32)
    edge_feature = {"albedo": clean.copy()}
    zero_var = {"albedo": np.zeros_like(clean)}
    frame = WindowFrame(noisy, variance, np.ones((height, width), np.float32), edge_feature, zero_var)
    joint, _ = joint_nlmeans([frame], 5, 3, 0.45, 0.6, 0.001, 1e-10, ["albedo"])
    colour_only, _ = joint_nlmeans([frame], 5, 3, 0.45, 0.6, 0.001, 1e-10, [])
    edge = slice(13, 19)
    error = lambda x: float(np.mean((x[:, edge] - clean[:, edge]) ** 2))
    assert error(joint) < 0.5 * error(colour_only)
    assert error(joint) < 0.1 * error(noisy)


def test_parameters_are_validated():
    with pytest.raises(ValueError, match="k_c"):
        NLMeansParams(k_c=0)
    with pytest.raises(ValueError, match="radius"):
        NLMeansParams(radius=-1)
    for bad in (-1.0, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="feature_variance_scale"):
            NLMeansParams(feature_variance_scale=bad)


def test_the_radius_keeps_at_least_the_three_frame_window_s_candidates():
    params = NLMeansParams()
    assert [params.radius_for(frames) for frames in (1, 2, 3)] == [10, 7, 5]  # 441, 450, 363 candidates
    assert NLMeansParams(radius=0, spatial_radius=0).radius_for(2) == 0  # never beyond the one-frame r
    assert NLMeansParams(radius=3, spatial_radius=4).radius_for(2) == 4
    assert NLMeansParams(radius=6, spatial_radius=2).radius_for(2) == 6  # nor below the three-frame r


def test_feature_layouts_the_kernel_has_no_slot_for_are_refused():
    rng = np.random.default_rng(3)
    window = random_window(rng, 6, 7, 1)
    window[0].features["uv"] = rng.uniform(0, 1, (6, 7, 2)).astype(np.float32)
    window[0].feature_variances["uv"] = np.zeros((6, 7, 2), np.float32)
    with pytest.raises(ValueError, match=r"feature 'uv' must be \(6, 7, 1 or 3\)"):
        joint_nlmeans(window, 1, 1, 0.45, 0.6, 0.001, 1e-10, ["albedo", "uv"])


def _job(tmp_path, scene: SyntheticScene, frames: int, spp: int, filter_spec: FilterSpec | None = None):
    layout = JobLayout(tmp_path)
    tmp_path.mkdir(exist_ok=True)  # the job's folder, as create_job makes it
    for t in range(frames):
        layers, attributes = scene.noisy(t, spp)
        write_exr(layout.render(t), layers, attributes)
    spec = JobSpec(frames=f"0:{frames}", spp=spp, filter=filter_spec or FilterSpec())
    if spec.filter.temporal and spec.filter.method == "nlmeans":
        for t in range(frames - 1):
            flow_pair(layout, t)
    return layout, spec


def test_filter_frame_writes_outputs_and_cuts_the_error(tmp_path):
    scene = SyntheticScene(48, 64)
    layout, spec = _job(tmp_path, scene, 3, spp=16)
    path = filter_frame(layout, spec, 1)
    assert path == layout.filtered(1)
    layers, attributes = read_exr(path)
    assert set(layers) == {"color", *scene.components}
    summed = np.sum([layers[c] for c in scene.components], axis=0)
    np.testing.assert_allclose(layers["color"], summed, rtol=1e-5, atol=1e-6)
    noisy, _ = read_exr(layout.render(1))
    reference = scene.clean(1)
    assert rel_mse(layers["color"], reference["color"]) < rel_mse(noisy["color"], reference["color"]) / 8
    for c in scene.components:
        assert rel_mse(layers[c], reference[c]) < rel_mse(noisy[c], reference[c]) / 4, c
        assert attributes[f"filter.{c}.window"] == "1,0:flow,2:flow"
        assert attributes[f"filter.{c}.radius"] == "5"
    assert attributes["filter.nonfinite_inputs"] == "0"
    assert not [k for k in attributes if k.endswith("seconds")]  # timings go to the task log
    first = path.read_bytes()
    filter_frame(layout, spec, 1)
    assert path.read_bytes() == first  # same inputs, same bytes
    assert read_png(layout.preview(1)).shape == (48, 64, 3)
    assert read_png(layout.noisy_preview(1)).shape == (48, 64, 3)


def test_ends_clamp_and_spatial_only_uses_the_wider_window(tmp_path):
    scene = SyntheticScene(24, 32)
    layout, spec = _job(tmp_path / "temporal", scene, 2, spp=8)
    _, first = read_exr(filter_frame(layout, spec, 0))
    # two frames: r = 7, 2 x 15² candidates, at least the 3 x 11² of three frames
    assert first["filter.residual.window"] == "0,1:flow" and first["filter.residual.radius"] == "7"
    layout, spec = _job(tmp_path / "spatial", scene, 2, spp=8, filter_spec=FilterSpec(temporal=False))
    _, spatial = read_exr(filter_frame(layout, spec, 1))
    assert spatial["filter.residual.window"] == "1" and spatial["filter.residual.radius"] == "10"
    assert not layout.flow(0).exists()


def test_render_motion_is_used_for_specular_components(tmp_path):
    scene = SyntheticScene(24, 32, with_motion=True)
    layout, spec = _job(tmp_path, scene, 3, spp=8)
    _, attributes = read_exr(filter_frame(layout, spec, 1))
    assert attributes["filter.reflection.window"] == "1,0:render,2:render"
    assert attributes["filter.diffuse_direct.window"] == "1,0:flow,2:flow"


def test_method_none_copies_the_input(tmp_path):
    scene = SyntheticScene(16, 16)
    layout, spec = _job(tmp_path, scene, 2, spp=4, filter_spec=FilterSpec(method="none"))
    layers, attributes = read_exr(filter_frame(layout, spec, 1))
    noisy, _ = read_exr(layout.render(1))
    np.testing.assert_array_equal(layers["color"], noisy["color"])
    np.testing.assert_array_equal(layers["reflection"], noisy["reflection"])
    assert attributes["filter.method"] == "none"
    assert layout.preview(1).exists() and layout.noisy_preview(1).exists()


def test_albedo_texture_is_multiplied_back_untouched(tmp_path):
    """Noise-free irradiance: the filtered diffuse component is albedo × irradiance
    exactly as rendered, however textured the albedo."""
    scene = SyntheticScene(20, 20, components=("diffuse_direct", "residual"), diffuse=("diffuse_direct",))
    layout, spec = _job(tmp_path, scene, 1, spp=1)
    layers, attributes = read_exr(layout.render(0))
    layers["diffuse_direct.irradiance"] = np.full_like(layers["diffuse_direct.irradiance"], 0.7)
    layers["diffuse_direct.irradiance.var"] = np.zeros_like(layers["diffuse_direct.irradiance.var"])
    layers["diffuse_direct"] = layers["diffuse_direct.albedo"] * 0.7
    write_exr(layout.render(0), layers, attributes)
    filtered, _ = read_exr(filter_frame(layout, spec, 0))
    np.testing.assert_allclose(filtered["diffuse_direct"], layers["diffuse_direct.albedo"] * 0.7, rtol=1e-5)


def test_a_primary_albedo_of_more_samples_is_what_the_irradiance_is_multiplied_back_by(tmp_path):
    """Noise-free irradiance over a checkerboard whose edges the render's one sample a
    pixel aliased: the frame's `primary_albedo`, from more samples, is what comes back,
    not the render's own aliased albedo."""
    scene = SyntheticScene(20, 20, components=("diffuse_direct", "residual"), diffuse=("diffuse_direct",))
    layout, spec = _job(tmp_path, scene, 1, spp=1)
    layers, attributes = read_exr(layout.render(0))
    rng = np.random.default_rng(1)
    squares = (np.add.outer(np.arange(20) // 5, np.arange(20) // 5) % 2).astype(np.float32)[..., None]
    coverage = np.clip(squares + rng.uniform(-0.5, 0.5, squares.shape), 0, 1)  # a sample per pixel
    aliased = np.repeat(np.where(rng.uniform(size=squares.shape) < coverage, 0.8, 0.15), 3, -1).astype(np.float32)
    antialiased = np.repeat(0.15 + 0.65 * coverage, 3, -1).astype(np.float32)
    layers["diffuse_direct.albedo"] = aliased
    layers["diffuse_direct.irradiance"] = np.full_like(aliased, 0.7)
    layers["diffuse_direct.irradiance.var"] = np.zeros_like(aliased)
    layers["diffuse_direct"] = aliased * 0.7
    layers["primary_albedo"] = antialiased
    write_exr(layout.render(0), layers, attributes)
    filtered, _ = read_exr(filter_frame(layout, spec, 0))
    np.testing.assert_allclose(filtered["diffuse_direct"], antialiased * 0.7, rtol=1e-5)


def test_where_the_albedo_is_0_the_filtered_diffuse_component_is_0(tmp_path):
    """A line of pixels whose paths all began on glass (albedo 0, component 0) amid
    lit floor: the filter lends it the floor's irradiance, and multiplied by 0 none of
    it shows. Where the pass found no albedo but the render's own sample did (a
    diffuse edge its rays missed), the render's own is what comes back."""
    scene = SyntheticScene(20, 20, components=("diffuse_direct", "residual"), diffuse=("diffuse_direct",))
    layout, spec = _job(tmp_path, scene, 1, spp=1)
    layers, attributes = read_exr(layout.render(0))
    albedo = np.full((20, 20, 3), 0.5, np.float32)
    albedo[:, 9] = 0.0
    primary = albedo.copy()
    primary[3, 4] = 0.0
    irradiance = np.where(albedo > 0, np.float32(0.7), np.float32(0.0))
    layers["diffuse_direct.albedo"] = albedo
    layers["diffuse_direct.irradiance"] = irradiance
    layers["diffuse_direct.irradiance.var"] = np.full_like(albedo, 0.01)
    layers["diffuse_direct"] = albedo * irradiance
    layers["primary_albedo"] = primary
    write_exr(layout.render(0), layers, attributes)
    filtered = read_exr(filter_frame(layout, spec, 0))[0]["diffuse_direct"]
    assert np.all(filtered[:, 9] == 0)
    assert filtered[3, 4].min() > 0.3  # 0.5 × 0.7, not 0


def test_missing_inputs_are_named(tmp_path):
    scene = SyntheticScene(16, 16)
    layout, spec = _job(tmp_path, scene, 2, spp=4)
    layout.flow(0).unlink()
    with pytest.raises(FileNotFoundError, match="flow/0000.exr"):
        filter_frame(layout, spec, 1)
    with pytest.raises(ValueError, match="outside"):
        filter_frame(layout, spec, 5)


def test_same_inputs_give_the_same_pixels(tmp_path):
    scene = SyntheticScene(40, 56)
    layout, spec = _job(tmp_path, scene, 3, spp=4)
    first_flow, _ = read_exr(layout.flow(0))
    first, _ = read_exr(filter_frame(layout, spec, 1))
    flow_pair(layout, 0)
    again_flow, _ = read_exr(layout.flow(0))
    again, _ = read_exr(filter_frame(layout, spec, 1))
    for name in first:
        np.testing.assert_array_equal(first[name], again[name])
    for name in first_flow:
        np.testing.assert_array_equal(first_flow[name], again_flow[name])


def test_a_centre_whose_paths_missed_the_component_takes_its_neighbours_light(tmp_path):
    """The lamp seen through glass (the residual) at 2 spp: inside its image a few
    pixels' paths both went elsewhere (the wall behind), so their residual is 0 and
    their features are the wall's. Compared by features they matched the wall around
    the lamp and stayed dark, a hole that moves every frame; such holes are weighed
    by colour alone, and take the lamp's light."""
    scene = SyntheticScene(32, 32, components=("diffuse_direct", "residual"), diffuse=("diffuse_direct",))
    layout, spec = _job(tmp_path, scene, 1, spp=2, filter_spec=FilterSpec(temporal=False))
    layers, attributes = read_exr(layout.render(0))
    y, x = np.mgrid[:32, :32]
    lamp = (y - 16) ** 2 + (x - 16) ** 2 < 8 ** 2
    holes = lamp & ((y * 7 + x * 3) % 11 == 0)
    lit = lamp & ~holes
    wall, glass = np.float32(0.6), np.float32(0.05)
    layers["residual"] = np.where(lit[..., None], np.float32(10.0), np.float32(0.0)) * np.ones(3, np.float32)
    # the variance of a mean of 2 paths that hit the lamp or not: of the order of its square
    layers["residual.var"] = np.where(lit[..., None], np.float32(50.0), np.float32(0.0)) * np.ones(3, np.float32)
    for name in ("albedo", "normal"):
        layers[name] = np.where(lit[..., None], glass, wall) * np.ones(3, np.float32)
        layers[f"{name}.var"] = np.zeros_like(layers[name])
    layers["color"] = layers["diffuse_direct"] + layers["residual"]
    write_exr(layout.render(0), layers, attributes)
    filtered, _ = read_exr(filter_frame(layout, spec, 0))
    inner = holes & ((y - 16) ** 2 + (x - 16) ** 2 < 5 ** 2)  # whose patches lie inside the lamp's image
    assert inner.sum() >= 5
    # by features the inner holes came out as low as 2.2, all holes 3.5 on average
    assert filtered["residual"][inner].min() > 6.0
    assert filtered["residual"][holes].mean() > 4.5
    assert np.all(filtered["residual"][(y - 16) ** 2 + (x - 16) ** 2 > 11 ** 2] < 0.5)


def test_components_filtered_two_at_a_time_give_the_bytes_filtered_in_turn(tmp_path, monkeypatch):
    import numba

    from services.filter import stage

    scene = SyntheticScene(40, 56)
    layout, spec = _job(tmp_path, scene, 3, spp=4)
    inputs = stage.read_filter_inputs(layout, spec, 1)
    together, attributes, _ = stage.filter_inputs(inputs, spec)
    assert numba.threading_layer() in ("tbb", "omp"), "make setup installs libtbb12: components ran in turn"
    monkeypatch.setattr(stage, "CONCURRENT_COMPONENTS", 1)
    in_turn, attributes_in_turn, _ = stage.filter_inputs(inputs, spec)
    assert attributes == attributes_in_turn and list(together) == list(in_turn)
    for name in together:
        np.testing.assert_array_equal(together[name], in_turn[name])
