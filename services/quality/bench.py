"""`pathfarm bench flow` and `pathfarm bench filter`: speed and accuracy of the two
stages on synthetic frames whose truth is known (services/quality/synthetic.py).

Wall time on a shared machine moves with everyone else's load, so each timing is
the best of several warm repeats, the process CPU time is reported beside it, and
the load average at the start is recorded.
"""
from __future__ import annotations

import math
import os
import statistics
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from services.filter.nlmeans import NLMeansParams
from services.filter.stage import CONCURRENT_COMPONENTS, filter_frame, filter_inputs, read_filter_inputs
from services.flow.estimate import FlowParams, consistency_mask, estimate_flow, flow_between, log_grey
from services.flow.stage import flow_pair
from services.pipeline.spec import FilterSpec, JobSpec
from services.quality.metrics import rel_mse
from services.quality.peers import oidn_denoise
from services.quality.synthetic import MovingTexture, SyntheticScene, endpoint_error
from services.quality.tables import BenchmarkOutput, scene_folder, write_benchmark
from services.store.exr import read_exr, write_exr
from services.store.layout import JobLayout

FLOW_TARGET_MS = 25.0
FLOW_TARGET_EPE = 0.1
FILTER_TARGET_S = 5.0
# Issue 4's "under 5 s ... (Intel Open Image Denoise takes about 1 s for one 1280x720
# image here)": the same target on a faster or slower host, as a multiple of OIDN's
# time on the same frame in the same run. Both verdicts are printed.
FILTER_TARGET_OIDN_RATIO = 5.0


def timed(fn: Callable[[], object], repeats: int) -> tuple[dict, object]:
    """Best and median wall seconds and the CPU seconds of the best run, after one
    warm-up call (JIT, caches)."""
    result = fn()
    walls, cpus = [], []
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        result = fn()
        walls.append(time.perf_counter() - wall)
        cpus.append(time.process_time() - cpu)
    best = int(np.argmin(walls))
    return {"best_s": walls[best], "median_s": statistics.median(walls), "cpu_s": cpus[best]}, result


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# The synthetic pairs' endpoint error leaves out this many pixels at each side, where
# the texture moves in from outside the image and no flow can know it.
EPE_BORDER = 16


def run_flow_benchmark(out: Path, size: int = 512, repeats: int = 15, scene: str | None = None,
                       scene_size: tuple[int, int] = (640, 360), scene_spp: int = 16,
                       progress: Callable[[str], None] = lambda step: None) -> BenchmarkOutput:
    """The synthetic pairs (known motion: endpoint error); with `scene`, also the flow
    stage on frames 0-1 of that scene rendered at `scene_size`, whose motion nobody
    knows: there each flowed component's warp error says how well it is followed.
    `progress` is told each step done."""
    if size <= 2 * EPE_BORDER:
        raise ValueError(f"a synthetic pair of {size}x{size} leaves nothing inside the {EPE_BORDER}-pixel border that "
                         f"the endpoint error leaves out; use a size of at least {2 * EPE_BORDER + 1}")
    params = FlowParams()
    rng = np.random.default_rng(0)
    cases = {
        "shift (0.37, -0.61) + rotation 0.6°": MovingTexture(size, size),
        "translation (3.2, -1.7)": MovingTexture(size, size, shift=(3.2, -1.7), rotation_deg=0.0),
    }
    rows, load = [], _load()
    for name, texture in cases.items():
        frames = (texture.frame(0), texture.frame(1))
        timing, result = timed(lambda: flow_between(*frames, params=params), repeats)
        progress(f"timed {name}")
        rows.append({"pair": name, "ms_per_pair": 1e3 * timing["best_s"], "median_ms": 1e3 * timing["median_s"],
                     "cpu_ms": 1e3 * timing["cpu_s"],
                     "epe_fwd_px": endpoint_error(result.forward, texture.forward_motion(), EPE_BORDER),
                     "epe_bwd_px": endpoint_error(result.backward, texture.backward_motion(), EPE_BORDER),
                     "valid_fraction": float(result.forward_valid.mean())})
    # The same first pair with 5% relative noise and its variance, as at moderate spp.
    texture = cases[next(iter(cases))]
    clean = (texture.frame(0), texture.frame(1))
    variance = [(0.05 * f) ** 2 for f in clean]
    noisy = [f + np.sqrt(v) * rng.standard_normal(f.shape).astype(np.float32) for f, v in zip(clean, variance)]
    timing, result = timed(lambda: flow_between(*noisy, *variance, params=params), repeats)
    rows.append({"pair": "first pair, 5% noise", "ms_per_pair": 1e3 * timing["best_s"],
                 "median_ms": 1e3 * timing["median_s"], "cpu_ms": 1e3 * timing["cpu_s"],
                 "epe_fwd_px": endpoint_error(result.forward, texture.forward_motion(), EPE_BORDER),
                 "epe_bwd_px": endpoint_error(result.backward, texture.backward_motion(), EPE_BORDER),
                 "valid_fraction": float(result.forward_valid.mean())})
    # DIS stopping at 1/4 resolution: faster, but blind to small moving objects
    # (FlowParams.dis_finest_scale); measured so the trade is visible.
    coarse = replace(params, dis_finest_scale=2)
    texture = cases[next(iter(cases))]
    frames = (texture.frame(0), texture.frame(1))
    timing, result = timed(lambda: flow_between(*frames, params=coarse), repeats)
    rows.append({"pair": "first pair, DIS finest scale 2", "ms_per_pair": 1e3 * timing["best_s"],
                 "median_ms": 1e3 * timing["median_s"], "cpu_ms": 1e3 * timing["cpu_s"],
                 "epe_fwd_px": endpoint_error(result.forward, texture.forward_motion(), EPE_BORDER),
                 "epe_bwd_px": endpoint_error(result.backward, texture.backward_motion(), EPE_BORDER),
                 "valid_fraction": float(result.forward_valid.mean())})
    # Where a pair's time goes, each part timed alone on the first pair: the grey
    # conversion, one direction's solve (DIS + refinement; the pair runs the two on
    # two threads), both occlusion masks.
    texture = cases[next(iter(cases))]
    frames = (texture.frame(0), texture.frame(1))
    grey_timing, (grey_t, grey_t1, _) = timed(lambda: log_grey(*frames), repeats)
    solve_timing, forward = timed(lambda: estimate_flow(grey_t, grey_t1, params), repeats)
    backward = estimate_flow(grey_t1, grey_t, params)
    mask_timing, _ = timed(lambda: (consistency_mask(forward, backward), consistency_mask(backward, forward)), repeats)
    breakdown = {part: {"ms": 1e3 * timing["best_s"], "cpu_ms": 1e3 * timing["cpu_s"]}
                 for part, timing in (("grey", grey_timing), ("one_direction", solve_timing), ("masks", mask_timing))}
    load_end = _load()
    first = rows[0]
    met = {"time": first["ms_per_pair"] < FLOW_TARGET_MS,
           "epe": max(first["epe_fwd_px"], first["epe_bwd_px"]) < FLOW_TARGET_EPE}
    notes = (f"{size}x{size}, a pair = forward + backward flow + both occlusion masks + the grey conversion; "
             f"best of {repeats} warm runs (median and CPU beside it); {os.cpu_count()} cores, OpenCV threads "
             f"{cv2.getNumThreads()}; load average {load} at start, {load_end} at the end.\n"
             f"Targets: < {FLOW_TARGET_MS:g} ms per pair ({'met' if met['time'] else 'NOT met'}), "
             f"EPE < {FLOW_TARGET_EPE:g} px ({'met' if met['epe'] else 'NOT met'}) on the first pair. The default "
             f"stops DIS at 1/2 resolution (dis_finest_scale=1): at 1/4 (last row) it is faster but a 30x36 px "
             f"square moving 6 px came out 0.6 px slow instead of 0.07 px.\n"
             f"Parts of the first pair, each alone (ms, CPU ms): "
             + ", ".join(f"{part.replace('_', ' ')} {t['ms']:.2f} ({t['cpu_ms']:.2f})" for part, t in breakdown.items())
             + ".")
    result_json = {"size": size, "repeats": repeats, "load_average": load, "load_average_end": load_end,
                   "opencv_threads": cv2.getNumThreads(), "params": asdict(params), "breakdown": breakdown,
                   "targets": {"ms_per_pair": FLOW_TARGET_MS, "epe_px": FLOW_TARGET_EPE}, "met": met, "rows": rows}
    columns = list(rows[0])
    if scene is not None:
        scene_rows, result_json["scene"] = _flow_scene_rows(Path(out), scene, scene_size, scene_spp, repeats, progress)
        rows += scene_rows
        columns += ["warp_error", "still_error"]
        notes += (f"\n{scene}: the flow stage on frames 0-1 (read, every flowed component, write). Its motion "
                  "is not known, so no EPE: warp_error is mean |I_t − I_t+1(p + forward flow)| / mean I_t over "
                  "the pixels the flow calls valid, still_error the same without motion (each component's "
                  "signal as the flow sees it: diffuse ones as irradiance).")
    return write_benchmark(out, "flow", result_json, rows, "Flow: time per pair and endpoint error",
                           columns=columns, notes=notes)


def _flow_scene_rows(out: Path, scene: str, size: tuple[int, int], spp: int, repeats: int,
                     progress: Callable[[str], None]) -> tuple[list[dict], dict]:
    from services.flow.inputs import RenderFrame
    from services.flow.warp import warp

    layout, spec, _ = _rendered_job(out, "bench-flow-scene", scene, size[0], size[1], spp, progress)
    timing, _ = timed(lambda: flow_pair(layout, 0), repeats)
    progress(f"timed {scene}'s flow stage")
    name = f"{scene} ({size[0]}x{size[1]}, {spp} spp)"
    rows = [{"pair": f"{name}: flow stage, frames 0-1", "ms_per_pair": 1e3 * timing["best_s"],
             "median_ms": 1e3 * timing["median_s"], "cpu_ms": 1e3 * timing["cpu_s"]}]
    frame_t, frame_t1 = RenderFrame.read(layout.render(0)), RenderFrame.read(layout.render(1))
    flow, attributes = read_exr(layout.flow(0))
    for component in filter(None, attributes["flowed_components"].split(",")):
        image_t, _ = frame_t.filtered_signal(component)
        image_t1, _ = frame_t1.filtered_signal(component)
        valid = flow[f"{component}.flow_fwd_valid"][..., 0] > 0
        warped, _ = warp(image_t1, flow[f"{component}.flow_fwd"])
        scale = float(np.abs(image_t[valid]).mean()) if valid.any() else 0.0
        error = lambda other: float(np.abs(image_t - other)[valid].mean()) / scale if scale > 0 else None
        rows.append({"pair": f"{name}: {component}", "valid_fraction": float(valid.mean()),
                     "warp_error": error(warped), "still_error": error(image_t1)})
    return rows, {"scene": scene, "size": list(size), "spp": spp, "stage_ms": 1e3 * timing["best_s"]}


def _flow_pairs(layout: JobLayout, frames: int) -> float:
    """The flow stage on every pair of frames 0..frames-1; wall seconds per pair."""
    started = time.perf_counter()
    for t in range(frames - 1):
        flow_pair(layout, t)
    return (time.perf_counter() - started) / max(frames - 1, 1)


def _synthetic_job(root: Path, scene: SyntheticScene, frames: int, spp: int) -> tuple[JobLayout, float]:
    layout = JobLayout(root)
    root.mkdir(parents=True, exist_ok=True)
    for t in range(frames):
        layers, attributes = scene.noisy(t, spp)
        write_exr(layout.render(t), layers, attributes)
    return layout, _flow_pairs(layout, frames)


def _rendered_job(out: Path, job_id: str, scene: str, width: int, height: int, spp: int,
                  progress: Callable[[str], None]) -> tuple[JobLayout, JobSpec, float]:
    """Frames 0-2 of `scene` rendered and flowed by the stages, in a folder of `out`'s
    `job_id` folder for this scene, size and spp; returns (layout, spec, flow seconds
    per pair). Renders already on disk (an earlier run) are reused. The seeds are made
    from the job's id (render.stage.frame_seed), the same in every such folder."""
    from services.pipeline.jobs import create_job
    from services.render.stage import render_frame

    spec = JobSpec(frames="0:3", spp=spp, resolution=(width, height))
    root = Path(out) / job_id / scene_folder(scene, f"{width}x{height}", f"{spp}-spp")
    job = create_job(spec, scene, root=root, job_id=job_id)
    for t in job.spec.frame_range:
        if not job.layout.render(t).exists():
            render_frame(job.layout, job.spec, t)
        progress(f"{scene}: frame {t} rendered")
    flow_s = _flow_pairs(job.layout, len(job.spec.frame_range))
    progress(f"{scene}: flowed")
    return job.layout, job.spec, flow_s


def _scene_rows(scene: str, job: tuple[JobLayout, JobSpec, float], params: NLMeansParams,
                repeats: int, progress: Callable[[str], None]) -> tuple[list[dict], dict]:
    """The filter on frame 1 of a rendered scene, whose components are sparse where the
    synthetic ones are dense everywhere; no reference, so no relMSE."""
    layout, spec, flow_s = job
    width, height = spec.resolution
    stage_timing, _ = timed(lambda: filter_frame(layout, spec, 1, params), repeats)
    progress(f"timed {scene}'s filter stage")
    inputs = read_filter_inputs(layout, spec, 1)
    compute_timing, (_, attributes, seconds) = timed(lambda: filter_inputs(inputs, spec, params), repeats)
    progress(f"timed {scene}'s filter compute")
    name = f"{scene} ({width}x{height}, {spec.spp} spp)"
    rows = [{"method": f"{name}: stage (read + filter + write)", "seconds": stage_timing["best_s"],
             "cpu_s": stage_timing["cpu_s"], "relmse": None},
            {"method": f"{name}: filter compute only", "seconds": compute_timing["best_s"],
             "cpu_s": compute_timing["cpu_s"], "relmse": None}]
    components = attributes["components"].split(",")
    breakdown = {"flow_per_pair_s": flow_s, "read_s": inputs.read_seconds, "prefilter_s": seconds["prefilter"],
                 **{f"{c}_s": seconds[c] for c in components}}
    return rows, {"scene": scene, "components": components, "compute_s": compute_timing["best_s"],
                  "breakdown": breakdown}


def filter_verdict(compute_s: float, oidn_s: float) -> tuple[dict, str]:
    """Whether a frame's filter compute meets the target, in seconds and as a multiple
    of OIDN's time in the same run: (the JSON's `met`, the sentence for the notes)."""
    ratio = compute_s / oidn_s if oidn_s > 0 else math.inf
    met = {"seconds": compute_s < FILTER_TARGET_S, "oidn_ratio": ratio < FILTER_TARGET_OIDN_RATIO}
    word = lambda ok: "met" if ok else "NOT met"
    return met, (f"{compute_s:.2f} s (under {FILTER_TARGET_S:g} s: {word(met['seconds'])}), {ratio:.1f}x OIDN's "
                 f"{oidn_s:.2f} s (under {FILTER_TARGET_OIDN_RATIO:g}x: {word(met['oidn_ratio'])})")


def run_filter_benchmark(out: Path, width: int = 1280, height: int = 720, spp: int = 16,
                         repeats: int = 2, rendered_scene: str | None = None,
                         progress: Callable[[str], None] = lambda step: None) -> BenchmarkOutput:
    """Frame 1 of a 3-frame synthetic job with all default components: the filter
    (from files, and its compute alone), spatial-only NL-means, and OIDN; with
    `rendered_scene`, also frame 1 of that scene rendered at the same size and spp.
    `progress` is told each step done."""
    params = NLMeansParams()
    load = _load()
    # The scene is rendered first, so that a scene that cannot be is named at once.
    scene_job = None if rendered_scene is None else _rendered_job(
        Path(out), "bench-filter-scene", rendered_scene, width, height, spp, progress)
    scene = SyntheticScene(height, width)
    layout, flow_s = _synthetic_job(Path(out) / "bench-filter-job", scene, 3, spp)
    progress("synthetic frames written and flowed")
    reference = scene.clean(1)
    noisy_layers, _ = read_exr(layout.render(1))
    noisy = noisy_layers["color"]
    spec = JobSpec(frames="0:3", spp=spp)
    spatial_spec = JobSpec(frames="0:3", spp=spp, filter=FilterSpec(temporal=False))

    stage_timing, _ = timed(lambda: filter_frame(layout, spec, 1, params), repeats)
    progress("timed the filter stage")
    filtered, _ = read_exr(layout.filtered(1))
    inputs = read_filter_inputs(layout, spec, 1)
    # the parts' seconds come back from filter_inputs (the file holds none)
    compute_timing, (_, attributes, seconds) = timed(lambda: filter_inputs(inputs, spec, params), repeats)
    progress("timed the filter compute")
    spatial_inputs = read_filter_inputs(layout, spatial_spec, 1)
    spatial_timing, (spatial_layers, _, _) = timed(lambda: filter_inputs(spatial_inputs, spatial_spec, params),
                                                   repeats)
    progress("timed the spatial filter")
    albedo, normal = noisy_layers["albedo"], noisy_layers["normal"]
    oidn_timing, oidn_color = timed(lambda: oidn_denoise(noisy), repeats)
    oidn_aux_timing, oidn_aux_color = timed(lambda: oidn_denoise(noisy, albedo, normal), repeats)
    progress("timed OIDN")

    rows = [
        {"method": "noisy input", "seconds": 0.0, "cpu_s": 0.0, "relmse": rel_mse(noisy, reference["color"])},
        {"method": "NL-means, 3 frames (stage: read + filter + write)", "seconds": stage_timing["best_s"],
         "cpu_s": stage_timing["cpu_s"], "relmse": rel_mse(filtered["color"], reference["color"])},
        {"method": "NL-means, 3 frames (filter compute only)", "seconds": compute_timing["best_s"],
         "cpu_s": compute_timing["cpu_s"], "relmse": rel_mse(filtered["color"], reference["color"])},
        {"method": "NL-means, spatial only (r=10)", "seconds": spatial_timing["best_s"],
         "cpu_s": spatial_timing["cpu_s"], "relmse": rel_mse(spatial_layers["color"], reference["color"])},
        {"method": "OIDN (colour)", "seconds": oidn_timing["best_s"], "cpu_s": oidn_timing["cpu_s"],
         "relmse": rel_mse(oidn_color, reference["color"])},
        {"method": "OIDN (colour + albedo + normal)", "seconds": oidn_aux_timing["best_s"],
         "cpu_s": oidn_aux_timing["cpu_s"], "relmse": rel_mse(oidn_aux_color, reference["color"])},
    ]
    components = attributes["components"].split(",")
    breakdown = {"read_s": inputs.read_seconds, "prefilter_s": seconds["prefilter"],
                 **{f"{c}_s": seconds[c] for c in components}}
    met, verdict = filter_verdict(compute_timing["best_s"], oidn_timing["best_s"])
    notes = (f"{width}x{height}, {len(components)} components ({', '.join(components)}), frames 0-2 at {spp} spp, "
             f"frame 1 filtered; {os.cpu_count()} cores, load average at start {load}; best of {repeats} warm runs, "
             f"CPU seconds of that run beside it. Flow per pair (all flowed components, with EXR io): {flow_s:.2f} s.\n"
             f"Target: filter compute {verdict}. Breakdown (s; reading "
             f"from the files, then the last compute run, whose components are filtered {CONCURRENT_COMPONENTS} at a "
             f"time, so that their seconds overlap): " + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in breakdown.items()) + ".")
    result = {"width": width, "height": height, "spp": spp, "components": components, "load_average": load,
              "params": asdict(params), "flow_seconds_per_pair": flow_s, "target_s": FILTER_TARGET_S,
              "target_oidn_ratio": FILTER_TARGET_OIDN_RATIO, "met": met,
              "breakdown": breakdown, "rows": rows}
    if rendered_scene is not None:
        scene_rows, result["scene"] = _scene_rows(rendered_scene, scene_job, params, repeats, progress)
        rows += scene_rows
        scene_result = result["scene"]
        scene_result["met"], scene_verdict = filter_verdict(scene_result["compute_s"], oidn_timing["best_s"])
        notes += (f"\n{rendered_scene}: {len(scene_result['components'])} components "
                  f"({', '.join(scene_result['components'])}); target: {scene_verdict}; "
                  f"breakdown (s): " + ", ".join(f"{k[:-2]} {v:.2f}" for k, v in scene_result["breakdown"].items())
                  + ".")
    return write_benchmark(out, "filter", result, rows, "Filter: seconds per frame and relMSE", notes=notes)
