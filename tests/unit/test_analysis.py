"""Scene analysis on real Mitsuba scenes (loaded, never rendered)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field

import pytest

from services.mitsuba_env import mitsuba
from services.render.lobes import classify_scene_lobes
from services.render.lpe import RESIDUAL, compile_components
from services.scene.analysis import analyze_scene

mi = mitsuba()

DEFAULT = compile_components()
AREA_LIGHT = {"type": "rectangle", "emitter": {"type": "area"}, "bsdf": {"type": "diffuse", "id": "light_back"}}
POINT_LIGHT = {"type": "point", "position": [0, 2, 0]}
# load_dict shares one object between BSDFs with equal properties (keeping the first
# one's id), so the scenes' own diffuse BSDFs differ from the light's in reflectance
WHITE = {"type": "diffuse", "id": "white", "reflectance": {"type": "rgb", "value": [0.8, 0.8, 0.8]}}


def scene(**objects):
    return mi.load_dict({"type": "scene", **objects})


def sphere(bsdf: dict, z: float = 0.0) -> dict:
    return {"type": "sphere", "center": [0, 0, z], "radius": 0.5, "bsdf": bsdf}


def analyse(mitsuba_scene, automaton=DEFAULT, moving=False, **options):
    return analyze_scene(mitsuba_scene, automaton, classify_scene_lobes(mitsuba_scene, 0.1), moving=moving, **options)


def test_diffuse_only_scene_drops_reflection_and_transmission():
    diffuse = scene(light=AREA_LIGHT, ball=sphere(WHITE))
    analysis = analyse(diffuse)
    assert analysis.components == ["diffuse_direct", "diffuse_indirect", "emission", RESIDUAL]
    assert analysis.dropped == {
        "reflection": "no reflective specular/glossy BSDF (lobes seen: D)",
        "transmission": "no transmissive BSDF (lobes seen: D)",
    }
    assert analysis.alphabet == ["D"]
    assert analysis.bsdfs == {"light_back": ["D"], "white": ["D"]}
    assert analysis.emitters == [{"id": analysis.emitters[0]["id"], "type": "AreaLight", "hittable": True}]
    assert analysis.diffuse_components == ["diffuse_direct", "diffuse_indirect"]
    assert analysis.specular_components == []
    assert analysis.emission_components == ["emission"]
    assert analysis.residual_nonzero is False
    assert analysis.reasons["diffuse_indirect"].startswith("a path such as EDDL is possible")
    assert "no path of this scene reaches it" in analysis.reasons[RESIDUAL]
    assert analysis.automaton.names == tuple(analysis.components)
    assert analysis.needs_motion is False and analysis.needs_path_space_motion is False


def test_glass_scene_keeps_transmission():
    glass = scene(light=AREA_LIGHT, floor=sphere(WHITE, z=-2),
                  ball=sphere({"type": "dielectric", "id": "glass"}))
    analysis = analyse(glass, moving=True)
    assert analysis.components == list(DEFAULT.names)
    assert analysis.dropped == {}
    assert analysis.bsdfs["glass"] == ["R", "T"]
    assert analysis.reasons["transmission"].startswith("a path such as ETDL is possible (lobes seen: D, R, T")
    assert analysis.specular_components == ["reflection", "transmission"]
    assert analysis.first_vertex[RESIDUAL] == ["R", "T"]
    assert analysis.residual_nonzero is True  # ETL: the light seen through the glass
    assert analysis.reasons[RESIDUAL].startswith("a path such as ERL is possible")
    assert analysis.needs_motion is True and analysis.needs_path_space_motion is True


def test_point_light_only_drops_emission_and_delta_lobes_cannot_face_it():
    lit = scene(lamp=POINT_LIGHT, floor=sphere(WHITE, z=-2),
                ball=sphere({"type": "dielectric", "id": "glass"}))
    analysis = analyse(lit)
    assert analysis.dropped == {"emission": "needs an emitter a path can hit (area light, environment map); "
                                            "the scene's lights (PointLight) are reached only by next-event estimation"}
    assert analysis.emitters == [{"id": "lamp", "type": "PointLight", "hittable": False}]
    assert analysis.nee_symbols == ["D"]
    assert "transmission" in analysis.components and "reflection" in analysis.components
    assert "L" not in analysis.first_vertex[RESIDUAL]
    # a light seen through smooth glass (ET+L) would need the glass lobe to face the
    # point light; what is left for residual are mixed chains ending at the diffuse floor
    assert analysis.residual_nonzero is True
    assert analysis.reasons[RESIDUAL].startswith("a path such as ERTDL is possible")
    shallow = analyse(lit, max_depth=3)
    assert shallow.residual_nonzero is False
    assert "its shortest path here is ERTDL (3)" in shallow.reasons[RESIDUAL]


def test_glossy_threshold_decides_between_transmission_and_diffuse():
    rough = scene(lamp=POINT_LIGHT, ball=sphere({"type": "roughdielectric", "alpha": 0.3, "id": "frosted"}))
    smooth = scene(lamp=POINT_LIGHT, ball=sphere({"type": "roughdielectric", "alpha": 0.05, "id": "polished"}))
    frosted = analyse(rough)
    assert frosted.alphabet == ["D"]
    assert frosted.dropped["transmission"] == "no transmissive BSDF (lobes seen: D)"
    polished = analyse(smooth)
    assert polished.alphabet == ["R", "T"]
    assert polished.nee_symbols == ["R", "T"]  # glossy lobes can face a point light
    assert polished.residual_nonzero is True  # ETL through a glossy interface
    assert "diffuse_direct" in polished.dropped
    assert polished.dropped["diffuse_direct"] == "no diffuse BSDF (lobes seen: R, T)"


def test_plastic_feeds_reflection_and_diffuse():
    plastic = scene(light=AREA_LIGHT, ball=sphere({"type": "plastic", "id": "coat"}))
    analysis = analyse(plastic)
    assert analysis.bsdfs["coat"] == ["R", "D"]
    assert analysis.components == ["diffuse_direct", "diffuse_indirect", "reflection", "emission", RESIDUAL]
    assert analysis.first_vertex["reflection"] == ["R"]
    assert analysis.first_vertex["diffuse_direct"] == ["D"]


def test_user_components_are_analysed_the_same_way():
    components = [("caustic", "ED.*[RT]+L"), ("mirror", "ER+L"), ("glass_seen", "ET+.*"),
                  ("first_bounce", "E.L"), ("never", "ERL")]
    automaton = compile_components(components)
    mirror = scene(light=AREA_LIGHT, floor=sphere(WHITE, z=-2),
                   ball=sphere({"type": "conductor", "id": "chrome"}))
    analysis = analyse(mirror, automaton)
    assert analysis.components == ["caustic", "mirror", "first_bounce", RESIDUAL]
    assert analysis.dropped == {
        "glass_seen": "no transmissive BSDF (lobes seen: D, R)",
        "never": "every path of ERL is taken by an earlier component (first match wins)",
    }
    assert analysis.reasons["caustic"].startswith("a path such as EDRL is possible")
    assert analysis.first_vertex["first_bounce"] == ["D"]
    assert analysis.diffuse_components == ["caustic", "first_bounce"]
    assert analysis.specular_components == ["mirror"]
    assert analysis.automaton.run("ERL") == "mirror"
    assert analysis.automaton.run("ERDL") == RESIDUAL


def test_integrator_depth_and_hidden_emitters():
    diffuse = scene(light=AREA_LIGHT, ball=sphere(WHITE))
    shallow = analyse(diffuse, max_depth=2)
    assert shallow.dropped == {
        "reflection": "no reflective specular/glossy BSDF (lobes seen: D)",
        "transmission": "no transmissive BSDF (lobes seen: D)",
        "diffuse_indirect": "max_depth 2 allows at most 1 scattering vertices; its shortest path here is EDDL (2)",
    }
    assert shallow.max_depth == 2
    assert analyse(diffuse, max_depth=-1).max_depth is None
    hidden = analyse(diffuse, hide_emitters=True)
    assert hidden.dropped["emission"] == "the integrator hides directly seen emitters (hide_emitters)"
    with pytest.raises(ValueError, match="max_depth 0"):
        analyse(diffuse, max_depth=0)


def test_scene_without_emitters_models_nothing_but_residual():
    dark = scene(ball=sphere(WHITE))
    analysis = analyse(dark)
    assert analysis.components == [RESIDUAL]
    assert set(analysis.dropped) == set(DEFAULT.names) - {RESIDUAL}
    assert analysis.dropped["diffuse_direct"] == "the scene has no emitter, so no path reaches a light"
    assert analysis.residual_nonzero is False


def test_shared_bsdf_ids_need_self_classification():
    # mi.load_dict names every inline BSDF "bsdf": an id-keyed table cannot tell them apart
    inline = scene(light=AREA_LIGHT, a=sphere({"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]}}),
                   b=sphere({"type": "dielectric"}, z=2))
    with pytest.raises(ValueError, match="BSDF id 'bsdf' names several different BSDFs"):
        analyse(inline)
    analysis = analyze_scene(inline, DEFAULT, None, moving=False)
    assert analysis.alphabet == ["D", "R", "T"]
    assert analysis.bsdfs == {"bsdf@a": ["D"], "bsdf@b": ["R", "T"], "light_back": ["D"]}
    assert "transmission" in analysis.components


def test_bad_inputs_are_named():
    glass = scene(light=AREA_LIGHT, ball=sphere({"type": "dielectric", "id": "glass"}))
    with pytest.raises(ValueError, match="no lobe symbols for BSDF 'glass'"):
        analyze_scene(glass, DEFAULT, {"light_back": ("D",)}, moving=False)
    with pytest.raises(ValueError, match="BSDF 'glass' has 2 lobes but 1 symbols"):
        analyze_scene(glass, DEFAULT, {"light_back": ("D",), "glass": ("T",)}, moving=False)
    with pytest.raises(ValueError, match=r"lobe symbols \['X'\] are not D, R, T or N"):
        analyze_scene(glass, DEFAULT, {"light_back": ("D",), "glass": ("T", "X")}, moving=False)
    with pytest.raises(TypeError, match="needs a LoadedScene or a mitsuba Scene, not dict"):
        analyze_scene({"type": "scene"}, DEFAULT, {}, moving=False)


def test_accepts_a_loaded_scene_and_serialises():
    @dataclass
    class Loaded:  # what analysis reads of the loader's LoadedScene
        scene: object
        integrator_settings: dict = field(default_factory=lambda: {"max_depth": -1, "hide_emitters": False})

    glass = scene(light=AREA_LIGHT, ball=sphere({"type": "dielectric", "id": "glass"}))
    analysis = analyze_scene(Loaded(glass), DEFAULT, classify_scene_lobes(glass, 0.1), moving=True)
    report = json.loads(analysis.to_json())
    assert report["components"] == list(DEFAULT.names)
    assert report["bsdfs"] == {"glass": ["R", "T"], "light_back": ["D"]}
    assert report["expressions"] == dict(zip(DEFAULT.names, DEFAULT.expressions))
    assert report["needs_path_space_motion"] is True
    assert "automaton" not in report
    # lit only by an environment, with nothing diffuse, the specular components have no end vertex
    sky = scene(sky={"type": "constant"}, ball=sphere({"type": "dielectric", "id": "glass"}))
    report = json.loads(analyze_scene(Loaded(sky), DEFAULT, classify_scene_lobes(sky, 0.1), moving=True).to_json())
    assert report["components"] == ["emission", RESIDUAL]
    assert report["dropped"]["transmission"] == "no diffuse BSDF (lobes seen: R, T)"
    assert report["residual_nonzero"] is True
    assert report["needs_path_space_motion"] is False
    # the loaded scene's own integrator settings apply unless the caller overrides them
    shallow = Loaded(glass, {"max_depth": 2, "hide_emitters": True})
    analysis = analyze_scene(shallow, DEFAULT, classify_scene_lobes(glass, 0.1), moving=False)
    assert analysis.max_depth == 2 and analysis.hide_emitters is True
    assert "diffuse_indirect" in analysis.dropped and "emission" in analysis.dropped
    deeper = analyze_scene(shallow, DEFAULT, classify_scene_lobes(glass, 0.1), moving=False, max_depth=-1,
                           hide_emitters=False)
    assert deeper.components == list(DEFAULT.names)


@pytest.mark.parametrize("builtin, dropped", [
    ("diffuse-box", {"reflection", "transmission"}),
    ("cornell-glass", set()),
    ("studio", set()),
])
def test_builtin_scenes_through_the_loader(builtin, dropped):
    from services.scene.loader import load_scene

    loaded = load_scene(f"builtin:{builtin}", resolution=(8, 8))
    analysis = analyze_scene(loaded, DEFAULT, moving=True)
    assert set(analysis.dropped) == dropped
    assert analysis.components == [name for name in DEFAULT.names if name not in dropped]
    assert analysis.max_depth == loaded.integrator_settings["max_depth"] == 8
    assert analysis.residual_nonzero is (not dropped)
    assert analysis.needs_path_space_motion is (not dropped)
