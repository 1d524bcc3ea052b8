"""`pathfarm bench render`: what the decomposition costs over plain path tracing.

Mitsuba's `path` and the FSM integrator render the same scene, spp, resolution and
depth settings in one process, alternating, after both have compiled their kernels;
the medians are compared. Beside that, the first frame of a job (load, analysis,
kernel compilation) against its steady per-frame cost (in-place update + render).
"""
from __future__ import annotations

import os
import statistics
import time
from pathlib import Path
from typing import Callable

import drjit as dr

from services.mitsuba_env import mitsuba
from services.pipeline.spec import JobSpec
from services.scene.builtin import builtin_scene
from services.quality.tables import BenchmarkOutput, write_benchmark
from services.render.motion import motion_cost
from services.render.stage import MOTION_SPP, forget_prepared_scenes, motion_requests, prepare_scene, render_aovs

mi = mitsuba()


def _timed_both(fn) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process's threads). CPU time barely moves
    when other processes share the cores, so its ratio is the steadier figure."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    dr.sync_thread()
    return time.perf_counter() - wall, time.process_time() - cpu


def _timed(fn) -> float:
    return _timed_both(fn)[0]


def _motion_cost(prepared, n_frames: int) -> dict:
    """Warm cost of a middle frame's motion layers (both neighbours): all of them,
    and primary-hit motion alone, so the path-space part is their difference. Empty
    for a job of fewer than three frames."""
    if n_frames < 3:
        return {}
    frames = range(n_frames)
    primary, specular = motion_requests(prepared.analysis, list(prepared.plan.components))
    loaded, animation = prepared.loaded, prepared.animation
    only_primary = motion_cost(loaded, animation, 1, frames, primary, {}, spp=MOTION_SPP)
    full = motion_cost(loaded, animation, 1, frames, primary, specular, spp=MOTION_SPP)
    return {
        "motion_spp": MOTION_SPP,
        "motion_s": full["total_s"],
        "motion_cpu_s": full["cpu_s"],
        "primary_motion_cpu_s": only_primary["cpu_s"],
        "specular_motion_cpu_s": full["cpu_s"] - only_primary["cpu_s"],
    }


def run_render_benchmark(scene: str, *, spp: int, resolution: tuple[int, int], repeats: int, out: Path,
                         frames: int = 4, progress: Callable[[str], None] = lambda step: None) -> BenchmarkOutput:
    """`progress` is told each step done."""
    animation = None
    if scene.startswith("builtin:"):
        animation = builtin_scene(scene)[1]
    n_frames = min(frames, animation.frames) if animation is not None else 1
    spec = JobSpec(scene=scene if animation is not None else None, spp=spp, resolution=resolution,
                   animation=animation, frames=f"0:{n_frames}")
    forget_prepared_scenes()  # the first frame must pay for loading and compiling
    started = time.perf_counter()
    prepared = prepare_scene(scene, spec)

    prepared.loaded.set_frame(animation, 0)
    render_aovs(prepared, spp, seed=0)
    dr.sync_thread()
    first_frame_s = time.perf_counter() - started
    progress("first frame (loading and compiling)")
    steady = [_timed(lambda t=t: (prepared.loaded.set_frame(animation, t), render_aovs(prepared, spp, seed=t)))
              for t in range(1, max(n_frames, 2))]
    progress("warm frames")

    path = mi.load_dict({"type": "path", **prepared.loaded.integrator_settings,
                         **({"max_depth": spec.max_depth} if spec.max_depth else {})})
    scene_obj = prepared.loaded.scene

    def render_with(integrator, seed):
        image = mi.render(scene_obj, integrator=integrator, spp=spp, seed=seed)
        dr.eval(image)

    render_with(path, 0)  # compile `path` too before timing
    path_times, fsm_times, path_cpu, fsm_cpu = [], [], [], []
    for i in range(repeats):
        wall, cpu = _timed_both(lambda: render_with(prepared.integrator, 1 + i))
        fsm_times.append(wall)
        fsm_cpu.append(cpu)
        wall, cpu = _timed_both(lambda: render_with(path, 1 + i))
        path_times.append(wall)
        path_cpu.append(cpu)
        progress(f"both integrators, repeat {i + 1} of {repeats}")
    path_s, fsm_s = statistics.median(path_times), statistics.median(fsm_times)
    path_cpu_s, fsm_cpu_s = statistics.median(path_cpu), statistics.median(fsm_cpu)

    motion = _motion_cost(prepared, n_frames)
    progress("motion layers")

    result = {
        "scene": scene,
        "spp": spp,
        "resolution": list(resolution),
        "variant": mi.variant(),
        "components": list(prepared.plan.components),
        "aov_channels": len(prepared.integrator.aov_names()),
        "repeats": repeats,
        "path_s": path_s,
        "fsm_s": fsm_s,
        "ratio": fsm_s / path_s,
        "path_times_s": path_times,
        "fsm_times_s": fsm_times,
        "path_cpu_s": path_cpu_s,
        "fsm_cpu_s": fsm_cpu_s,
        "cpu_ratio": fsm_cpu_s / path_cpu_s,
        "load_average": list(os.getloadavg()),
        "first_frame_s": first_frame_s,
        "steady_frame_s": statistics.median(steady),
        "frame_update_s": statistics.median(prepared.loaded.frame_update_seconds),
        **motion,
    }
    if motion:
        result["specular_motion_fraction"] = motion["specular_motion_cpu_s"] / fsm_cpu_s
        result["specular_motion_fraction_of_path"] = motion["specular_motion_cpu_s"] / path_cpu_s
    rows = [
        {"measure": "Mitsuba `path`, warm render (median)", "seconds": path_s},
        {"measure": "FSM integrator, warm render (median)", "seconds": fsm_s},
        {"measure": "ratio fsm / path (wall)", "seconds": result["ratio"]},
        {"measure": "Mitsuba `path`, CPU time of the render (median)", "seconds": path_cpu_s},
        {"measure": "FSM integrator, CPU time of the render (median)", "seconds": fsm_cpu_s},
        {"measure": "ratio fsm / path (CPU time)", "seconds": result["cpu_ratio"]},
        {"measure": "first frame of a job (load, analyse, compile, render)", "seconds": first_frame_s},
        {"measure": "steady frame (in-place update + render)", "seconds": result["steady_frame_s"]},
        {"measure": "in-place frame update alone", "seconds": result["frame_update_s"]},
    ]
    if motion:
        rows += [
            {"measure": "motion vectors of a frame, both neighbours (warm, wall)", "seconds": motion["motion_s"]},
            {"measure": "  CPU time, all motion", "seconds": motion["motion_cpu_s"]},
            {"measure": "  CPU time, primary-hit motion alone", "seconds": motion["primary_motion_cpu_s"]},
            {"measure": "  CPU time added by path-space (specular) motion", "seconds": motion["specular_motion_cpu_s"]},
            {"measure": "specular motion / FSM render, CPU (target < 0.30)", "seconds": result["specular_motion_fraction"]},
            {"measure": "specular motion / `path` render, CPU", "seconds": result["specular_motion_fraction_of_path"]},
        ]
    title = f"Render: {scene}, {resolution[0]}x{resolution[1]}, {spp} spp, {mi.variant()}"
    notes = (f"Components: {', '.join(prepared.plan.components)} ({result['aov_channels']} AOV channels). "
             f"Alternating warm renders, {repeats} each; ratio target <= 1.25. Load average during the run: "
             f"{', '.join(f'{x:.1f}' for x in result['load_average'])} (CPU-time ratios hold under load, wall ones do not).")
    return write_benchmark(out, "render", result, rows, title, ["measure", "seconds"], notes)
