"""What does this scene require? Model only the components a scene can produce.

Before rendering, the scene's BSDF lobes (their Heckbert symbols), its emitters and
its animation decide which components of the job's light-path automaton can ever
receive a path. The test is on the automaton, not on names: the alphabet is the union
of the scene's lobe symbols, and a component is kept iff some path over that alphabet
that can actually reach a light ends in it (`ComponentAutomaton.example_path`). A path
reaches a light either by hitting an emitter — area lights and environment maps can
be hit, delta lights (point, spot, directional) cannot — or by next-event estimation
from its last vertex, which a delta lobe (smooth mirror, smooth glass) cannot do.

This is conservative in geometry (a glass ball hidden behind a wall still keeps
`transmission`) but exact in the automaton: a dropped component is one that no path
of this scene can ever reach, so dropping it changes no pixel and the kept components
still sum to the full image. Residual is always kept, since it is what makes the
components sum to colour; the analysis says whether it can be non-zero.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field

from services.mitsuba_env import mitsuba
from services.render.lobes import classify_bsdf, scene_bsdfs
from services.render.lpe import LIGHT, RESIDUAL, SYMBOLS, ComponentAutomaton, restrict
from services.settings import get_settings

mi = mitsuba()

NULL_SYMBOL = "N"  # a pass-through lobe (mask, thin glass straight through): no vertex
LOBE_KINDS = {"D": "diffuse", "R": "reflective specular/glossy", "T": "transmissive"}


@dataclass
class SceneAnalysis:
    """The components a scene's render models, and why."""

    components: list[str]               # kept, in the automaton's order, residual last
    dropped: dict[str, str]             # name -> why the scene cannot produce it
    reasons: dict[str, str]             # name -> why it is kept
    alphabet: list[str]                 # scattering symbols of the scene's lobes
    nee_symbols: list[str]              # symbols of lobes that next-event estimation can evaluate
    emitters: list[dict]                # {"id", "type", "hittable"} per emitter
    bsdfs: dict[str, list[str]]         # BSDF (id, or id@shape where ids repeat) -> symbol per lobe
    first_vertex: dict[str, list[str]]  # kept component -> first letters after E ("L": emitter seen directly)
    diffuse_components: list[str]       # every path starts ED: colour = albedo x irradiance
    specular_components: list[str]      # every path starts ER or ET: path-space motion
    emission_components: list[str]      # only EL: the directly seen emitter
    residual_nonzero: bool              # can any path of this scene end in residual?
    needs_motion: bool                  # the scene moves between frames
    needs_path_space_motion: bool       # it moves and some specular component is kept
    max_depth: int | None               # Mitsuba max_depth the analysis assumed (None: unbounded)
    hide_emitters: bool
    automaton: ComponentAutomaton = field(repr=False, compare=False)  # restricted to `components`

    def to_dict(self) -> dict:
        report = asdict(self)
        del report["automaton"]
        report["expressions"] = dict(zip(self.automaton.names, self.automaton.expressions))
        return report

    def to_json(self, indent: int | None = 2) -> str:
        return json.dumps(self.to_dict(), indent=indent)


@dataclass(frozen=True)
class _ScenePaths:
    """What the scene offers to paths: the constraints `example_path` takes."""
    alphabet: set[str]
    nee_symbols: set[str]
    light_reachable: bool
    max_vertices: int | None
    hide_emitters: bool


def _scene_of(loaded):
    scene = getattr(loaded, "scene", loaded)
    if not isinstance(scene, mi.Scene):
        raise TypeError(f"analyze_scene needs a LoadedScene or a mitsuba Scene, not {type(loaded).__name__}")
    return scene


def _emitter_summary(scene) -> list[dict]:
    return [{"id": emitter.id(), "type": emitter.class_name(),
             "hittable": not mi.has_flag(emitter.flags(), mi.EmitterFlags.Delta)}
            for emitter in scene.emitters()]


def _lobes_of_scene(scene, lobe_symbols, threshold):
    """(summary key -> symbols, alphabet, NEE-capable symbols) over the scene's BSDFs."""
    bsdfs = scene_bsdfs(scene)
    id_uses: dict[str, list[str]] = {}
    for bsdf, shapes in bsdfs:
        id_uses.setdefault(bsdf.id(), []).extend(shapes)
    summary: dict[str, list[str]] = {}
    alphabet: set[str] = set()
    nee: set[str] = set()
    for bsdf, shapes in bsdfs:
        shared_id = sum(other.id() == bsdf.id() for other, _ in bsdfs) > 1
        if lobe_symbols is None:
            symbols = classify_bsdf(bsdf, threshold)
        else:
            if shared_id:
                raise ValueError(
                    f"BSDF id {bsdf.id()!r} names several different BSDFs (shapes {', '.join(id_uses[bsdf.id()])}); "
                    "lobe symbols keyed by id cannot tell them apart: give each BSDF its own id, "
                    "or pass lobe_symbols=None to classify each BSDF itself")
            if bsdf.id() not in lobe_symbols:
                raise ValueError(f"no lobe symbols for BSDF {bsdf.id()!r} (shapes {', '.join(shapes)})")
            symbols = tuple(lobe_symbols[bsdf.id()])
        if len(symbols) != bsdf.component_count():
            raise ValueError(f"BSDF {bsdf.id()!r} has {bsdf.component_count()} lobes but {len(symbols)} symbols {symbols}")
        unknown = set(symbols) - set(SYMBOLS) - {NULL_SYMBOL}
        if unknown:
            raise ValueError(f"BSDF {bsdf.id()!r}: lobe symbols {sorted(unknown)} are not D, R, T or N")
        for lobe, symbol in enumerate(symbols):
            if symbol == NULL_SYMBOL:
                continue
            alphabet.add(symbol)
            # next-event estimation evaluates the lobe towards a sampled light: only a
            # smooth (diffuse or glossy) lobe has a non-zero value there
            if mi.has_flag(bsdf.flags(lobe), mi.BSDFFlags.Smooth):
                nee.add(symbol)
        key = bsdf.id() if not shared_id else f"{bsdf.id() or '<unnamed>'}@{shapes[0]}"
        summary[key] = list(symbols)
    return summary, alphabet, nee


def _symbols_text(symbols) -> str:
    return ", ".join(s for s in SYMBOLS if s in symbols) or "none"


def _why_dropped(automaton: ComponentAutomaton, name: str, paths: _ScenePaths, emitters: list[dict],
                 max_depth: int | None) -> str:
    """Loosen the scene's constraints one at a time; the first that matters is the reason."""
    expression = automaton.expressions[automaton.index(name)]
    if automaton.example_path(name, set(SYMBOLS)) is None:
        # the residual's expression is empty: it is every path no other component takes
        paths_of = f"every path of {expression}" if expression else "every path"
        return f"{paths_of} is taken by an earlier component (first match wins)"
    if not emitters:
        return "the scene has no emitter, so no path reaches a light"
    if automaton.example_path(name, paths.alphabet) is None:
        missing = [s for s in SYMBOLS if s not in paths.alphabet]
        enabling = [s for s in missing if automaton.example_path(name, paths.alphabet | {s}) is not None]
        kinds = " or ".join(LOBE_KINDS[s] for s in enabling) if enabling else " and ".join(LOBE_KINDS[s] for s in missing)
        return f"no {kinds} BSDF (lobes seen: {_symbols_text(paths.alphabet)})"
    if automaton.example_path(name, paths.alphabet, paths.light_reachable, paths.nee_symbols) is None:
        delta_lights = ", ".join(sorted({e["type"] for e in emitters}))  # every light is delta here
        if automaton.example_path(name, paths.alphabet, paths.light_reachable) is not None:
            return (f"its paths reach the light from a delta lobe (smooth mirror or glass), which cannot face a "
                    f"delta light ({delta_lights}); lobes next-event estimation can evaluate: "
                    f"{_symbols_text(paths.nee_symbols)}")
        return (f"needs an emitter a path can hit (area light, environment map); the scene's lights "
                f"({delta_lights}) are reached only by next-event estimation")
    shortest = automaton.example_path(name, paths.alphabet, paths.light_reachable, paths.nee_symbols,
                                      hide_emitters=paths.hide_emitters)
    if shortest is None:
        return "the integrator hides directly seen emitters (hide_emitters)"
    return (f"max_depth {max_depth} allows at most {paths.max_vertices} scattering vertices; "
            f"its shortest path here is {shortest} ({len(shortest) - 2})")


def _why_kept(example: str, paths: _ScenePaths, emitters: list[dict]) -> str:
    lights = ", ".join(sorted({e["type"] for e in emitters}))
    return f"a path such as {example} is possible (lobes seen: {_symbols_text(paths.alphabet)}; lights: {lights})"


def analyze_scene(loaded, automaton: ComponentAutomaton, lobe_symbols: dict[str, tuple[str, ...]] | None = None,
                  *, moving: bool, max_depth: int | None = None, hide_emitters: bool | None = None,
                  glossy_threshold: float | None = None) -> SceneAnalysis:
    """Which of `automaton`'s components this scene can produce, and why.

    `loaded`: a LoadedScene (its `.scene` is used) or a mitsuba Scene.
    `lobe_symbols`: BSDF id -> symbol per lobe (`lobes.classify_scene_lobes`); None
    classifies each BSDF here with `glossy_threshold` (default from settings), which
    also works where several BSDFs share an id (inline BSDFs of `mi.load_dict`).
    `max_depth`, `hide_emitters`: the integrator's settings as Mitsuba reads them
    (max_depth -1: unbounded); None takes them from a LoadedScene's
    `integrator_settings`, or unbounded / False for a bare mitsuba Scene.
    """
    scene = _scene_of(loaded)
    integrator_settings = getattr(loaded, "integrator_settings", {})
    if max_depth is None:
        max_depth = integrator_settings.get("max_depth")
    if hide_emitters is None:
        hide_emitters = bool(integrator_settings.get("hide_emitters", False))
    if max_depth is not None and max_depth != -1 and max_depth < 1:
        raise ValueError(f"max_depth {max_depth}: use -1 for unbounded or at least 1 (1 shows only emitters)")
    unbounded = max_depth is None or max_depth == -1
    threshold = get_settings().glossy_threshold if glossy_threshold is None else glossy_threshold
    bsdf_summary, alphabet, nee_symbols = _lobes_of_scene(scene, lobe_symbols, threshold)
    emitters = _emitter_summary(scene)
    paths = _ScenePaths(alphabet=alphabet, nee_symbols=nee_symbols,
                        light_reachable=any(e["hittable"] for e in emitters),
                        max_vertices=None if unbounded else max_depth - 1, hide_emitters=hide_emitters)

    kept, dropped, reasons = [], {}, {}
    residual_nonzero = False
    for name in automaton.names:
        example = None
        if emitters:
            example = automaton.example_path(name, paths.alphabet, paths.light_reachable, paths.nee_symbols,
                                             paths.max_vertices, paths.hide_emitters)
        if example is not None:
            kept.append(name)
            reasons[name] = _why_kept(example, paths, emitters)
            residual_nonzero |= name == RESIDUAL
        elif name == RESIDUAL:
            kept.append(name)
            reasons[name] = ("kept so the components sum to colour, though no path of this scene reaches it ("
                             + _why_dropped(automaton, name, paths, emitters, None if unbounded else max_depth) + ")")
        else:
            dropped[name] = _why_dropped(automaton, name, paths, emitters, None if unbounded else max_depth)

    restricted = restrict(automaton, kept)
    emitter_seen_directly = paths.light_reachable and not hide_emitters
    first_vertex = {name: [s for s in SYMBOLS + (LIGHT,) if s in restricted.first_symbols(name, alphabet)
                           and (s != LIGHT or emitter_seen_directly)]
                    for name in kept}
    user_kept = [name for name in kept if name != RESIDUAL]
    specular = [n for n in user_kept if first_vertex[n] and set(first_vertex[n]) <= {"R", "T"}]
    return SceneAnalysis(
        components=kept,
        dropped=dropped,
        reasons=reasons,
        alphabet=[s for s in SYMBOLS if s in alphabet],
        nee_symbols=[s for s in SYMBOLS if s in nee_symbols],
        emitters=emitters,
        bsdfs=bsdf_summary,
        first_vertex=first_vertex,
        diffuse_components=[n for n in user_kept if first_vertex[n] == ["D"]],
        specular_components=specular,
        emission_components=[n for n in user_kept if first_vertex[n] == [LIGHT]],
        residual_nonzero=residual_nonzero,
        needs_motion=bool(moving),
        needs_path_space_motion=bool(moving) and bool(specular),
        max_depth=None if unbounded else max_depth,
        hide_emitters=hide_emitters,
        automaton=restricted,
    )
