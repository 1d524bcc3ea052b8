"""flow(t, t+1): image-based motion for the components that have no motion of their
own from the renderer (DESIGN.md, "Stages and their data"), written to flow/TTTT.exr.

Layers per flowed component c (for a diffuse component, the flow of its irradiance):
`c.flow_fwd` (t -> t+1, at the pixels of t), `c.flow_bwd` (t+1 -> t, at the pixels of
t+1), and their forward-backward consistency masks `c.flow_fwd_valid`,
`c.flow_bwd_valid` (1 valid, 0 occluded).
"""
from __future__ import annotations

import logging
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from services.flow.estimate import CAUSTIC_SMOOTHNESS, FlowParams, flow_between
from services.flow.inputs import RenderFrame
from services.store.exr import write_exr
from services.store.layout import JobLayout

log = logging.getLogger(__name__)

CAUSTIC_CARRIER = "diffuse_indirect"
SPECULAR_COMPONENTS = ("reflection", "transmission")


def smoothness_for(component: str, frame: RenderFrame, params: FlowParams) -> float:
    """λ of seed-notes §3: 0.25 for indirect irradiance that carries caustics. Caustics
    need a specular surface between light and diffuse receiver, so a scene whose
    decomposition has a reflection or transmission component is taken to have them."""
    if component == CAUSTIC_CARRIER and any(c in frame.components for c in SPECULAR_COMPONENTS):
        return CAUSTIC_SMOOTHNESS
    return params.smoothness


def render_start(component: str, frame_t: RenderFrame, frame_t1: RenderFrame
                 ) -> tuple[np.ndarray, np.ndarray] | None:
    """Where the flow of a diffuse component's irradiance starts: the render's motion
    of the primary hit, forward from t and backward from t+1, which the refinement
    then corrects where the lighting moves otherwise (a shadow, a caustic). None:
    start from DIS. Lighting mostly moves with the surface it falls on, and irradiance
    is smooth, with little texture for DIS to match: on cornell-glass (camera
    drifting about a pixel a frame) DIS's start was 3 px off the primary motion (the
    median, indirect irradiance, even at 256 spp), and only 18-40% of the pixels
    passed the forward-backward test, so the filter had frame t alone for the rest.
    From the render's motion 98% pass; at 640x360 the indirect irradiance's flicker
    fell 2.9x at 1 spp and 1.6x at 16, the frame's flicker by 8-19% at 1-16 spp
    (docs/MEASUREMENTS.md). Choosing per pixel between this and DIS's flow, by
    which warps the grey image closer, was no better than DIS's start alone. Not for the
    residual, which has no motion of its own from the render."""
    if not frame_t.is_diffuse(component):
        return None
    ahead, behind = frame_t.motion(component, "next"), frame_t1.motion(component, "prev")
    if ahead is None or behind is None:
        return None
    return ahead[0], behind[0]


def flow_frames(frame_t: RenderFrame, frame_t1: RenderFrame, params: FlowParams = FlowParams()
                ) -> tuple[dict, dict[str, str], float]:
    """The flow layers and attributes between two render frames, as flow/TTTT.exr holds
    them, and the seconds it took."""
    if frame_t.shape != frame_t1.shape:
        raise ValueError(f"frames {frame_t.path} and {frame_t1.path} differ in size: {frame_t.shape} vs {frame_t1.shape}")
    if frame_t.components != frame_t1.components:
        raise ValueError(f"frames {frame_t.path} and {frame_t1.path} have different components: "
                         f"{frame_t.components} vs {frame_t1.components}")
    layers, attributes = {}, {}
    flowed = frame_t.flowed_components()
    started = time.perf_counter()
    # When the renderer gave every component its own motion, the file holds the flow of
    # the full image instead, under `color`: no component reads it, but every pair
    # keeps its file (the stage graph waits for it) with a true motion estimate in it.
    for c in flowed or ["color"]:
        if c == "color":
            image_t, var_t = frame_t.layers["color"], None
            image_t1, var_t1 = frame_t1.layers["color"], None
        else:
            image_t, var_t = frame_t.filtered_signal(c)
            image_t1, var_t1 = frame_t1.filtered_signal(c)
        component_params = replace(params, smoothness=smoothness_for(c, frame_t, params))
        initial = render_start(c, frame_t, frame_t1)
        result = flow_between(image_t, image_t1, var_t, var_t1, component_params, initial)
        layers[f"{c}.flow_fwd"] = result.forward
        layers[f"{c}.flow_bwd"] = result.backward
        # (H, W, 1), as flow/TTTT.exr holds a one-channel layer: the layers in memory
        # and read from the file are the same arrays
        layers[f"{c}.flow_fwd_valid"] = result.forward_valid[..., None]
        layers[f"{c}.flow_bwd_valid"] = result.backward_valid[..., None]
        attributes[f"flow.{c}.source"] = "irradiance" if frame_t.is_diffuse(c) else "color"
        attributes[f"flow.{c}.start"] = "render motion" if initial is not None else "DIS"
        attributes[f"flow.{c}.smoothness"] = f"{component_params.smoothness:g}"
        attributes[f"flow.{c}.presmooth_sigma"] = f"{result.presmooth_sigma:.3f}"
        attributes[f"flow.{c}.fwd_valid_fraction"] = f"{float(result.forward_valid.mean()):.4f}"
    attributes["flowed_components"] = ",".join(flowed)
    return layers, attributes, time.perf_counter() - started


def flow_pair(layout: JobLayout, t: int, params: FlowParams = FlowParams()) -> Path:
    """Read render t and t+1, write flow/TTTT.exr; returns its path."""
    frame_t = RenderFrame.read(layout.render(t))
    frame_t1 = RenderFrame.read(layout.render(t + 1))
    layers, attributes, seconds = flow_frames(frame_t, frame_t1, params)
    attributes.update({"frame": str(t), "frame_next": str(t + 1)})
    # the time goes to the task log, not into the file: the same inputs give the same bytes
    log.info("flow %d -> %d: %.4f s", t, t + 1, seconds)
    out = layout.flow(t)
    write_exr(out, layers, attributes)
    return out
