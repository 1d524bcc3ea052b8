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
- no motion at all, or one valid at no pixel: the neighbour contributes nothing to that
  component, and is no frame of its window (whose radius is then that of the frames
  left, `NLMeansParams.radius_for`).
Pixels whose motion is invalid, occluded or leaves the image contribute nothing.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numba import njit, prange

from services.flow.inputs import RESIDUAL, RenderFrame
from services.flow.warp import bilinear, bilinear_taps, bilinear_variance, warp
from services.filter.nlmeans import PackedWindow, group_starts, inverse_feature_norm, pack_into
from services.filter.variance import centre_variance


@dataclass
class PreparedFrame:
    """A render frame with its features already prefiltered."""

    t: int
    render: RenderFrame
    features: dict[str, np.ndarray]
    feature_variances: dict[str, np.ndarray]
    feature_gradients: dict[str, np.ndarray]  # ‖∇f‖², shared by every component of the frame

    @cached_property
    def feature_stack(self) -> tuple[np.ndarray, np.ndarray, dict[str, int]]:
        """Every feature's channels side by side (H, W, P), their variances likewise,
        and each feature's first channel: what each component's warp of this frame
        reads, stacked once per frame rather than once per component."""
        first, channel = {}, 0
        for name, feature in self.features.items():
            first[name] = channel
            channel += feature.shape[-1]
        stack = lambda arrays: (np.ascontiguousarray(np.concatenate(arrays, axis=-1), np.float32) if arrays else
                                np.zeros(self.render.shape + (0,), np.float32))
        return stack(list(self.features.values())), stack(list(self.feature_variances.values())), first

    @cached_property
    def constant_features(self) -> dict[str, bool]:
        """Whether each feature has one value over the whole frame."""
        return {name: bool(np.all(feature == feature.flat[0])) for name, feature in self.features.items()}


@dataclass
class Motion:
    vectors: np.ndarray  # (H, W, 2), pixels, from frame t to the neighbour
    valid: np.ndarray  # (H, W)
    source: str  # "flow" or "render"


@dataclass
class Neighbour:
    """A neighbouring frame as one component's window takes it: that component's
    signal there (value, variance; not yet warped), the frame and the motion to it."""

    value: np.ndarray
    variance: np.ndarray
    frame: PreparedFrame
    motion: Motion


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


@njit(parallel=True, nogil=True, fastmath=False, cache=True)
def _warp_into(values, variances, valid, features, feature_variances, value, variance, feature_stack,
               feature_variance_stack, stack_first, group_start, motion, motion_valid, pad):
    """One frame of a packed window (nlmeans.PackedWindow: values (C, H + 2 pad,
    W + 2 pad), variances, valid, features (P, ...), feature_variances (F, ...)) <- a
    neighbour's signal (value, variance (H, W, C)) and features (the stacks of
    `PreparedFrame.feature_stack`, feature j's channels from stack_first[j]) sampled
    at p + motion(p), the variances as Σ w² Var. One pass shares the bilinear taps of
    every layer and writes the kernel's layout straight away; a pad pixel is the
    warp at the nearest pixel of the image, as the edge replicated."""
    height, width, channels = value.shape
    groups = group_start.shape[0] - 1
    zero = np.float32(0.0)
    for yp in prange(height + 2 * pad):
        y = min(max(yp - pad, 0), height - 1)
        for xp in range(width + 2 * pad):
            x = min(max(xp - pad, 0), width - 1)
            y0, y1, x0, x1, w00, w01, w10, w11, inside = bilinear_taps(motion, y, x, height, width)
            for c in range(channels):
                values[c, yp, xp] = bilinear(value, c, y0, y1, x0, x1, w00, w01, w10, w11)
                variances[c, yp, xp] = max(bilinear_variance(variance, c, y0, y1, x0, x1, w00, w01, w10, w11), zero)
            for j in range(groups):
                total = zero
                for k in range(group_start[j + 1] - group_start[j]):
                    source = stack_first[j] + k
                    features[group_start[j] + k, yp, xp] = bilinear(feature_stack, source, y0, y1, x0, x1,
                                                                    w00, w01, w10, w11)
                    total += max(bilinear_variance(feature_variance_stack, source, y0, y1, x0, x1,
                                                   w00, w01, w10, w11), zero)
                feature_variances[j, yp, xp] = total
            in_image = pad <= yp < pad + height and pad <= xp < pad + width
            valid[yp, xp] = np.float32(1.0) if in_image and inside and motion_valid[y, x] > 0 else zero


class WindowPacker:
    """The windows of frame t's components, packed for the kernel (nlmeans.PackedWindow)
    into buffers they share: window[0] holds the centres with valid 0, window[1] frame
    t's candidates, then the neighbours warped to t. What is the same for every
    component of one prepared frame t is packed once, when the buffers are made for
    it: its features, their variances and inverse norms, in windows 0 and 1, and their
    valid planes. A component then packs its signal and warps its neighbours into the
    rest, over the previous component's; a window lives until the next `pack`. Frame
    t prepared with other features (`stage.keeps_exact_features`) makes the buffers
    anew, in the place of the old ones."""

    def __init__(self, neighbour_frames: int, feature_names: list[str], k_f: float, tau: float,
                 feature_variance_scale: float):
        self.slots = 2 + neighbour_frames
        self.feature_names = feature_names
        self.k_f, self.tau, self.feature_variance_scale = k_f, tau, feature_variance_scale
        self._centre: PreparedFrame | None = None
        self._key: tuple | None = None
        self._buffers: PackedWindow | None = None

    def compared_features(self, centre: PreparedFrame, neighbours: list[Neighbour]) -> list[str]:
        """The features the window compares: a feature with one value over the whole
        window has Φ_j² ≤ 0 everywhere, which never raises max(max(0, d_c²), Φ²), so
        leaving it out changes no weight. Frame t decides for most; a feature constant
        there is warped from each neighbour to see whether it stays so."""
        def constant_in(name: str, neighbour: Neighbour) -> bool:
            warped, _ = warp(neighbour.frame.features[name], neighbour.motion.vectors)
            return bool(np.all(warped == centre.features[name].flat[0]))
        return [n for n in self.feature_names
                if not (centre.constant_features[n] and all(constant_in(n, nb) for nb in neighbours))]

    def _buffers_for(self, centre: PreparedFrame, channels: int, names: list[str], pad: int) -> PackedWindow:
        key = (channels, tuple(names), pad)
        if key == self._key and centre is self._centre:
            return self._buffers
        self._buffers = None  # the old buffers go before the new ones are made
        height, width = centre.render.shape
        padded = (height + 2 * pad, width + 2 * pad)
        values = np.empty((self.slots, channels) + padded, np.float32)
        variances = np.empty_like(values)
        valid = np.zeros((self.slots,) + padded, np.float32)
        valid[1, pad:pad + height, pad:pad + width] = 1.0
        sizes = [centre.features[n].shape[-1] for n in names]
        group_start = group_starts(sizes)
        if names:
            features = np.empty((self.slots, int(group_start[-1])) + padded, np.float32)
            feature_variances = np.empty((self.slots, len(names)) + padded, np.float32)
            for j, name in enumerate(names):
                pack_into(features[0, group_start[j]:group_start[j + 1]],
                          np.asarray(centre.features[name], np.float32), pad, False)
                pack_into(feature_variances[0, j:j + 1], np.asarray(centre.feature_variances[name], np.float32),
                          pad, True)
            features[1] = features[0]
            feature_variances[1] = feature_variances[0]
            inv_feature_norm = inverse_feature_norm(np.stack([centre.feature_gradients[n] for n in names]),
                                                    feature_variances[0, :, pad:pad + height, pad:pad + width],
                                                    self.k_f, self.tau, self.feature_variance_scale)
        else:
            features = np.zeros((self.slots, 0) + padded, np.float32)
            feature_variances = features
            inv_feature_norm = np.zeros((0, 1, 1), np.float32)
        self._buffers = PackedWindow(values, variances, valid, features, feature_variances, group_start,
                                     inv_feature_norm, height, width, pad)
        self._centre, self._key = centre, key
        return self._buffers

    def pack(self, centre: PreparedFrame, value: np.ndarray, variance: np.ndarray, pooled: np.ndarray,
             neighbours: list[Neighbour], pad: int, without_features: np.ndarray | None = None) -> PackedWindow:
        """A component's window: frame t (`centre`: its features) and its signal there
        (value, its own variance and its pooled variance, `variance.py`) as centres
        and as candidates, then each neighbour warped to t. Centres where
        `without_features` (H, W) is set are weighed by colour alone (their 1 / ‖∇f‖²
        terms 0, so every Φ_j² is 0)."""
        names = self.compared_features(centre, neighbours)
        buffers = self._buffers_for(centre, value.shape[-1], names, pad)
        frames = 2 + len(neighbours)
        pack_into(buffers.values[0], np.asarray(value, np.float32), pad, False)
        buffers.values[1] = buffers.values[0]
        # The centres' variance made in place from the packed planes (the pad is copies
        # of pixels, so it is the same), not in a new (H, W, C) array packed afterwards.
        pack_into(buffers.variances[0], np.asarray(variance, np.float32), pad, False)
        pack_into(buffers.variances[1], np.asarray(pooled, np.float32), pad, False)  # ≥ 0 already
        centre_variance(buffers.variances[0], buffers.variances[1], out=buffers.variances[0])
        group_start = buffers.group_start
        for slot, neighbour in enumerate(neighbours, start=2):
            feature_stack, feature_variance_stack, first = neighbour.frame.feature_stack
            stack_first = np.array([first[n] for n in names], np.int64)
            _warp_into(buffers.values[slot], buffers.variances[slot], buffers.valid[slot], buffers.features[slot],
                       buffers.feature_variances[slot], np.ascontiguousarray(neighbour.value, np.float32),
                       np.ascontiguousarray(neighbour.variance, np.float32), feature_stack, feature_variance_stack,
                       stack_first, group_start, np.ascontiguousarray(neighbour.motion.vectors, np.float32),
                       np.ascontiguousarray(neighbour.motion.valid, np.float32), pad)
        inv_feature_norm = buffers.inv_feature_norm
        if without_features is not None and names and np.any(without_features):
            inv_feature_norm = np.where(without_features, np.float32(0), inv_feature_norm)
        return PackedWindow(buffers.values[:frames], buffers.variances[:frames], buffers.valid[:frames],
                            buffers.features[:frames], buffers.feature_variances[:frames], group_start,
                            inv_feature_norm, buffers.height, buffers.width, pad, centres_as_candidates=1)
