"""Synthetic images with known motion, for the flow and filter tests and benchmarks.

The texture is a sum of sinusoids, so it can be evaluated exactly at any sub-pixel
position: a shifted and rotated frame is the same function at moved coordinates, not
an interpolated copy, and the true motion is known in closed form.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class MovingTexture:
    """A point at pixel p in frame t is at R (p - c) + c + shift in frame t+1, with R
    the rotation by `rotation_deg` (clockwise on screen, y down) about the centre c."""

    height: int
    width: int
    shift: tuple[float, float] = (0.37, -0.61)
    rotation_deg: float = 0.6
    seed: int = 1
    waves: int = 60
    dynamic_range: float = 5.0  # natural-log units between the darkest and brightest

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        scales = np.geomspace(0.02, 0.6, self.waves)  # radians per pixel
        self._freq = rng.normal(0.0, 1.0, (self.waves, 2)) * scales[:, None]
        self._phase = rng.uniform(0.0, 2 * np.pi, self.waves)
        self._amp = 1.0 / np.sqrt(np.linalg.norm(self._freq, axis=1) + 0.05)
        self._colour = rng.uniform(0.3, 1.0, (3,))
        angle = np.deg2rad(self.rotation_deg)
        self._rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        self._centre = np.array([(self.width - 1) / 2, (self.height - 1) / 2])

    def _grid(self) -> np.ndarray:
        y, x = np.mgrid[0:self.height, 0:self.width].astype(np.float64)
        return np.stack([x, y], axis=-1)

    def _luminance_at(self, points: np.ndarray) -> np.ndarray:
        value = np.zeros(points.shape[:-1])
        for (fx, fy), phase, amp in zip(self._freq, self._phase, self._amp):
            value += amp * np.sin(fx * points[..., 0] + fy * points[..., 1] + phase)
        value /= self._amp.sum() / 3.0  # roughly within [-1, 1]
        return np.exp(0.5 * self.dynamic_range * value)

    def _image_at(self, points: np.ndarray) -> np.ndarray:
        return (self._luminance_at(points)[..., None] * self._colour).astype(np.float32)

    def frame(self, step: int) -> np.ndarray:
        """The HDR RGB image after `step` moves (0 is the texture as defined)."""
        points = self._grid()
        for _ in range(step):  # pull back through the inverse motion, once per step
            points = (points - self._centre - np.array(self.shift)) @ self._rotation + self._centre
        return self._image_at(points)

    def forward_motion(self) -> np.ndarray:
        """True motion from frame 0 to frame 1 at the pixels of frame 0, (H, W, 2)."""
        p = self._grid()
        moved = (p - self._centre) @ self._rotation.T + self._centre + np.array(self.shift)
        return (moved - p).astype(np.float32)

    def backward_motion(self) -> np.ndarray:
        """True motion from frame 1 to frame 0 at the pixels of frame 1."""
        p = self._grid()
        moved = (p - self._centre - np.array(self.shift)) @ self._rotation + self._centre
        return (moved - p).astype(np.float32)


def endpoint_error(flow: np.ndarray, truth: np.ndarray, border: int = 0) -> float:
    """Mean Euclidean distance between estimated and true motion, ignoring `border`
    pixels along each edge (where part of the motion leaves the image)."""
    error = np.linalg.norm(np.asarray(flow, np.float64) - truth, axis=-1)
    if border:
        error = error[border:-border, border:-border]
    return float(error.mean())


DEFAULT_COMPONENTS = ("diffuse_direct", "diffuse_indirect", "reflection", "transmission", "emission", "residual")
DIFFUSE_COMPONENTS = ("diffuse_direct", "diffuse_indirect")


@dataclass
class SyntheticScene:
    """Render frames that follow the frame-file contract, made of moving textures
    instead of a path tracer: every layer moves with the same known motion, and the
    noise is Gaussian with the variance of the mean that the frame reports, falling
    as 1/spp. `clean(step)` is the noise-free frame, the reference."""

    height: int
    width: int
    shift: tuple[float, float] = (0.8, -0.4)
    rotation_deg: float = 0.3
    relative_std: float = 0.8  # per-sample noise, relative to the signal
    components: tuple[str, ...] = DEFAULT_COMPONENTS
    diffuse: tuple[str, ...] = DIFFUSE_COMPONENTS
    with_motion: bool = False  # write <c>.motion/.motion_prev for non-diffuse components

    def _texture(self, seed: int, dynamic_range: float) -> MovingTexture:
        return MovingTexture(self.height, self.width, self.shift, self.rotation_deg, seed=seed,
                             dynamic_range=dynamic_range)

    def __post_init__(self):
        unknown = [c for c in self.diffuse if c not in self.components]
        if unknown or ("residual" in self.components and self.components[-1] != "residual"):
            raise ValueError(f"components {self.components} must include diffuse {self.diffuse}, residual last")
        # Irradiance is smooth lighting, albedo the texture, as in a real render.
        self._signal = {c: self._texture(10 + i, 2.0 if c in self.diffuse else 3.0)
                        for i, c in enumerate(self.components)}
        for c in self.diffuse:
            self._signal[c]._freq *= 0.3
        self._albedo = self._texture(99, 1.5)
        self._shape = self._texture(77, 1.0)
        self._shape._freq *= 0.2

    def clean(self, step: int) -> dict[str, np.ndarray]:
        layers: dict[str, np.ndarray] = {}
        albedo = np.clip(self._albedo.frame(step) / 4.0, 0.02, 0.95).astype(np.float32)
        total = np.zeros((self.height, self.width, 3), np.float32)
        for i, c in enumerate(self.components):
            signal = self._signal[c].frame(step) * (0.5 / (i + 1))
            if c in self.diffuse:
                layers[f"{c}.albedo"] = albedo
                layers[f"{c}.irradiance"] = signal
                layers[c] = albedo * signal
            else:
                layers[c] = signal
            total += layers[c]
        layers["color"] = total
        shape = self._shape.frame(step)[..., 0]
        gy, gx = np.gradient(np.log(shape))
        normal = np.stack([-gx * 20, -gy * 20, np.ones_like(gx)], axis=-1)
        layers["albedo"] = albedo
        layers["normal"] = (normal / np.linalg.norm(normal, axis=-1, keepdims=True)).astype(np.float32)
        layers["depth"] = (2.0 + shape[..., None]).astype(np.float32)
        layers["visibility"] = np.ones((self.height, self.width, 1), np.float32)
        return layers

    def noisy(self, step: int, spp: int, seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        """(layers, attributes) of frame `step` rendered at `spp`."""
        rng = np.random.default_rng([seed, step, spp])
        clean = self.clean(step)
        layers: dict[str, np.ndarray] = {}

        def noisy_copy(value: np.ndarray, relative_std: float) -> tuple[np.ndarray, np.ndarray]:
            variance = (relative_std * value) ** 2 / spp
            noise = rng.standard_normal(value.shape).astype(np.float32)
            return (value + np.sqrt(variance) * noise).astype(np.float32), variance.astype(np.float32)

        total = np.zeros((self.height, self.width, 3), np.float32)
        for c in self.components:
            if c in self.diffuse:
                irradiance, irradiance_var = noisy_copy(clean[f"{c}.irradiance"], self.relative_std)
                albedo = clean[f"{c}.albedo"]
                layers[f"{c}.albedo"] = albedo
                layers[f"{c}.irradiance"] = irradiance
                layers[f"{c}.irradiance.var"] = irradiance_var
                layers[c] = albedo * irradiance
                layers[f"{c}.var"] = albedo ** 2 * irradiance_var
            else:
                layers[c], layers[f"{c}.var"] = noisy_copy(clean[c], self.relative_std)
                if self.with_motion:
                    forward = self._signal[c].forward_motion()
                    backward = self._signal[c].backward_motion()  # the same map every step: also t -> t-1
                    layers[f"{c}.motion"] = forward
                    layers[f"{c}.motion_prev"] = backward
                    layers[f"{c}.motion_valid"] = np.ones((self.height, self.width, 1), np.float32)
                    layers[f"{c}.motion_prev_valid"] = np.ones((self.height, self.width, 1), np.float32)
            total += layers[c]
        layers["color"] = total
        for feature, relative_std in (("albedo", 0.05), ("normal", 0.02), ("depth", 0.01), ("visibility", 0.0)):
            layers[feature], layers[f"{feature}.var"] = noisy_copy(clean[feature], relative_std)
        attributes = {
            "components": ",".join(self.components),
            "diffuse_components": ",".join(self.diffuse),
            "spp": str(spp),
            "frame": str(step),
        }
        return layers, attributes
