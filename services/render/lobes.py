"""Lobe classification: which Heckbert symbol each BSDF lobe emits.

A diffuse lobe is D. A delta or glossy lobe is R (reflection) or T (transmission)
when its roughness is below the threshold (seed-notes §1: Beckmann alpha < 0.1),
otherwise it behaves like a diffuse lobe and is D. A null lobe (mask, the straight
pass-through of a thin dielectric) is no scattering event and emits no symbol (N).

Roughness is read from the BSDF's parameters (`mi.traverse`): `alpha`, `alpha_u`,
`alpha_v` (microfacet models, taken as the Beckmann-scale alpha whichever
distribution the plugin uses) or `roughness` (principled, alpha = roughness²). A
textured roughness counts by its mean. A BSDF that nests several rough children
(blendbsdf of two rough conductors) uses the smallest alpha for all of its glossy
lobes: the conservative choice, since treating a glossy lobe as specular only costs
a path-space motion estimate, while the reverse would blur a mirror image.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.mitsuba_env import mitsuba

mi = mitsuba()

SYMBOL_IDS = {"D": 0, "R": 1, "T": 2, "N": 3}
NULL = SYMBOL_IDS["N"]


def bsdf_roughness(bsdf) -> float | None:
    """Smallest microfacet alpha among the BSDF's parameters, or None if it has none."""
    alphas = []
    for key, value in mi.traverse(bsdf).items():
        names = [part for part in key.split(".") if part not in ("value", "data")]
        leaf = names[-1] if names else ""
        if leaf in ("alpha", "alpha_u", "alpha_v", "roughness"):
            mean = float(np.mean(np.asarray(value, dtype=np.float64)))
            alphas.append(mean * mean if leaf == "roughness" else mean)
    return min(alphas) if alphas else None


def classify_bsdf(bsdf, threshold: float) -> tuple[str, ...]:
    """The symbol of each lobe (component) of `bsdf`, in component order."""
    flags = mi.BSDFFlags
    alpha = bsdf_roughness(bsdf)
    symbols = []
    for k in range(bsdf.component_count()):
        lobe = int(bsdf.flags(k))

        def has(flag):
            return bool(lobe & int(flag))

        if has(flags.Null):
            symbols.append("N")
        elif has(flags.Diffuse):
            symbols.append("D")
        elif has(flags.Glossy) and (alpha is None or alpha >= threshold):
            symbols.append("D")
        elif has(flags.Transmission):
            symbols.append("T")
        else:
            symbols.append("R")
    return tuple(symbols)


def scene_bsdfs(scene) -> list:
    """Every distinct BSDF attached to a shape of the scene."""
    seen, bsdfs = set(), []
    for shape in scene.shapes():
        bsdf = shape.bsdf()
        if bsdf is not None and registry_id(bsdf) not in seen:
            seen.add(registry_id(bsdf))
            bsdfs.append(bsdf)
    return bsdfs


def registry_id(bsdf) -> int:
    """Dr.Jit's instance id of a BSDF: the value a vectorised `BSDFPtr` holds."""
    import drjit as dr

    return int(dr.reinterpret_array(mi.UInt32, mi.BSDFPtr(bsdf))[0])


def classify_scene_lobes(scene, threshold: float) -> dict[str, tuple[str, ...]]:
    """BSDF id (the XML id, or Mitsuba's generated one) -> symbol per lobe."""
    return {bsdf.id(): classify_bsdf(bsdf, threshold) for bsdf in scene_bsdfs(scene)}


@dataclass(frozen=True)
class LobeTable:
    """The classification as flat tables indexed by a BSDF's registry id, for gathers
    inside the integrator's loop.

    symbol[rid * lobes + k]  symbol id of lobe k (N beyond a BSDF's last lobe)
    has_diffuse[rid]         1 if the BSDF has a D lobe: a non-specular vertex
    smooth_symbol[rid]       symbol of the BSDF's one non-delta lobe, used for
                             next-event estimation when no BSDF has several
    """

    lobes: int
    symbol: np.ndarray
    has_diffuse: np.ndarray
    smooth_symbol: np.ndarray
    several_smooth_lobes: bool

    @classmethod
    def build(cls, scene, threshold: float) -> "LobeTable":
        bsdfs = scene_bsdfs(scene)
        size = 1 + max((registry_id(b) for b in bsdfs), default=0)
        lobes = max((b.component_count() for b in bsdfs), default=1)
        symbol = np.full(size * lobes, NULL, dtype=np.uint32)
        has_diffuse = np.zeros(size, dtype=np.uint32)
        smooth_symbol = np.full(size, NULL, dtype=np.uint32)
        several = False
        for bsdf in bsdfs:
            rid, symbols = registry_id(bsdf), classify_bsdf(bsdf, threshold)
            symbol[rid * lobes : rid * lobes + len(symbols)] = [SYMBOL_IDS[s] for s in symbols]
            has_diffuse[rid] = "D" in symbols
            smooth = [k for k in range(bsdf.component_count()) if int(bsdf.flags(k)) & int(mi.BSDFFlags.Smooth)]
            several |= len(smooth) > 1
            if smooth:
                smooth_symbol[rid] = SYMBOL_IDS[symbols[smooth[0]]]
        return cls(lobes, symbol, has_diffuse, smooth_symbol, several)
