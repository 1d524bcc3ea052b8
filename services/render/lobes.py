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


def glossy_counts_as_diffuse(bsdf, threshold: float) -> bool:
    """Whether the BSDF's glossy lobes are too rough to be R/T (or of unknown roughness)."""
    alpha = bsdf_roughness(bsdf)
    return alpha is None or alpha >= threshold


def symbol_of_flags(flags: int, glossy_as_diffuse: bool) -> str:
    """The symbol of a lobe, or of a sampled event, with these BSDFFlags. The
    integrator's `_sampled_symbol` makes the same choice inside the kernel."""
    def has(flag) -> bool:
        return bool(flags & int(flag))

    if has(mi.BSDFFlags.Null):
        return "N"
    if has(mi.BSDFFlags.Diffuse) or (has(mi.BSDFFlags.Glossy) and glossy_as_diffuse):
        return "D"
    return "T" if has(mi.BSDFFlags.Transmission) else "R"


def lobe_symbols(bsdf, glossy_as_diffuse: bool) -> tuple[str, ...]:
    """The symbol of each lobe (component) of `bsdf`, in component order."""
    return tuple(symbol_of_flags(int(bsdf.flags(k)), glossy_as_diffuse) for k in range(bsdf.component_count()))


def classify_bsdf(bsdf, threshold: float) -> tuple[str, ...]:
    """`lobe_symbols` of `bsdf`, its glossy lobes judged by their roughness."""
    return lobe_symbols(bsdf, glossy_counts_as_diffuse(bsdf, threshold))


def scene_bsdfs(scene) -> list[tuple[object, list[str]]]:
    """Every distinct BSDF attached to a shape of the scene, with the ids of the
    shapes that use it, in the order the scene first uses them."""
    by_registry: dict[int, tuple[object, list[str]]] = {}
    for shape in scene.shapes():
        bsdf = shape.bsdf()
        if bsdf is not None:
            by_registry.setdefault(registry_id(bsdf), (bsdf, []))[1].append(shape.id())
    return list(by_registry.values())


# Where `evaluates_by_component` evaluates each BSDF: light arriving from above the
# surface and leaving on either side, so that reflection and transmission lobes both count.
_PROBE_WI = (0.3, 0.1, 1.0)
_PROBE_WO = ((-0.4, 0.2, 1.0), (0.5, -0.3, 0.6), (0.1, 0.7, 0.4), (-0.2, -0.1, -1.0), (0.6, 0.2, -0.5))


def evaluates_by_component(bsdfs: list) -> list[bool]:
    """For each BSDF, whether `eval` with `ctx.component = k` gives lobe k's share
    alone, so that its lobes' values sum to the whole: next-event estimation splits a
    BSDF's value by lobe on that. Not every plugin honours the component (principled
    and principledthin return the whole value for every k, and split by lobe their
    light was counted once per lobe). One vectorised call per lobe index for all of
    them, at a few directions."""
    import drjit as dr

    if not bsdfs:
        return []
    lanes = len(_PROBE_WO)
    pointers = dr.reinterpret_array(mi.BSDFPtr, mi.UInt32(np.repeat([registry_id(b) for b in bsdfs], lanes)))
    si = dr.zeros(mi.SurfaceInteraction3f, len(bsdfs) * lanes)
    si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
    si.n = mi.Vector3f(0, 0, 1)
    si.wi = dr.normalize(mi.Vector3f(*_PROBE_WI))
    si.uv = mi.Point2f(0.5, 0.5)
    si.t = 1.0
    directions = np.tile(np.array(_PROBE_WO, np.float32), (len(bsdfs), 1))
    wo = dr.normalize(mi.Vector3f(directions[:, 0], directions[:, 1], directions[:, 2]))
    whole = np.array(pointers.eval(mi.BSDFContext(), si, wo, True), np.float64)
    parts = np.zeros_like(whole)
    for k in range(max(b.component_count() for b in bsdfs)):
        context = mi.BSDFContext()
        context.component = k
        parts += np.array(pointers.eval(context, si, wo, True), np.float64)
    whole, parts = whole.reshape(-1, len(bsdfs), lanes), parts.reshape(-1, len(bsdfs), lanes)
    error = np.abs(parts - whole).max(axis=(0, 2))
    return [bool(e <= 1e-4 * m + 1e-7) for e, m in zip(error, np.abs(whole).max(axis=(0, 2)))]


def registry_id(bsdf) -> int:
    """Dr.Jit's instance id of a BSDF: the value a vectorised `BSDFPtr` holds."""
    import drjit as dr

    return int(dr.reinterpret_array(mi.UInt32, mi.BSDFPtr(bsdf))[0])


def classify_scene_lobes(scene, threshold: float) -> dict[str, tuple[str, ...]]:
    """BSDF id (the XML id, or Mitsuba's generated one) -> symbol per lobe."""
    return {bsdf.id(): classify_bsdf(bsdf, threshold) for bsdf, _ in scene_bsdfs(scene)}


@dataclass(frozen=True)
class LobeTable:
    """The classification as flat tables indexed by a BSDF's registry id, for gathers
    inside the integrator's loop.

    symbol[rid * lobes + k]  symbol id of lobe k (N beyond a BSDF's last lobe)
    has_diffuse[rid]         1 if the BSDF has a D lobe: a non-specular vertex
    glossy_as_diffuse[rid]   1 if its glossy lobes count as D: a sampled event's
                             symbol follows from this and the event's flags, since
                             a plugin's `sampled_component` need not index its lobes
                             (principled numbers them 0-3 whichever it has)
    smooth_symbol[rid]       symbol of the BSDF's first non-delta lobe, used for
                             next-event estimation when no BSDF has several, and
                             for a BSDF whose `eval` cannot be split by lobe
    by_component[rid]        1 if the BSDF's `eval` splits by lobe
                             (`evaluates_by_component`)

    `seen_through`: whether any BSDF has a null lobe, so that a camera ray may pass
    its first surface (a mask, a thin dielectric) and find what lies behind.
    """

    lobes: int
    symbol: np.ndarray
    has_diffuse: np.ndarray
    glossy_as_diffuse: np.ndarray
    smooth_symbol: np.ndarray
    by_component: np.ndarray
    several_smooth_lobes: bool
    seen_through: bool

    @classmethod
    def build(cls, scene, threshold: float) -> "LobeTable":
        bsdfs = [bsdf for bsdf, _ in scene_bsdfs(scene)]
        size = 1 + max((registry_id(b) for b in bsdfs), default=0)
        lobes = max((b.component_count() for b in bsdfs), default=1)
        symbol = np.full(size * lobes, NULL, dtype=np.uint32)
        has_diffuse = np.zeros(size, dtype=np.uint32)
        glossy_as_diffuse = np.zeros(size, dtype=np.uint32)
        smooth_symbol = np.full(size, NULL, dtype=np.uint32)
        by_component = np.ones(size, dtype=np.uint32)
        several = seen_through = False
        for bsdf in bsdfs:
            rid, as_diffuse = registry_id(bsdf), glossy_counts_as_diffuse(bsdf, threshold)
            symbols = lobe_symbols(bsdf, as_diffuse)
            symbol[rid * lobes : rid * lobes + len(symbols)] = [SYMBOL_IDS[s] for s in symbols]
            has_diffuse[rid] = "D" in symbols
            seen_through |= "N" in symbols
            glossy_as_diffuse[rid] = as_diffuse
            smooth = [k for k in range(bsdf.component_count()) if int(bsdf.flags(k)) & int(mi.BSDFFlags.Smooth)]
            several |= len(smooth) > 1
            if smooth:
                smooth_symbol[rid] = SYMBOL_IDS[symbols[smooth[0]]]
        if several:
            for bsdf, splits in zip(bsdfs, evaluates_by_component(bsdfs)):
                by_component[registry_id(bsdf)] = splits
        return cls(lobes, symbol, has_diffuse, glossy_as_diffuse, smooth_symbol, by_component, several,
                   seen_through)
