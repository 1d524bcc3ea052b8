"""The spatio-temporal window of one component: frame t and its neighbours t-1 and
t+1, each warped to t by that component's own motion (seed-notes §2, §4).

Which motion, by component:
- diffuse components (their irradiance) and the residual: the image flow of the
  flow stage, `flow(t).<c>.flow_fwd` to t+1 and `flow(t-1).<c>.flow_bwd` to t-1,
  with their occlusion masks; the render's own motion if the flow file has none.
- reflection, transmission, emission and any other component: the renderer's motion
  (`<c>.motion`, `<c>.motion_prev`, path-space for specular chains) with its validity
  mask; where the render has none, the flow stage has flowed that component's own
  image, and that flow is used instead. The apparent motion of the component itself
  is the sounder stand-in: the motion of the residual or of the primary hit would
  move a reflection with the mirror instead of with what it reflects.
- no motion at all: the neighbour contributes nothing to that component.
Pixels whose motion is invalid, occluded or leaves the image contribute nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.flow.inputs import RESIDUAL, RenderFrame
from services.flow.warp import warp_with_variance
from services.filter.nlmeans import WindowFrame


@dataclass
class PreparedFrame:
    """A render frame with its features already prefiltered."""

    t: int
    render: RenderFrame
    features: dict[str, np.ndarray]
    feature_variances: dict[str, np.ndarray]
    feature_gradients: dict[str, np.ndarray]  # ‖∇f‖², shared by every component of the frame


@dataclass
class Motion:
    vectors: np.ndarray  # (H, W, 2), pixels, from frame t to the neighbour
    valid: np.ndarray  # (H, W)
    source: str  # "flow" or "render"


def _flow_motion(flow_layers: dict[str, np.ndarray] | None, component: str, key: str) -> Motion | None:
    if flow_layers is None or f"{component}.{key}" not in flow_layers:
        return None
    return Motion(flow_layers[f"{component}.{key}"], flow_layers[f"{component}.{key}_valid"][..., 0], "flow")


def _render_motion(centre: RenderFrame, component: str, direction: str) -> Motion | None:
    found = centre.motion(component, direction)
    return None if found is None else Motion(found[0], found[1], "render")


def motion_to_neighbour(component: str, centre: RenderFrame, direction: str,
                        flow_layers: dict[str, np.ndarray] | None) -> Motion | None:
    """The motion of `component` from frame t to t+1 (direction 'next', read from
    flow(t)) or to t-1 ('prev', read from flow(t-1), whose backward flow is defined at
    the pixels of t)."""
    key = "flow_fwd" if direction == "next" else "flow_bwd"
    from_flow = _flow_motion(flow_layers, component, key)
    from_render = _render_motion(centre, component, direction)
    if centre.is_diffuse(component) or component == RESIDUAL:
        return from_flow or from_render
    return from_render or from_flow


def centre_frame(value: np.ndarray, variance: np.ndarray, frame: PreparedFrame, feature_names: list[str]
                 ) -> WindowFrame:
    """Frame t as a frame of the window: the signal to filter (a component's
    `RenderFrame.filtered_signal`, or a variance made from it) with the frame's features."""
    return WindowFrame(value, variance, np.ones(value.shape[:2], np.float32),
                       {n: frame.features[n] for n in feature_names},
                       {n: frame.feature_variances[n] for n in feature_names},
                       {n: frame.feature_gradients[n] for n in feature_names})


def warped_frame(value: np.ndarray, variance: np.ndarray, neighbour: PreparedFrame, motion: Motion,
                 feature_names: list[str]) -> WindowFrame:
    """The neighbour as seen from frame t: its signal (value, variance) and every
    feature layer sampled at p + motion(p). Each layer is warped on its own: stacking them into one array first, to share the
    bilinear taps, copied more than the taps cost (12 stacks of 11 channels took 0.8 s
    of a 1280x720 frame's filter)."""
    warped_value, warped_variance, inside = warp_with_variance(value, variance, motion.vectors)
    features, feature_variances = {}, {}
    for n in feature_names:
        features[n], feature_variances[n], _ = warp_with_variance(neighbour.features[n], neighbour.feature_variances[n],
                                                                  motion.vectors)
    valid = ((motion.valid > 0) & inside).astype(np.float32)
    return WindowFrame(warped_value, warped_variance, valid, features, feature_variances)
