"""The render EXR as the flow and filter stages read it (DESIGN.md, "Frame file").

A frame names its components (attribute `components`, `residual` last), which of
them are diffuse (`diffuse_components`) and which are the emitters seen directly
(`emission_components`, optional); a diffuse component is also stored as albedo ×
irradiance. Motion layers are optional: a render without path-space motion
simply has no `<c>.motion`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.store.exr import read_exr

RESIDUAL = "residual"


def _names(attributes: dict[str, str], key: str) -> list[str]:
    return [name.strip() for name in attributes.get(key, "").split(",") if name.strip()]


@dataclass
class RenderFrame:
    path: Path
    layers: dict[str, np.ndarray]
    attributes: dict[str, str]
    components: list[str]
    diffuse_components: list[str]
    emission_components: list[str]

    @classmethod
    def read(cls, path: Path) -> "RenderFrame":
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"render frame {path} does not exist")
        layers, attributes = read_exr(path)
        return cls.from_layers(layers, attributes, path)

    @classmethod
    def from_layers(cls, layers: dict[str, np.ndarray], attributes: dict[str, str],
                    path: Path = Path("<memory>")) -> "RenderFrame":
        components = _names(attributes, "components")
        if not components:
            raise ValueError(f"{path}: the attribute 'components' is missing or empty")
        diffuse, emission = _names(attributes, "diffuse_components"), _names(attributes, "emission_components")
        for key, names in (("diffuse_components", diffuse), ("emission_components", emission)):
            unknown = [c for c in names if c not in components]
            if unknown:
                raise ValueError(f"{path}: {key} {unknown} are not among components {components}")
        required = ["color"]
        for c in components:
            required += [c, f"{c}.var"]
        for c in diffuse:
            required += [f"{c}.albedo", f"{c}.irradiance", f"{c}.irradiance.var"]
        missing = [name for name in required if name not in layers]
        if missing:
            raise ValueError(f"{path}: layers {missing} are missing")
        spp = attributes.get("spp")
        if spp not in (None, "") and not (str(spp).isdigit() and int(spp) >= 1):
            raise ValueError(f"{path}: the attribute 'spp' is {spp!r}, not a whole number of samples of 1 or more")
        return cls(path, layers, attributes, components, diffuse, emission)

    @property
    def shape(self) -> tuple[int, int]:
        return self.layers["color"].shape[:2]

    @property
    def spp(self) -> int:
        """The render's samples per pixel; 1 where a file does not say."""
        return int(self.attributes.get("spp") or 1)

    @property
    def variance_is_spread(self) -> bool:
        """Whether the components' variance is each pixel's 3x3 spread rather than a
        sample variance: at 1 spp a pixel has none (render/stage.variance_of_mean)."""
        return self.spp == 1

    def is_diffuse(self, component: str) -> bool:
        return component in self.diffuse_components

    def albedo_to_multiply(self, component: str) -> np.ndarray:
        """What a diffuse component's filtered irradiance is multiplied back by: the
        frame's `primary_albedo`, from more samples than a render of few spp has
        (render/stage.PRIMARY_PASS_SPP), else the component's own albedo; and the own one
        where the pass found none, but the render's samples did (a diffuse edge
        its rays missed, or a pixel whose component is not 0 however dark)."""
        own = self.layers[f"{component}.albedo"]
        primary = self.layers.get("primary_albedo")
        return own if primary is None else np.where(primary > 0, primary, own)

    def emission_with_primary_pass(self, component: str) -> np.ndarray | None:
        """An emission component from the render's samples and the primary pass's
        (`primary_emission`, render/stage.primary_pass_spp) together: the mean of
        both, weighed by their samples, since each is an unbiased estimate of the same
        emitter seen directly. None where the frame holds no pass or the component is
        no emission."""
        from_pass = self.layers.get("primary_emission")
        pass_spp = int(self.attributes.get("primary_pass_spp", 0))
        if component not in self.emission_components or from_pass is None or pass_spp < 1:
            return None
        return (pass_spp * from_pass + self.spp * self.layers[component]) / np.float32(pass_spp + self.spp)

    def filtered_signal(self, component: str) -> tuple[np.ndarray, np.ndarray]:
        """What the flow and the filter work on: the irradiance of a diffuse
        component (smooth; the albedo texture is multiplied back afterwards), the
        component itself otherwise. Returns (value, variance of the mean)."""
        if self.is_diffuse(component):
            return self.layers[f"{component}.irradiance"], self.layers[f"{component}.irradiance.var"]
        return self.layers[component], self.layers[f"{component}.var"]

    def motion(self, component: str, direction: str) -> tuple[np.ndarray, np.ndarray] | None:
        """The renderer's motion of `component` to frame t+1 ('next') or t-1 ('prev')
        and its validity mask, or None when the render carries no such motion."""
        suffix = {"next": "motion", "prev": "motion_prev"}[direction]
        vectors = self.layers.get(f"{component}.{suffix}")
        if vectors is None:
            return None
        valid = self.layers.get(f"{component}.{suffix}_valid")
        if valid is None:
            valid = np.ones(vectors.shape[:2] + (1,), np.float32)
        return vectors, valid[..., 0]

    def flowed_components(self) -> list[str]:
        """The components the flow stage estimates image motion for: the irradiance
        of every diffuse component and the residual (seed-notes §3), plus any other
        component for which the render has no motion of its own (reflection and
        transmission before path-space motion exists): the apparent motion of that
        very image is a sounder stand-in than the motion of some other component."""
        return [c for c in self.components
                if self.is_diffuse(c) or c == RESIDUAL or f"{c}.motion" not in self.layers]
