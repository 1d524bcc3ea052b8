"""render(t): one multi-layer EXR per frame (DESIGN.md "Frame file").

The scene is loaded once per job and process (a bounded cache, so a worker neither
reloads nor recompiles between a job's frames), moved to frame t in place, analysed
once ("what does this scene require?") and rendered by the FSM integrator. The
integrator's AOVs are sample means and second moments; here they become the frame's
layers: components, their variance of the mean, albedo × irradiance for the diffuse
components, and the features; and the emitter seen directly (below PRIMARY_PASS_SPP
also the primary albedo), from a pass of primary rays alone.
"""
from __future__ import annotations

import hashlib
import json
import logging
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from services.mitsuba_env import mitsuba
from services.pipeline.spec import JobSpec
from services.render.integrator import (FEATURES, PLUGIN_NAME, PRIMARY_ALBEDO, PRIMARY_EMISSION,
                                        PRIMARY_PASS_PLUGIN_NAME, SECOND_MOMENT, RenderPlan)
from services.render.lobes import LobeTable
from services.render.lpe import compile_components
from services.render.motion import motion_layers
from services.scene.analysis import SceneAnalysis, analyze_scene
from services.scene.animation import AnimationSpec
from services.scene.bundle import find_scene_xml, resolve_scene
from services.scene.loader import LoadedScene, load_scene
from services.settings import get_settings
from services.store.exr import write_exr
from services.store.layout import JobLayout
from services.store.png import write_png

mi = mitsuba()
log = logging.getLogger(__name__)

# Where the primary albedo is below this, no primary hit of the pixel was diffuse
# (glass, a mirror, the sky: integrator.py), or it was too dark to tell its light
# apart: the albedo layer holds 0 where the component is 0 too, and 1 where it is
# not, so that albedo × irradiance is still the component and the irradiance stays
# finite. The filter multiplies its filtered irradiance back by this albedo: with 1
# where a pixel's component is 0, it showed the light the neighbours lent the pixel
# (studio at 16 spp: 0.62 beside the glass ball where the reference is 0, half of the
# indirect light's error; docs/MEASUREMENTS.md). Above 1 it holds 1: Mitsuba's
# diffuse reflectance of a glossy lobe is its value at normal incidence times π, up
# to 66 on cornell-glass's rough metal ball (when every primary hit had an albedo),
# and times that the lent light was a firefly (24x18, 2 spp: 4.3 where the
# reference is 0).
ALBEDO_FLOOR = 1e-3
# The frame also holds what a pass of primary rays finds
# (integrator.PrimaryPassIntegrator; 6% of the render's time at 16-256 spp, 320x240),
# of this many rays a pixel or of the render's spp where that is more
# (`primary_pass_spp`):
# - below this many spp, `primary_albedo`, which the filter multiplies the diffuse
#   components' filtered irradiance back by. The render's own albedo is its few
#   samples' mean: at a texture's edge (a checkered floor) one sample's albedo is one
#   square's or the other's, and multiplied back it gave that noise back, a new
#   pattern every frame.
#   bench tradeoff, relMSE at 1 and 4 spp (320x240, against the filter multiplying by
#   the render's own): cornell-glass 0.0112 -> 0.0099 and 0.00547 -> 0.00506, studio
#   0.052 -> 0.037 and 0.0153 -> 0.0125; a 64-spp pass gained 1-7% more for 3.6x its
#   time. From this many spp on, the render's own is as many samples' mean as the
#   pass's would be.
# - at every spp, `primary_emission`, the emitters seen directly (the `EL` paths),
#   which with the render's own samples of them makes the emission components
#   (filter/stage.py): with as many samples again, half the variance of the lamp's
#   edge, where NL-means took only 0.7-1.8x off it from 16 spp on
#   (docs/MEASUREMENTS.md).
#   Only where no surface can be seen through (LobeTable.seen_through): behind a mask
#   the pass, which stops at the first surface, would miss the emitter the render's
#   paths reach.
# The header's `primary_pass_spp` says how many rays a pixel the pass traced.
PRIMARY_PASS_SPP = 16
SCENE_CACHE_SIZE = 2
# Motion is averaged over a few jittered samples per pixel, like any other layer.
MOTION_SPP = 4


@dataclass
class PreparedScene:
    """A job's scene as loaded, analysed and wired to its integrator."""

    loaded: LoadedScene
    analysis: SceneAnalysis
    plan: RenderPlan
    integrator: object
    primary_integrator: object  # integrator.PrimaryPassIntegrator, for `primary_pass`
    animation: AnimationSpec | None
    load_seconds: float


_cache: OrderedDict[tuple, PreparedScene] = OrderedDict()


def forget_prepared_scenes() -> None:
    """Drop every cached scene, so the next frame pays for loading and compiling."""
    _cache.clear()


def scene_argument(layout: JobLayout, spec: JobSpec) -> str:
    """The SCENE a job renders: its builtin, or the scene .xml at the root of its bundle."""
    if spec.scene and spec.scene.startswith("builtin:"):
        return spec.scene
    return str(find_scene_xml(layout.scene_dir, f"job bundle {layout.scene_dir}"))


def prepare_scene(scene: str, spec: JobSpec) -> PreparedScene:
    """Load, analyse and configure, cached per everything of the spec that the
    prepared scene depends on: two jobs of one scene with other animations or frame
    ranges must not share an analysis (it decides which motion is computed)."""
    components = tuple((c.name, c.expression) for c in spec.components) if spec.components is not None else None
    animation_key = spec.animation.model_dump_json() if spec.animation else None
    key = (scene, spec.resolution, spec.max_depth, components, animation_key, len(spec.frame_range) > 1)
    if key in _cache:
        _cache.move_to_end(key)
        return _cache[key]
    started = time.perf_counter()
    settings = get_settings()
    loaded = load_scene(resolve_scene(scene), resolution=spec.resolution)
    animation = spec.animation or loaded.default_animation
    if animation is not None:
        loaded.check_animation(animation)
    integrator_settings = dict(loaded.integrator_settings)
    if spec.max_depth is not None:
        integrator_settings["max_depth"] = spec.max_depth
    automaton = compile_components(None if components is None else list(components))
    lobes = LobeTable.build(loaded.scene, settings.glossy_threshold)
    moving = animation is not None and bool(animation.tracks) and len(spec.frame_range) > 1
    analysis = analyze_scene(loaded, automaton, None, moving=moving,
                             max_depth=integrator_settings["max_depth"],
                             hide_emitters=integrator_settings["hide_emitters"],
                             glossy_threshold=settings.glossy_threshold)
    plan = RenderPlan(analysis.automaton, lobes, tuple(analysis.components), tuple(analysis.diffuse_components))
    integrator = mi.load_dict({"type": PLUGIN_NAME, **integrator_settings})
    integrator.configure(plan)
    primary_integrator = mi.load_dict({"type": PRIMARY_PASS_PLUGIN_NAME,
                                       "hide_emitters": integrator_settings["hide_emitters"]})
    primary_integrator.configure(lobes)
    prepared = PreparedScene(loaded, analysis, plan, integrator, primary_integrator, animation,
                             time.perf_counter() - started)
    _cache[key] = prepared
    while len(_cache) > SCENE_CACHE_SIZE:
        _cache.popitem(last=False)
    return prepared


def frame_seed(job_id: str, t: int, purpose: str = "render") -> int:
    """Deterministic 32-bit seed: the same job and frame give the same samples."""
    digest = hashlib.sha256(f"{job_id}/{t}/{purpose}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def variance_of_mean(mean: np.ndarray, second_moment: np.ndarray, spp: int,
                     neighbourhood_fallback: bool = True) -> np.ndarray:
    """Unbiased variance of the pixel mean from the per-pixel sample moments.

    With one sample a pixel has no sample variance; the spread of its 3x3
    neighbourhood stands in for it, which is what a denoiser at 1 spp can know of a
    colour layer's noise (it also counts edges and texture as noise). Without
    `neighbourhood_fallback` it is 0 then: a feature's spread over its neighbours is
    its edges, not noise, so with no sample variance to know the feature counts as
    exact (seed-notes §4 assumes features noise-free; the filter prefilters them)."""
    if spp > 1:
        return np.maximum(second_moment - mean * mean, 0.0) / (spp - 1)
    if not neighbourhood_fallback:
        return np.zeros_like(mean)
    local_mean = cv2.blur(mean, (3, 3), borderType=cv2.BORDER_REFLECT)
    local_second = cv2.blur(mean * mean, (3, 3), borderType=cv2.BORDER_REFLECT)
    spread = np.maximum(local_second - local_mean * local_mean, 0.0) * (9.0 / 8.0)
    return spread.reshape(mean.shape)


def bounded_albedo(primary_albedo: np.ndarray, component: np.ndarray | None = None) -> np.ndarray:
    """The primary albedo at most 1, and below ALBEDO_FLOOR 0, or 1 where `component`
    (of the same shape, channel by channel) is not 0 there."""
    below = np.float32(0) if component is None else np.where(component != 0, np.float32(1), np.float32(0))
    return np.where(primary_albedo > ALBEDO_FLOOR, np.minimum(primary_albedo, 1.0), below).astype(np.float32)


def frame_layers(aovs: dict[str, np.ndarray], plan: RenderPlan, spp: int,
                 skip_zero: set[str]) -> tuple[dict[str, np.ndarray], list[str]]:
    """Frame-file layers from the integrator's AOVs; returns (layers, components written)."""
    layers: dict[str, np.ndarray] = {}
    written = [c for c in plan.components if not (c in skip_zero and not np.any(aovs[c]))]
    layers["color"] = np.sum([aovs[c] for c in plan.components], axis=0, dtype=np.float64).astype(np.float32)
    for c in written:
        mean = aovs[c]
        var = variance_of_mean(mean, aovs[c + SECOND_MOMENT], spp)
        layers[c] = mean
        layers[c + ".var"] = var
        if c in plan.diffuse_components:
            albedo = bounded_albedo(aovs[PRIMARY_ALBEDO], mean)
            divisor = np.where(albedo > 0, albedo, np.float32(1))  # the component is 0 where albedo is
            layers[c + ".albedo"] = albedo
            layers[c + ".irradiance"] = mean / divisor
            layers[c + ".irradiance.var"] = var / (divisor * divisor)
    for name, _ in FEATURES:
        layers[name] = aovs[name]
        layers[name + ".var"] = variance_of_mean(aovs[name], aovs[name + SECOND_MOMENT], spp,
                                                 neighbourhood_fallback=False)
    return layers, written


def split_aovs(image: np.ndarray, plan: RenderPlan) -> dict[str, np.ndarray]:
    """The rendered tensor (H, W, base + AOV channels) as named (H, W, C) arrays."""
    layers = plan.aov_layers()
    base = image.shape[2] - sum(n for _, n in layers)
    out, offset = {}, base
    for name, n in layers:
        out[name] = np.ascontiguousarray(image[:, :, offset : offset + n], dtype=np.float32)
        offset += n
    return out


def render_aovs(prepared: PreparedScene, spp: int, seed: int) -> dict[str, np.ndarray]:
    image = mi.render(prepared.loaded.scene, integrator=prepared.integrator, spp=spp, seed=seed)
    return split_aovs(np.array(image), prepared.plan)


def primary_pass(prepared: PreparedScene, spp: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The primary hit's diffuse albedo, at most 1 and 0 below ALBEDO_FLOOR, and the
    emitter seen directly, each (H, W, 3), from `spp` primary rays a pixel
    (`PrimaryPassIntegrator`)."""
    image = np.array(mi.render(prepared.loaded.scene, integrator=prepared.primary_integrator, spp=spp, seed=seed))
    albedo, emission = image[..., -6:-3], image[..., -3:]
    return bounded_albedo(albedo), np.ascontiguousarray(emission, np.float32)


def primary_pass_spp(spp: int) -> int:
    """The primary pass's rays a pixel for a render of `spp`."""
    return max(PRIMARY_PASS_SPP, spp)


def primary_layers(prepared: PreparedScene, written: list[str], spp: int, seed: int) -> dict[str, np.ndarray]:
    """`primary_albedo` and `primary_emission` (PRIMARY_PASS_SPP says when), where
    the frame has a component that takes them."""
    diffuse = spp < PRIMARY_PASS_SPP and any(c in prepared.analysis.diffuse_components for c in written)
    emission = (any(c in prepared.analysis.emission_components for c in written)
                and not prepared.plan.lobes.seen_through)
    if not (diffuse or emission):
        return {}
    albedo, emitted = primary_pass(prepared, primary_pass_spp(spp), seed)
    return {name: layer for name, layer, wanted in ((PRIMARY_ALBEDO, albedo, diffuse),
                                                    (PRIMARY_EMISSION, emitted, emission)) if wanted}


def motion_requests(analysis: SceneAnalysis, written: list[str]) -> tuple[list[str], dict[str, str]]:
    """Which components get primary-hit motion and which path-space motion (name ->
    "R" or "T"). Residual has none: the flow stage estimates its motion from images.
    A component whose paths start with both R and T has no single chain kind to
    follow, so it gets no motion either and the filter falls back to flow. In a scene
    that does not move, every motion is zero: the specular components take the
    primary hit's (zero, valid where it is) rather than an image flow of their noise."""
    primary = [c for c in written if c in analysis.diffuse_components or c in analysis.emission_components]
    if not analysis.needs_motion:
        primary += [c for c in written if c in analysis.specular_components]
    specular = {}
    if analysis.needs_path_space_motion:
        for c in analysis.specular_components:
            kinds = analysis.first_vertex[c]
            if c in written and len(kinds) == 1:
                specular[c] = kinds[0]
    return primary, specular


def frame_motion(prepared: PreparedScene, spec: JobSpec, t: int, written: list[str], seed: int) -> dict[str, np.ndarray]:
    """Motion layers to t-1 and t+1; none for a single-frame job. A static scene gets
    primary-hit motion (zero, valid) but no path-space walk, which could only confirm
    that nothing moved."""
    if len(spec.frame_range) < 2:
        return {}
    primary, specular = motion_requests(prepared.analysis, written)
    return motion_layers(prepared.loaded, prepared.animation, t, spec.frame_range, primary, specular,
                         spp=MOTION_SPP, seed=seed)


def render_frame(layout: JobLayout, spec: JobSpec, t: int) -> Path:
    """Render frame t of the job into `render/TTTT.exr` and return its path.

    The file holds no timings, so the same job, frame and spp give the same bytes;
    `PreparedScene.load_seconds` and `LoadedScene.frame_update_seconds` have them."""
    if t not in spec.frame_range:
        raise ValueError(f"frame {t} is outside the job's frames {spec.frame_range.start}:{spec.frame_range.stop}")
    prepared = prepare_scene(scene_argument(layout, spec), spec)
    loaded, analysis = prepared.loaded, prepared.analysis
    seed = frame_seed(layout.root.name, t)

    started = time.perf_counter()
    loaded.set_frame(prepared.animation, t)
    aovs = render_aovs(prepared, spec.spp, seed)
    height, width = aovs[prepared.plan.components[0]].shape[:2]
    log.info("frame %d: %dx%d at %d spp in %.3f s (scene update %.4f s); components %s", t, width, height,
             spec.spp, time.perf_counter() - started, loaded.frame_update_seconds[-1],
             ", ".join(prepared.plan.components))

    skip_zero = set() if analysis.residual_nonzero else {"residual"}
    layers, written = frame_layers(aovs, prepared.plan, spec.spp, skip_zero)
    layers.update(frame_motion(prepared, spec, t, written, frame_seed(layout.root.name, t, "motion")))
    layers.update(primary_layers(prepared, written, spec.spp, frame_seed(layout.root.name, t, "primary")))
    attributes = {
        "frame": t,
        "spp": spec.spp,
        "seed": seed,
        "scene": loaded.name,
        "variant": mi.variant(),
        "components": ",".join(written),
        "diffuse_components": ",".join(c for c in analysis.diffuse_components if c in written),
        "specular_components": ",".join(c for c in analysis.specular_components if c in written),
        "emission_components": ",".join(c for c in analysis.emission_components if c in written),
        "analysis": json.dumps(analysis.to_dict()),
    }
    if PRIMARY_EMISSION in layers or PRIMARY_ALBEDO in layers:
        attributes["primary_pass_spp"] = primary_pass_spp(spec.spp)
    path = layout.render(t)
    write_exr(path, layers, attributes)
    # The noisy preview as soon as the frame is rendered, not only once it is filtered
    # (the filter writes it again, the same bytes): a job that fails later shows it.
    write_png(layout.noisy_preview(t), layers["color"])
    return path
