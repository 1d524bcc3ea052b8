"""The speed/accuracy harness (`pathfarm bench tradeoff`, DESIGN.md "The
speed/accuracy harness"): one animation rendered at spp 1, 2, 4, ... and a reference
of at least 16x the largest spp; for every spp the render, flow and filter times and
the relMSE of the noisy input, of the spatio-temporal filter, of spatial-only
NL-means and of OIDN with and without albedo/normal, on the same noisy frames; the
temporal error (flicker) of each; and the equal-error spp of each (the spp at which
plain path tracing matches it). Writes bench-tradeoff.json, a markdown table and
two plots (error against spp, error against time per frame).

Every run is a real job folder under OUT/tradeoff-jobs (`jobs_folder`), made by the job intake and
rendered by the render stage, so the seeds differ between the reference passes and
the noisy inputs (seed = hash(job, frame)). The reference is the spp-weighted mean of
passes of at most `pass_spp` each (one pass of 4096 spp would not fit in memory),
and never fewer than two: the even and the odd passes are independent halves, whose
difference estimates the reference's own relMSE (metrics.reference_rel_mse). Every
relMSE is reported as measured; the equal-error spp are read from relMSEs against
the noise-free image (that term taken off, metrics.against_truth), and, beside them,
from the relMSEs as measured.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from services.pipeline.spec import FilterSpec, JobSpec
from services.pipeline.warmup import run_stages_on_tiny_job
from services.quality.metrics import (EqualError, against_truth, component_rel_mse, equal_error_spp, noisy_curve_fit,
                                      reference_rel_mse, rel_mse, temporal_error)
from services.quality.peers import oidn_denoise
from services.quality.tables import BenchmarkOutput, markdown_table, scene_folder, write_benchmark
from services.store.exr import read_exr
from services.store.layout import JobLayout

METHODS = ("noisy", "nlmeans", "nlmeans_spatial", "oidn", "oidn_aux")
LABELS = {"noisy": "noisy input", "nlmeans": "NL-means t-1..t+1", "nlmeans_spatial": "NL-means spatial",
          "oidn": "OIDN colour", "oidn_aux": "OIDN + albedo/normal"}


@dataclass(frozen=True)
class TradeoffConfig:
    scene: str = "builtin:cornell-glass"
    spps: tuple[int, ...] = (1, 2, 4, 8, 16, 32, 64, 128, 256)
    reference_factor: int = 16
    frames: int = 3
    # Not smaller: the sharp structure where the window holds no like patch (edges,
    # highlights) is a larger share of a smaller image; at 160x120 it pulled the
    # equal-error ratio at 256 spp from 12.8x (320x240) to 6.3x (README).
    width: int = 320
    height: int = 240
    pass_spp: int = 256

    def __post_init__(self):
        if not self.spps or min(self.spps) < 1:
            raise ValueError(f"spps must be positive, got {self.spps}")
        if len(set(self.spps)) < 2:
            raise ValueError(f"the equal-error spp is read off the noisy input's error at two spp or more, got "
                             f"{self.spps}: give a max spp of at least 2")
        if self.reference_factor < 16:
            raise ValueError(f"the reference needs at least 16x the largest spp, got {self.reference_factor}x")
        if self.frames < 2:
            raise ValueError("the temporal error needs at least 2 frames")
        if self.pass_spp < 1:
            raise ValueError(f"the reference's passes need at least 1 spp each, got {self.pass_spp}")
        # Checked now, not when the job of the largest spp is made, after the reference
        # and every smaller spp have been rendered.
        from services.settings import get_settings

        limits = get_settings().limits
        for spp in (max(self.spps), self.reference_pass_spp):
            JobSpec(frames=f"0:{self.frames}", spp=spp, resolution=(self.width, self.height)).check_limits(limits)

    @property
    def reference_spp(self) -> int:
        return self.reference_factor * max(self.spps)

    @property
    def reference_pass_spp(self) -> int:
        """At most `pass_spp`, and small enough for two passes at least (the halves
        that the reference's own noise is estimated from)."""
        return min(self.pass_spp, (self.reference_spp + 1) // 2)

    @property
    def reference_passes(self) -> int:
        return -(-self.reference_spp // self.reference_pass_spp)


@dataclass
class SppResult:
    spp: int
    render_s: float = 0.0  # per frame
    flow_s: float = 0.0  # per frame (the pairs' total over the frames)
    filter_s: float = 0.0
    spatial_s: float = 0.0
    oidn_s: float = 0.0
    oidn_aux_s: float = 0.0
    relmse: dict[str, float] = field(default_factory=dict)  # as measured against the reference
    relmse_vs_truth: dict[str, float] = field(default_factory=dict)  # the reference's own taken off (nan: unresolved)
    temporal: dict[str, float] = field(default_factory=dict)
    equal_error_spp: dict[str, float] = field(default_factory=dict)  # from relmse_vs_truth
    equal_error_extrapolated: dict[str, bool] = field(default_factory=dict)
    measured_equal_error_spp: dict[str, float] = field(default_factory=dict)  # from relmse
    # component -> {"noisy": share, "nlmeans": share} (metrics.component_rel_mse)
    components: dict[str, dict[str, float]] = field(default_factory=dict)

    def seconds_per_frame(self, method: str) -> float:
        return self.render_s + {"noisy": 0.0, "nlmeans": self.flow_s + self.filter_s,
                                "nlmeans_spatial": self.spatial_s, "oidn": self.oidn_s,
                                "oidn_aux": self.oidn_aux_s}[method]


def jobs_folder(out: Path, config: TradeoffConfig) -> Path:
    """Where a run keeps its job folders: one folder per scene, size and frame count."""
    return Path(out) / "tradeoff-jobs" / scene_folder(config.scene, f"{config.width}x{config.height}",
                                                      f"{config.frames}-frames")


def _job(parent: Path, job_id: str, config: TradeoffConfig, spp: int):
    """The job `job_id` in parent/job_id: the folder's name is the id, and the seeds
    are made from it (render.stage.frame_seed)."""
    from services.pipeline.jobs import create_job

    spec = JobSpec(frames=f"0:{config.frames}", spp=spp, resolution=(config.width, config.height))
    return create_job(spec, config.scene, root=parent / job_id, job_id=job_id)


def _render_all(job, progress) -> float:
    """Seconds a frame to render the job's frames, the scene loaded and analysed before
    the clock starts (where the reference's passes were on disk, the first spp's job
    would load it; a scene file is loaded for each job, from its own bundle)."""
    from services.render.stage import prepare_scene, render_frame, scene_argument

    prepare_scene(scene_argument(job.layout, job.spec), job.spec)
    started = time.perf_counter()
    for t in job.spec.frame_range:
        render_frame(job.layout, job.spec, t)
        progress(f"{job.id}: rendered frame {t}")
    return (time.perf_counter() - started) / len(job.spec.frame_range)


def render_reference(root: Path, config: TradeoffConfig, progress
                     ) -> tuple[list[dict[str, np.ndarray]], float, float]:
    """The reference of every frame, its colour and each component (name -> (H, W,
    3)): the spp-weighted mean of passes rendered with their own seeds; its own
    relMSE, from its even and odd passes (the mean over the frames), and the standard
    error of that. Passes already on disk (an earlier run) are reused."""
    remaining, index = config.reference_spp, 0
    total: list[dict[str, np.ndarray]] = [{} for _ in range(config.frames)]  # components, spp-weighted
    halves: list[list[np.ndarray]] = [[0.0, 0.0] for _ in range(config.frames)]  # colour of the even, odd passes
    half_spp = [0, 0]
    while remaining > 0:
        spp = min(config.reference_pass_spp, remaining)
        # A folder of passes for each spp: runs of another --max-spp or --reference-factor
        # make passes of other spp, and reuse those of the same. The pass's own folder
        # keeps its name, from which the render stage makes its seeds.
        job = _job(root / f"reference-{spp}spp", f"reference-{index:03d}", config, spp)
        for t in job.spec.frame_range:
            if not job.layout.render(t).is_file():
                from services.render.stage import render_frame

                render_frame(job.layout, job.spec, t)
            layers, attributes = read_exr(job.layout.render(t))
            frame = total[t - job.spec.frame_range.start]
            for name in attributes["components"].split(","):
                frame[name] = frame.get(name, 0.0) + spp * layers[name].astype(np.float64)
            halves[t - job.spec.frame_range.start][index % 2] += spp * layers["color"].astype(np.float64)
        half_spp[index % 2] += spp
        progress(f"reference pass {index}: {spp} spp ({config.reference_spp - remaining + spp}/{config.reference_spp})")
        remaining -= spp
        index += 1
    for frame, (even, odd) in zip(total, halves):
        frame["color"] = even + odd
    reference = [{name: (layer / config.reference_spp).astype(np.float32) for name, layer in frame.items()}
                 for frame in total]
    own = [reference_rel_mse(even / half_spp[0], odd / half_spp[1], *half_spp, frame["color"])
           for (even, odd), frame in zip(halves, reference)]
    errors, standard_errors = zip(*own)
    # the mean over independent frames: its standard error is theirs in quadrature over their count
    return reference, float(np.mean(errors)), math.sqrt(sum(e * e for e in standard_errors)) / len(own)


def measure_spp(root: Path, config: TradeoffConfig, spp: int, reference: list[dict[str, np.ndarray]],
                progress) -> SppResult:
    """Render, flow and filter one spp; time every stage; score every method, and the
    noisy and filtered components against the reference's."""
    from services.filter.stage import filter_inputs, read_filter_inputs, write_filtered
    from services.flow.stage import flow_pair

    result = SppResult(spp)
    job = _job(root, f"spp-{spp:05d}", config, spp)
    layout: JobLayout = job.layout
    frames = list(job.spec.frame_range)
    result.render_s = _render_all(job, progress)
    started = time.perf_counter()
    for t in frames[:-1]:
        flow_pair(layout, t)
    result.flow_s = (time.perf_counter() - started) / len(frames)
    outputs: dict[str, list[np.ndarray]] = {m: [] for m in METHODS}
    spatial_spec = job.spec.model_copy(update={"filter": FilterSpec(temporal=False)})
    timings = {"filter_s": 0.0, "spatial_s": 0.0, "oidn_s": 0.0, "oidn_aux_s": 0.0}
    shares: dict[str, dict[str, list[float]]] = {}
    for t, frame_reference in zip(frames, reference):
        # Every method's time is its computation on frames already in memory, as
        # OIDN's is: the filter's reading of its window and writing of its file are
        # the farm's, not the method's (three renders and two flows read, an EXR and
        # two PNGs written).
        inputs = read_filter_inputs(layout, job.spec, t)
        started = time.perf_counter()
        filtered, attributes, _ = filter_inputs(inputs, job.spec)
        timings["filter_s"] += time.perf_counter() - started
        write_filtered(layout, inputs, filtered, attributes)
        outputs["nlmeans"].append(filtered["color"])
        spatial_inputs = read_filter_inputs(layout, spatial_spec, t)
        started = time.perf_counter()
        spatial_layers, _, _ = filter_inputs(spatial_inputs, spatial_spec)
        timings["spatial_s"] += time.perf_counter() - started
        outputs["nlmeans_spatial"].append(spatial_layers["color"])
        noisy = inputs.renders[t].layers  # the render as read for the filter (finite renders: as written)
        outputs["noisy"].append(noisy["color"])
        for component in frame_reference.keys() - {"color"}:
            for method, layers in (("noisy", noisy), ("nlmeans", filtered)):
                shares.setdefault(component, {}).setdefault(method, []).append(component_rel_mse(
                    layers[component], frame_reference[component], frame_reference["color"]))
        started = time.perf_counter()
        outputs["oidn"].append(oidn_denoise(noisy["color"]))
        timings["oidn_s"] += time.perf_counter() - started
        started = time.perf_counter()
        outputs["oidn_aux"].append(oidn_denoise(noisy["color"], noisy.get("albedo"), noisy.get("normal")))
        timings["oidn_aux_s"] += time.perf_counter() - started
        progress(f"spp {spp}: filtered frame {t}")
    for name, seconds in timings.items():
        setattr(result, name, seconds / len(frames))
    colour_reference = [frame["color"] for frame in reference]
    for method, images in outputs.items():
        result.relmse[method] = float(np.mean([rel_mse(x, r) for x, r in zip(images, colour_reference)]))
        result.temporal[method] = temporal_error(images, colour_reference)
    result.components = {c: {m: float(np.mean(v)) for m, v in by_method.items()} for c, by_method in sorted(shares.items())}
    return result


def _fitted_points(spps: list[int], noisy: list[float]) -> list[tuple[int, float]] | None:
    """The noisy curve's positive errors: an unresolved one (nan) or an exact one (0,
    a black frame) is no point of a 1/spp curve; None where fewer than two spp remain."""
    points = [(spp, error) for spp, error in zip(spps, noisy) if error > 0]
    return points if len({spp for spp, _ in points}) >= 2 else None


def _equal_error(spps: list[int], noisy: list[float], target: float) -> EqualError:
    """nan where the noisy curve has too few points or the target is not a positive error."""
    points = _fitted_points(spps, noisy)
    if points is None or not target > 0:
        return EqualError(math.nan, True, math.nan)
    return equal_error_spp(*zip(*points), target)


def noisy_slope(results: list[SppResult]) -> float:
    """The slope of the noisy input's relMSE against spp in log-log, against the
    noise-free image (−1 for a Monte Carlo mean, as the equal-error spp assume); nan
    where it has too few points."""
    points = _fitted_points([r.spp for r in results], [r.relmse_vs_truth["noisy"] for r in results])
    return math.nan if points is None else noisy_curve_fit(*zip(*points))[0]


def add_equal_error(results: list[SppResult], reference_error: float, reference_standard_error: float = 0.0) -> None:
    """Each method's equal-error spp, from its relMSE against the noise-free image
    (the reference's own relMSE, `reference_error`, taken off) and as measured; nan
    where the reference cannot resolve the error (metrics.against_truth)."""
    for r in results:
        r.relmse_vs_truth = {m: against_truth(e, reference_error, reference_standard_error)
                             for m, e in r.relmse.items()}
    spps = [r.spp for r in results]
    if len(set(spps)) < 2:
        return
    noisy_vs_truth = [r.relmse_vs_truth["noisy"] for r in results]
    noisy = [r.relmse["noisy"] for r in results]
    for r in results:
        for method in METHODS:
            found = _equal_error(spps, noisy_vs_truth, r.relmse_vs_truth[method])
            r.equal_error_spp[method], r.equal_error_extrapolated[method] = found.spp, found.extrapolated
            r.measured_equal_error_spp[method] = _equal_error(spps, noisy, r.relmse[method]).spp


def _plots(out: Path, results: list[SppResult], reference_error: float) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for name, x_of, xlabel in (("spp", lambda r, m: r.spp, "samples per pixel"),
                               ("time", lambda r, m: r.seconds_per_frame(m), "seconds per frame (render + denoise)")):
        figure, axis = plt.subplots(figsize=(6.4, 4.4), dpi=120)
        for method in METHODS:
            axis.plot([x_of(r, method) for r in results], [r.relmse[method] for r in results], marker="o",
                      label=LABELS[method])
        if name == "spp":
            axis.axhline(reference_error, color="grey", linestyle=":", label="reference noise (est.)")
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel(xlabel)
        axis.set_ylabel("relMSE")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=8)
        figure.tight_layout()
        path = Path(out) / f"tradeoff-error-vs-{name}.png"
        figure.savefig(path)
        plt.close(figure)
        paths.append(path)
    return paths


def _row(r: SppResult) -> dict:
    ratio = lambda m: r.equal_error_spp.get(m, math.nan) / r.spp
    measured_ratio = lambda m: r.measured_equal_error_spp.get(m, math.nan) / r.spp
    return {
        "spp": r.spp, "render_s": r.render_s, "flow_s": r.flow_s, "filter_s": r.filter_s,
        "noisy": r.relmse["noisy"], "nlmeans": r.relmse["nlmeans"], "spatial": r.relmse["nlmeans_spatial"],
        "oidn": r.relmse["oidn"], "oidn_aux": r.relmse["oidn_aux"],
        "noisy/nlmeans": r.relmse["noisy"] / max(r.relmse["nlmeans"], 1e-30),
        "eq_spp_x nlmeans": ratio("nlmeans"), "eq_spp_x nlmeans as measured": measured_ratio("nlmeans"),
        "eq_spp_x oidn_aux": ratio("oidn_aux"),
        "temporal nlmeans": r.temporal["nlmeans"], "temporal oidn_aux": r.temporal["oidn_aux"],
        "temporal oidn": r.temporal["oidn"],
    }


def _component_rows(results: list[SppResult]) -> list[dict]:
    return [{"spp": r.spp, **{c: f"{e['noisy']:.2e} -> {e['nlmeans']:.2e} ({e['noisy'] / max(e['nlmeans'], 1e-30):.1f}x)"
                              for c, e in r.components.items()}} for r in results]


def _times(error: float, smaller: float) -> float:
    """How many times `smaller` an error is: inf where that is 0 and it is not, nan
    where both are (a black frame)."""
    return error / smaller if smaller > 0 else (math.inf if error > 0 else math.nan)


def _verdicts(results: list[SppResult], reference_error: float, slope: float = math.nan) -> list[str]:
    """Issue 4's targets as measured, each with the spp where it holds; `slope`, the
    noisy curve's (noisy_slope), where known."""
    lines = []
    at16 = next((r for r in results if r.spp == 16), None)
    if at16 is not None:
        gain = _times(at16.relmse["noisy"], at16.relmse["nlmeans"])
        lines.append(f"- 16 spp: filtered relMSE {gain:.1f}x below the noisy input (target 8x: "
                     f"{'met' if gain >= 8 else 'NOT met'}).")
    if all(math.isnan(r.equal_error_spp["nlmeans"]) for r in results):
        noisy_points = sum(r.relmse_vs_truth["noisy"] > 0 for r in results)
        if noisy_points >= 2 and all(math.isnan(r.relmse_vs_truth["nlmeans"]) for r in results):
            why = ("the filtered error is within the reference's own noise at every spp (a reference of more spp, "
                   "--reference-factor, resolves it)")
        else:
            why = "the noisy input's relMSE does not fall with spp here (too few pixels, or a black frame)"
        lines.append(f"- equal-error ratio: undefined, {why}.")
        return lines + _temporal_verdict(results)
    ratio = lambda r: r.equal_error_spp["nlmeans"] / r.spp
    met = [r.spp for r in results if ratio(r) >= 10]
    resolved = [r for r in results if not math.isnan(ratio(r))]
    best = max(resolved, key=ratio)
    lines.append(f"- equal-error ratio: at least 10x at spp {met or 'none'} of {[r.spp for r in results]} (target 10x: "
                 f"{'met there' if met else 'NOT met'}; best {ratio(best):.1f}x at {best.spp} spp); " + ", ".join(
                     (f"{r.spp}: {ratio(r):.1f}x" + ("*" if r.equal_error_extrapolated["nlmeans"] else ""))
                     if not math.isnan(ratio(r)) else f"{r.spp}: unresolved" for r in results)
                 + " (* extrapolated beyond the measured spp), against the noise-free image"
                 + ("." if math.isnan(slope) else f"; the noisy input's relMSE falls as spp^{slope:.2f} "
                                                  "(a Monte Carlo mean's: spp^-1)."))
    top = results[-1]
    lines.append(f"- the reference's own relMSE, {reference_error:.2g} (from the difference of its even and odd "
                 f"passes), is {100 * _times(reference_error, top.relmse['nlmeans']):.0f}% of the filtered relMSE at "
                 f"{top.spp} spp and {100 * _times(reference_error, top.relmse['noisy']):.0f}% of the noisy one's; the "
                 "ratios above take it off every relMSE (\"unresolved\": the filtered error is within it). "
                 "As measured, with it left in: " + ", ".join(
                     f"{r.spp}: {r.measured_equal_error_spp['nlmeans'] / r.spp:.1f}x" for r in results) + ".")
    return lines + _temporal_verdict(results)


def _temporal_verdict(results: list[SppResult]) -> list[str]:
    wins = [r.spp for r in results if r.temporal["nlmeans"] < min(r.temporal["oidn"], r.temporal["oidn_aux"])]
    return [f"- temporal error below both OIDN variants at spp {wins or 'none'} of {[r.spp for r in results]}."]


def warm_up(root: Path) -> None:
    """Run flow, filter (temporal and spatial) and OIDN once on a tiny synthetic job,
    so that no timing of the first spp pays for compiling or loading kernels."""
    layout = JobLayout(root / "warm-up")
    run_stages_on_tiny_job(layout.root)
    noisy = read_exr(layout.render(1))[0]
    oidn_denoise(noisy["color"], noisy["albedo"], noisy["normal"])
    oidn_denoise(noisy["color"])


def run_tradeoff(out: Path, config: TradeoffConfig = TradeoffConfig(),
                 progress: Callable[[str], None] = lambda message: None) -> BenchmarkOutput:
    out = Path(out)
    root = jobs_folder(out, config)
    started = time.perf_counter()
    warm_up(root)
    reference, reference_error, reference_standard_error = render_reference(root, config, progress)
    results = [measure_spp(root, config, spp, reference, progress) for spp in sorted(config.spps)]
    add_equal_error(results, reference_error, reference_standard_error)
    slope = noisy_slope(results)
    plots = _plots(out, results, reference_error)
    rows = [_row(r) for r in results]
    verdicts = _verdicts(results, reference_error, slope)
    notes = "\n".join([
        f"Scene {config.scene}, {config.width}x{config.height}, frames 0-{config.frames - 1}; reference "
        f"{config.reference_spp} spp ({config.reference_factor}x the largest), its own relMSE "
        f"{reference_error:.2g} (standard error {reference_standard_error:.1g}). relMSE is the mean over the frames, as measured; the temporal error is the relMSE "
        "of frame-to-frame differences; eq_spp_x is the equal-error spp over the spp used, against the noise-free "
        "image (the reference's own relMSE taken off every relMSE), and as measured. Times are seconds per "
        "frame (flow: the pairs' total over the frames, with its files; every filter's: its computation alone, "
        "on frames in memory).",
        "", *verdicts, "", "Plots: " + ", ".join(p.name for p in plots),
        "", "Where the error is, by component: each component's share of the colour's relMSE (its squared error "
        "over the colour reference's square, metrics.component_rel_mse), noisy -> filtered, and how much the "
        "filter takes off it.", "", markdown_table(_component_rows(results))])
    payload = {"config": {**asdict(config), "reference_spp": config.reference_spp},
               "reference_relmse": reference_error, "reference_relmse_standard_error": reference_standard_error,
               "noisy_slope": slope,
               "results": [asdict(r) for r in results], "plots": [p.name for p in plots],
               "verdicts": verdicts, "wall_s": time.perf_counter() - started}
    return write_benchmark(out, "tradeoff", payload, rows, "Speed/accuracy trade", notes=notes)


def spps_up_to(max_spp: int) -> tuple[int, ...]:
    """1, 2, 4, ... up to max_spp."""
    if max_spp < 1:
        raise ValueError(f"max spp must be at least 1, got {max_spp}")
    return tuple(2 ** k for k in range(max_spp.bit_length()))
