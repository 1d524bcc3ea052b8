"""filter(t): each component filtered on its own by spatio-temporal joint NL-means,
then summed (DESIGN.md, "Stages and their data"; seed-notes §1, §4).

Diffuse components are filtered on their irradiance (smooth lighting, where the
patch distance can average a lot) and multiplied by the albedo of frame t
afterwards (its `primary_albedo` where the render holds one), so texture detail is
never blurred. The emitters seen directly are the mean of the render's samples and
its primary pass's, not filtered (where nothing can be seen through). Writes
`filtered/TTTT.exr` (`color` and each filtered component under its own name),
`preview/TTTT.png` and the noisy input's `preview/TTTT-noisy.png`. Statistics
(non-finite inputs replaced, the window) go into the EXR attributes under `filter.`;
the timings go to the task log only, so that the same inputs give the same bytes.
"""
from __future__ import annotations

import logging
import queue
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.flow.inputs import RESIDUAL, RenderFrame
from services.filter.features import FEATURE_NAMES, available_features, depth_scale, prefiltered_features
from services.filter.nlmeans import NLMeansParams, feature_gradient_norm, filter_packed
from services.filter.variance import CENTRE_FIREFLY_SIGMAS, brightness_of, pooled_variance, without_fireflies
from services.filter.window import Neighbour, PreparedFrame, WindowPacker, motion_to_neighbour
from services.pipeline.spec import JobSpec
from services.store.exr import is_variance_layer, read_exr, sanitize, write_exr
from services.store.layout import JobLayout
from services.store.png import write_png

log = logging.getLogger(__name__)


# Magnitudes past this are clamped to it, and counted: the kernel's weighted sums add
# up to 450 candidates in float32 (two frames of r = 7, NLMeansParams.radius_for), and
# a block of 3e38 (finite, but near the largest float32) summed to inf, which the file
# then held as black.
VALUE_LIMIT = np.float32(1e30)
# A variance is a square: a firefly of 1e16 at 4 spp has one of 2.5e31, which clamped
# at VALUE_LIMIT made it look exact enough to keep (it came out 3.5e15, and one of 1e18
# as it was). This still keeps the weighted sums of 450 variances finite.
VARIANCE_LIMIT = np.float32(1e35)
# A feature's noise floor and its gradient are squares of its differences, which must
# stay finite in float32: a normal of -Inf, replaced by -VALUE_LIMIT, squared to inf.
# Every sound feature is within ±1 (depth is divided by the frame's largest).
FEATURE_LIMIT = np.float32(1e15)


def _limit_of(name: str) -> np.float32:
    if is_variance_layer(name):
        return VARIANCE_LIMIT
    return FEATURE_LIMIT if name in FEATURE_NAMES else VALUE_LIMIT


def _sanitized(layers: dict[str, np.ndarray], counts: Counter) -> dict[str, np.ndarray]:
    """NaN/Inf replaced in every layer (counted as `nonfinite`; `exr.sanitize`: a
    value's ±Inf and a variance's NaN/Inf become the limit) and magnitudes clamped to
    VALUE_LIMIT, features to FEATURE_LIMIT, variances to VARIANCE_LIMIT (`clamped`):
    one bad sample must not spread through the filter's window, nor stay as it is for
    want of a variance."""
    clean = {}
    for name, array in layers.items():
        limit = _limit_of(name)
        array, replaced = sanitize(np.asarray(array, np.float32), variance=is_variance_layer(name),
                                   largest=float(limit))
        counts["nonfinite"] += replaced
        if array.size and (array.max() > limit or array.min() < -limit):
            counts["clamped"] += int(np.count_nonzero(np.abs(array) > limit))
            array = np.clip(array, -limit, limit)
        clean[name] = array
    return clean


def _read_render(path: Path, counts: Counter) -> RenderFrame:
    if not path.exists():
        raise FileNotFoundError(f"filter input {path} does not exist (its render stage has not run)")
    layers, attributes = read_exr(path)
    return RenderFrame.from_layers(_sanitized(layers, counts), attributes, path)


def _read_flow(path: Path, counts: Counter, shape: tuple[int, int]) -> dict[str, np.ndarray]:
    """The flow file's layers, refused unless of the renders' size `shape` (the warps
    read them at every pixel of frame t)."""
    if not path.exists():
        raise FileNotFoundError(f"filter input {path} does not exist (its flow stage has not run)")
    layers, _ = read_exr(path)
    for name, layer in layers.items():
        if layer.shape[:2] != shape:
            raise ValueError(f"{path} does not match the renders: layer {name} is {layer.shape[:2]}, "
                             f"the renders {shape}")
    return _sanitized(layers, counts)


def window_frames(spec: JobSpec, t: int) -> list[int]:
    """Frame t, then the neighbours that exist in the job (clamped at its ends)."""
    if not (spec.filter.method == "nlmeans" and spec.filter.temporal):
        return [t]
    return [t] + [s for s in (t - 1, t + 1) if s in spec.frame_range]


# At 1 spp the residual's centres this near a hole go by colour alone (filter_component).
RESIDUAL_HOLE_REACH = 2


def within(mask: np.ndarray, reach: int) -> np.ndarray:
    """The pixels within `reach` pixels of one set in `mask` (H, W) (a square around each)."""
    side = 2 * reach + 1
    return cv2.dilate(mask.astype(np.uint8), np.ones((side, side), np.uint8)).astype(bool)


def keeps_exact_features(component: str, render: RenderFrame) -> bool:
    """Whether the component's features are prepared without the spread of their noise
    floor (`features.py` says why and what it measured): the emitter seen directly,
    and at 1 spp the residual, where the lamp is seen through the balls."""
    return component in render.emission_components or (component == RESIDUAL and render.spp == 1)


def prepared_frames(renders: dict[int, RenderFrame], t: int, feature_names: list[str], params: NLMeansParams,
                    spread: bool) -> dict[int, PreparedFrame]:
    """Every frame of the window with its features prefiltered, and frame t's
    gradients; the depth of every frame on frame t's scale."""
    scale = depth_scale(renders[t].layers)
    frames = {}
    for s, render in renders.items():
        features, variances = prefiltered_features(render.layers, feature_names, params, scale, render.spp, spread)
        gradients = {n: feature_gradient_norm(features[n]) for n in feature_names} if s == t else {}
        frames[s] = PreparedFrame(s, render, features, variances, gradients)
    return frames


def filter_component(component: str, frames: dict[int, PreparedFrame], t: int,
                     flows: dict[str, dict[str, np.ndarray] | None], packer: WindowPacker,
                     params: NLMeansParams) -> tuple[np.ndarray, list[str], int]:
    """One component of frame t, filtered; returns (component, window description, r).

    Candidates are judged by their pooled variance, a centre by its own where that is
    larger (`variance.py`: fireflies are rejected as candidates and replaced as
    centres). The kernel reads both roles of frame t from one frame of the window, so
    frame t comes twice (`WindowPacker`): as window[0], the centres, with valid 0 so
    that none of its pixels is a candidate, and again as the candidates of frame t."""
    centre = frames[t]
    with_pass = centre.render.emission_with_primary_pass(component)
    if with_pass is not None:
        # The emitter seen directly is exact but for which part of a pixel it covers,
        # and the primary pass has 16 samples of that where the render has a few, as
        # many again from 16 spp on: the mean of all of them is a better estimate than
        # any weighing of the render's own (docs/MEASUREMENTS.md: at 1 spp the
        # flicker of studio 0.147 -> 0.097, of cornell-glass 0.245 -> 0.074; at 8 spp
        # of cornell-glass, 0.0464 with NL-means, 0.0527 with the pass alone, 0.0415
        # with both; at 16-256 spp, 320x240 and 160x120, NL-means took 0.7-1.8x off
        # the lamp's edge, the mean 1.2-3.1x).
        return with_pass.astype(np.float32), [f"{t}:primary pass"], 0
    value, variance = centre.render.filtered_signal(component)
    described = [f"{t}"]
    motions = []
    for direction, s in (("prev", t - 1), ("next", t + 1)):
        if s not in frames:
            continue
        motion = motion_to_neighbour(component, centre.render, direction, flows[direction])
        if motion is not None and not np.any(motion.valid > 0):
            # no pixel of it may contribute: the frame is no neighbour, and the window
            # widens as for the frames left (NLMeansParams.radius_for: r = 7 beside the
            # other neighbour, 10 for frame t alone; not 5 over fewer frames)
            described.append(f"{s}:no valid motion")
        else:
            described.append(f"{s}:no motion" if motion is None else f"{s}:{motion.source}")
            if motion is not None:
                motions.append((frames[s], motion))
    radius = params.radius_for(1 + len(motions))
    signals = [frame.render.filtered_signal(component) for frame, _ in motions]
    # Checked before any of the window is made: the warp of zeros is zero, and so is
    # the weighted mean of a window of zeros, exactly.
    if not (np.any(value) or any(np.any(v) for v, _ in signals)):
        filtered = np.zeros_like(value)
    else:
        brightness = brightness_of(value)
        pooled = pooled_variance(value, variance, brightness=brightness, from_spread=centre.render.variance_is_spread)
        neighbours = []
        for (frame, motion), (neighbour_value, neighbour_variance) in zip(motions, signals):
            neighbour_brightness = brightness_of(neighbour_value)
            neighbour_pooled = pooled_variance(neighbour_value, neighbour_variance, brightness=neighbour_brightness,
                                               from_spread=frame.render.variance_is_spread)
            neighbours.append(Neighbour(without_fireflies(neighbour_value, neighbour_pooled,
                                                          brightness=neighbour_brightness),
                                        neighbour_pooled, frame, motion))
        # A pixel's features are the mean over all of its paths. Where the component
        # is a scatter of samples among zeros, or a firefly, from 2 spp on, the few
        # paths that gave it a sample are a minority whose features differ from the
        # rest (the lamp reflected by the glass ball, against what the ball refracts):
        # compared, the features told hit pixels from the others and kept each hit as
        # it was (a 4-spp firefly of 8.2 in red where the truth is 0.2 came out as it
        # was; by colour alone its own variance lets it take its neighbours' mean:
        # 0.12). At 1 spp the one path is the component's own, and its features keep
        # their weight, but for a hole, at every spp: a pixel far darker than its
        # neighbours, whose paths missed what lights them and whose features are of
        # where they went instead (at the edge of the lamp's highlight in the metal
        # ball, the ceiling beside the lamp). Compared, they matched that surface and
        # kept the hole dark, a new hole every frame: by colour alone, at 640x360 the
        # flicker fell 6% at 2 spp and the relMSE 4% at 1 (docs/MEASUREMENTS.md).
        #
        # At 1 spp the residual's centres near a hole go by colour alone as well: where
        # the lamp is seen through the balls, each pixel's one path hit it or missed,
        # and a hit's features, the lamp's, keep it to the other hits, so each came out
        # as its own kind (13 where the truth is 4-10), a new pattern every frame. By
        # colour, with the pooled variance of that mix, hits and misses average.
        # Cornell-glass, `bench tradeoff`, relMSE and flicker at 1 spp: five frames at
        # 640x360 0.00556 -> 0.00545, 0.0720 -> 0.0443 (OIDN 0.0563 with albedo/normal);
        # 320x240 0.01114 -> 0.01121, 0.258 -> 0.243; 160x120 0.0256 -> 0.0263, 0.629 ->
        # 0.366. Within one pixel, the flicker at 320x240 rose to 0.313. At 2 and 4 spp,
        # where the pattern is a scatter and its features are spread, it rose 18-117%
        # (but for 4 spp at 640x360, 12% down).
        by_colour_alone = brightness.holes
        if centre.render.spp > 1:
            by_colour_alone = (by_colour_alone | brightness.scattered
                               | brightness.fireflies(pooled, CENTRE_FIREFLY_SIGMAS))
        elif component == RESIDUAL:
            by_colour_alone = within(by_colour_alone, RESIDUAL_HOLE_REACH)
        window = packer.pack(centre, value, variance, pooled, neighbours, radius + params.patch,
                             without_features=by_colour_alone)
        filtered, _ = filter_packed(window, radius, params.patch, params.k_c, params.epsilon,
                                    variance_floor=params.variance_floor)
    if centre.render.is_diffuse(component):
        filtered = filtered * centre.render.albedo_to_multiply(component)
    return filtered.astype(np.float32), described, radius


@dataclass
class FilterInputs:
    """What filter(t) reads: the renders of its window and the flows between them."""

    t: int
    renders: dict[int, RenderFrame]
    flows: dict[str, dict[str, np.ndarray] | None]  # 'prev': flow(t-1), 'next': flow(t)
    nonfinite: int  # NaN/Inf replaced while reading
    clamped: int  # magnitudes over their layer's limit (VALUE_, FEATURE_, VARIANCE_LIMIT) clamped to it
    read_seconds: float


def read_filter_inputs(layout: JobLayout, spec: JobSpec, t: int) -> FilterInputs:
    if t not in spec.frame_range:
        raise ValueError(f"frame {t} is outside the job's frames {spec.frame_range.start}:{spec.frame_range.stop}")
    started = time.perf_counter()
    renders, counts = {}, Counter()
    for s in window_frames(spec, t):
        renders[s] = _read_render(layout.render(s), counts)
    centre = renders[t]
    for frame in renders.values():
        if frame.shape != centre.shape or frame.components != centre.components:
            raise ValueError(f"{frame.path} does not match {centre.path}: size {frame.shape} vs {centre.shape}, "
                             f"components {frame.components} vs {centre.components}")
    flows: dict[str, dict[str, np.ndarray] | None] = {"prev": None, "next": None}
    for direction, s, flow_t in (("prev", t - 1, t - 1), ("next", t + 1, t)):
        if s in renders:
            flows[direction] = _read_flow(layout.flow(flow_t), counts, centre.shape)
    return FilterInputs(t, renders, flows, counts["nonfinite"], counts["clamped"], time.perf_counter() - started)


# How many components are filtered at once, where numba's threading layer allows it.
CONCURRENT_COMPONENTS = 2


def _concurrent_components() -> int:
    """CONCURRENT_COMPONENTS where numba's parallel kernels may be launched from two
    threads at once (its TBB or OpenMP threading layer), else 1: its own workqueue
    layer aborts the process on a concurrent launch. Asked after a parallel kernel has
    run (the features' prefilter), when the layer is chosen."""
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:  # no parallel kernel has run in this process yet
        return 1
    return CONCURRENT_COMPONENTS if layer in ("tbb", "omp") else 1


def filter_inputs(inputs: FilterInputs, spec: JobSpec, params: NLMeansParams = NLMeansParams()
                  ) -> tuple[dict[str, np.ndarray], dict[str, str], dict[str, float]]:
    """The filtered frame: (`color` and each component, attributes, seconds by part:
    `read`, `prefilter`, each component, `filter` in all)."""
    started = time.perf_counter()
    seconds = {"read": inputs.read_seconds}
    t, renders, centre = inputs.t, inputs.renders, inputs.renders[inputs.t]
    attributes = {"frame": str(t), "spp": centre.attributes.get("spp", ""),
                  "components": ",".join(centre.components),
                  "filter.method": spec.filter.method, "filter.temporal": str(spec.filter.temporal).lower()}
    layers: dict[str, np.ndarray] = {}
    if spec.filter.method == "none":
        for c in centre.components:
            layers[c] = centre.layers[c]
        layers["color"] = centre.layers["color"]
    else:
        feature_names = available_features(centre.layers)
        # The second set only where a component that keeps its features exact has
        # anything to filter in the window (a component of zeros needs no features).
        exact = [c for c in centre.components if keeps_exact_features(c, centre)
                 and centre.emission_with_primary_pass(c) is None
                 and any(np.any(render.filtered_signal(c)[0]) for render in renders.values())]
        frame_sets = {spread: prepared_frames(renders, t, feature_names, params, spread)
                      for spread in ([True, False] if exact else [True])}
        seconds["prefilter"] = time.perf_counter() - started
        attributes["filter.features"] = ",".join(feature_names)
        # Components are filtered two at a time, each with its own window buffers: the
        # work around a kernel (pooled variances, warps, packing) is partly serial, and
        # the other component's kernel takes the core it leaves idle (a 1280x720
        # cornell-glass frame 4.2-4.4 s against 4.8-5.0 s in turn on 2 cores of a Zen 2
        # EPYC, the same bytes). Their seconds then overlap.
        workers = min(_concurrent_components(), len(centre.components))
        packers: queue.SimpleQueue[WindowPacker] = queue.SimpleQueue()
        for _ in range(workers):
            packers.put(WindowPacker(len(renders) - 1, feature_names, params.k_f, params.tau,
                                     params.feature_variance_scale))

        def filter_one(component: str):
            packer, component_started = packers.get(), time.perf_counter()
            frames = frame_sets[component not in exact]
            try:
                return (*filter_component(component, frames, t, inputs.flows, packer, params),
                        time.perf_counter() - component_started)
            finally:
                packers.put(packer)

        with ThreadPoolExecutor(workers, thread_name_prefix="filter") as pool:
            filtered = list(pool.map(filter_one, centre.components))
        total = np.zeros(centre.shape + (3,), np.float64)
        for c, (layer, described, radius, component_seconds) in zip(centre.components, filtered):
            layers[c] = layer
            total += layer  # in the components' order, whichever finished first
            attributes[f"filter.{c}.window"] = ",".join(described)
            attributes[f"filter.{c}.radius"] = str(radius)
            seconds[c] = component_seconds
        layers["color"] = total.astype(np.float32)
    attributes["filter.nonfinite_inputs"] = str(inputs.nonfinite)
    attributes["filter.clamped_inputs"] = str(inputs.clamped)
    seconds["filter"] = time.perf_counter() - started
    return layers, attributes, seconds


def write_filtered(layout: JobLayout, inputs: FilterInputs, layers: dict[str, np.ndarray],
                   attributes: dict[str, str]) -> Path:
    """`filtered/TTTT.exr` (`color` first, then the components) and both previews of
    frame `inputs.t`; returns the EXR's path."""
    t = inputs.t
    out = layout.filtered(t)
    write_exr(out, {"color": layers["color"], **{n: a for n, a in layers.items() if n != "color"}}, attributes)
    write_png(layout.preview(t), layers["color"])
    write_png(layout.noisy_preview(t), inputs.renders[t].layers["color"])
    return out


def filter_frame(layout: JobLayout, spec: JobSpec, t: int, params: NLMeansParams = NLMeansParams()) -> Path:
    """Filter frame t of the job; returns the path of `filtered/TTTT.exr`."""
    inputs = read_filter_inputs(layout, spec, t)
    layers, attributes, seconds = filter_inputs(inputs, spec, params)
    log.info("filter %d: %s", t, ", ".join(f"{part} {s:.4f} s" for part, s in seconds.items()))
    return write_filtered(layout, inputs, layers, attributes)
