"""The FSM integrator against Mitsuba's own `path`, and its light-path routing.

Scenes are Mitsuba's Cornell box with the two boxes' materials swapped, tiny films
(24x24) and few spp, so each case compiles and renders in about a second.
"""
from __future__ import annotations

import numpy as np
import pytest

from services.mitsuba_env import mitsuba
from services.render.integrator import PLUGIN_NAME, PRIMARY_ALBEDO, PRIMARY_PASS_PLUGIN_NAME, RenderPlan
from services.render.lobes import LobeTable
from services.render.lpe import RENDERER_AOV_NAMES, ComponentAutomaton, compile_components
from services.render.stage import split_aovs

mi = mitsuba()

SIZE = 24
SCENES = {
    "diffuse": ({"type": "diffuse"}, {"type": "diffuse"}),
    "glossy-above-threshold": ({"type": "roughconductor", "alpha": 0.3}, {"type": "roughplastic", "alpha": 0.3}),
    "glossy-below-threshold": ({"type": "roughconductor", "alpha": 0.03}, {"type": "diffuse"}),
    "glass": ({"type": "dielectric"}, {"type": "conductor"}),
    "plastic": ({"type": "plastic"}, {"type": "diffuse"}),
    "mixed": ({"type": "roughplastic", "alpha": 0.05}, {"type": "roughdielectric", "alpha": 0.05}),
    # principled's eval ignores the lobe asked for: its light must be counted once, not once per lobe
    "principled": ({"type": "principled", "roughness": 0.2, "metallic": 0.3, "spec_trans": 0.3},
                   {"type": "roughplastic", "alpha": 0.05}),
}


def cornell(small_box: dict, large_box: dict, size: int = SIZE, back_wall: dict | None = None):
    scene = mi.cornell_box()
    scene["sensor"]["film"].update({"width": size, "height": size, "rfilter": {"type": "box"}})
    scene["small-box"]["bsdf"] = small_box
    scene["large-box"]["bsdf"] = large_box
    if back_wall is not None:
        scene["back"]["bsdf"] = back_wall
    return mi.load_dict(scene)


def plan_for(scene, automaton: ComponentAutomaton | None = None) -> RenderPlan:
    """A plan without the stage's analysis: every component of the automaton, those
    whose paths start with a diffuse vertex filtered as diffuse."""
    automaton = automaton or compile_components()
    diffuse = tuple(name for name in automaton.names[:-1] if automaton.first_symbols(name) == {"D"})
    return RenderPlan(automaton, LobeTable.build(scene, 0.1), automaton.names, diffuse)


def fsm_integrator(scene, components=None, max_depth=6):
    integrator = mi.load_dict({"type": PLUGIN_NAME, "max_depth": max_depth})
    integrator.configure(plan_for(scene, compile_components(components)))
    return integrator


def render(scene, integrator, spp, seed):
    return np.array(mi.render(scene, integrator=integrator, spp=spp, seed=seed))


@pytest.fixture(scope="module", params=sorted(SCENES))
def case(request):
    scene = cornell(*SCENES[request.param])
    return request.param, scene, fsm_integrator(scene), mi.load_dict({"type": "path", "max_depth": 6})


def test_same_seed_gives_mitsubas_path_image(case):
    """Same estimator and same random numbers in the same order: the images agree
    pixel for pixel except where float rounding sends one path another way."""
    name, scene, fsm, path = case
    ours = render(scene, fsm, 4, seed=11)[..., :3]
    theirs = render(scene, path, 4, seed=11)
    differing = np.mean(np.abs(ours - theirs).max(axis=-1) > 1e-4)
    assert differing < 0.03, f"{name}: {differing:.1%} of pixels differ from `path`"


@pytest.mark.parametrize("name", ["diffuse", "glass", "mixed"])
def test_same_seed_with_paths_past_the_roulette_depth(name):
    """max_depth 12, rr_depth 5: Russian roulette decides most path lengths, so the
    vertex count it tests must be `path`'s to the vertex."""
    scene = cornell(*SCENES[name])
    ours = render(scene, fsm_integrator(scene, max_depth=12), 4, seed=11)[..., :3]
    theirs = render(scene, mi.load_dict({"type": "path", "max_depth": 12}), 4, seed=11)
    differing = np.mean(np.abs(ours - theirs).max(axis=-1) > 1e-4)
    assert differing < 0.03, f"{name}: {differing:.1%} of pixels differ from `path`"


def test_the_renderers_own_layers_are_reserved_component_names():
    assert PRIMARY_ALBEDO in RENDERER_AOV_NAMES


def test_max_depth_zero_renders_black_as_path_does():
    scene = cornell(*SCENES["diffuse"])
    assert render(scene, fsm_integrator(scene, max_depth=0), 2, seed=1).max() == 0.0


def assert_statistically_equal(name, scene, fsm, path, seeds=8, spp=16):
    """Independent seeds: per-pixel means agree within their standard errors and the
    noise levels match."""
    ours = np.stack([render(scene, fsm, spp, seed=100 + i)[..., :3] for i in range(seeds)])
    theirs = np.stack([render(scene, path, spp, seed=900 + i) for i in range(seeds)])
    spread = np.sqrt(ours.var(0, ddof=1) / seeds + theirs.var(0, ddof=1) / seeds)
    noisy = spread > 1e-6
    z = (ours.mean(0) - theirs.mean(0))[noisy] / spread[noisy]
    assert abs(z.mean()) < 0.15, f"{name}: mean z {z.mean():.3f}"
    assert 0.8 < z.std() < 1.25, f"{name}: z spread {z.std():.3f}"
    noise_ratio = np.median(ours.std(0)[noisy] / np.maximum(theirs.std(0)[noisy], 1e-9))
    assert 0.85 < noise_ratio < 1.15, f"{name}: noise ratio {noise_ratio:.3f}"
    quiet = ~noisy
    assert np.allclose(ours.mean(0)[quiet], theirs.mean(0)[quiet], atol=1e-5)


def test_statistically_equal_to_path_across_seeds(case):
    assert_statistically_equal(*case)


def test_hidden_emitters_as_in_path():
    """hide_emitters: area lights and the environment vanish from camera rays but
    still light the scene; seen through glass they stay."""
    scene_dict = mi.cornell_box()
    scene_dict["sensor"]["film"].update({"width": SIZE, "height": SIZE, "rfilter": {"type": "box"}})
    scene_dict["environment"] = {"type": "constant", "radiance": {"type": "rgb", "value": 0.5}}
    scene_dict["back"]["bsdf"] = {"type": "dielectric"}
    scene = mi.load_dict(scene_dict)
    fsm = mi.load_dict({"type": PLUGIN_NAME, "max_depth": 6, "hide_emitters": True})
    fsm.configure(plan_for(scene))
    path = mi.load_dict({"type": "path", "max_depth": 6, "hide_emitters": True})
    assert_statistically_equal("hide_emitters", scene, fsm, path)
    aovs = split_aovs(render(scene, fsm, 4, seed=1), fsm.plan)
    assert aovs["emission"].max() == 0.0  # nothing is seen directly


@pytest.mark.parametrize("surface", [{"type": "mask", "opacity": 0.0, "bsdf": {"type": "diffuse"}},
                                     {"type": "thindielectric"}])
def test_hidden_environment_stays_hidden_through_null_surfaces(surface):
    """A cut-out leaf or a thin window passed straight through is no scattering: what
    the camera sees through it is still seen directly, and so hidden, as in `path`."""
    T = mi.ScalarTransform4f
    scene = mi.load_dict({
        "type": "scene",
        "sensor": {"type": "perspective", "fov": 30, "to_world": T().look_at(origin=[0, 0, 3], target=[0, 0, 0],
                                                                              up=[0, 1, 0]),
                   "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}}},
        "leaf": {"type": "rectangle", "to_world": T().scale(5), "bsdf": surface},
        "floor": {"type": "rectangle", "to_world": T().translate([0, 0, -1]).scale(0.5), "bsdf": {"type": "diffuse"}},
        "env": {"type": "constant", "radiance": {"type": "rgb", "value": [1, 1, 1]}}})
    fsm = mi.load_dict({"type": PLUGIN_NAME, "max_depth": 6, "hide_emitters": True})
    fsm.configure(plan_for(scene))
    path = mi.load_dict({"type": "path", "max_depth": 6, "hide_emitters": True})
    ours, theirs = render(scene, fsm, 16, seed=1)[..., :3], render(scene, path, 16, seed=1)
    assert abs(ours.mean() - theirs.mean()) < 0.02 * max(theirs.mean(), 1e-3) + 1e-4


def test_components_sum_to_color(case):
    name, scene, fsm, _ = case
    image = render(scene, fsm, 8, seed=3)
    aovs = split_aovs(image, fsm.plan)
    total = np.sum([aovs[c] for c in fsm.plan.components], axis=0)
    np.testing.assert_allclose(total, image[..., :3], rtol=1e-5, atol=1e-6)


def component_images(scene, components=None, spp=32):
    integrator = fsm_integrator(scene, components)
    return split_aovs(render(scene, integrator, spp, seed=5), integrator.plan)


def test_glass_sphere_routes_to_transmission_and_residual():
    scene = cornell({"type": "dielectric"}, {"type": "diffuse"})
    aovs = component_images(scene)
    assert aovs["transmission"].sum() > 0.5  # the room seen through glass: ET+D.*L
    assert aovs["residual"].sum() > 0  # ET+L, lights seen through glass
    assert aovs["reflection"].sum() > 0  # the glass reflects too: ER+D.*L


@pytest.mark.parametrize("clearcoat", [0.0, 0.5])
def test_principled_glass_routes_by_the_sampled_lobes_flags(clearcoat):
    """principled numbers its sampled lobes 0-3 (diffuse, clearcoat, transmission,
    reflection) whichever it has: taken as an index of its three lobes, transmission
    read as reflection, and reflection read past the lobe table."""
    glass = {"type": "principled", "roughness": 0.1, "spec_trans": 1.0, "clearcoat": clearcoat}
    aovs = component_images(cornell(glass, {"type": "diffuse"}))
    assert aovs["transmission"].sum() > 0.5  # the room seen through it: ET+D.*L
    assert aovs["transmission"].sum() > 2 * aovs["reflection"].sum()
    assert aovs["reflection"].sum() > 0  # it reflects too


def test_diffuse_scene_has_no_specular_energy():
    scene = cornell({"type": "diffuse"}, {"type": "diffuse"})
    aovs = component_images(scene)
    for name in ("reflection", "transmission", "residual"):
        assert aovs[name].max() == 0.0, name
    assert aovs["diffuse_direct"].sum() > 0 and aovs["diffuse_indirect"].sum() > 0
    # the light itself is seen directly: EL
    assert aovs["emission"].max() > 1.0


def test_threshold_decides_whether_a_glossy_lobe_is_specular():
    """A rough conductor below the threshold is R (its image is `reflection`); above,
    it is D and its image is diffuse."""
    smooth = component_images(cornell({"type": "roughconductor", "alpha": 0.03}, {"type": "diffuse"}))
    rough = component_images(cornell({"type": "roughconductor", "alpha": 0.3}, {"type": "diffuse"}))
    assert smooth["reflection"].sum() > 0.1
    assert rough["reflection"].max() == 0.0


def test_coated_surface_feeds_specular_and_diffuse_continuations():
    """A roughplastic back wall below the threshold: its glossy coat (R) and its
    diffuse base (D) both receive next-event estimation, each under its own symbol.
    The ceiling light's highlight on the wall (ERL) is residual, the wall's own
    lighting (EDL) diffuse_direct, the room mirrored in the coat (ERD.*L) reflection."""
    diffuse = {"type": "diffuse"}
    coated = component_images(cornell(diffuse, diffuse, back_wall={"type": "roughplastic", "alpha": 0.05}))
    assert coated["residual"].sum() > 0.5
    assert coated["diffuse_direct"].sum() > 10
    assert coated["reflection"].sum() > 0.1
    # with the coat above the threshold every lobe is D: nothing is specular
    rough = component_images(cornell(diffuse, diffuse, back_wall={"type": "roughplastic", "alpha": 0.3}))
    assert rough["reflection"].max() == 0.0 and rough["residual"].max() == 0.0


def test_user_components_are_disjoint_by_order_and_sum_to_color():
    scene = cornell({"type": "dielectric"}, {"type": "plastic"})
    components = [("direct", "E.L"), ("everything_diffuse_first", "ED.*L"), ("rest_via_glass", "ET.*L")]
    integrator = fsm_integrator(scene, components)
    image = render(scene, integrator, 8, seed=2)
    aovs = split_aovs(image, integrator.plan)
    assert integrator.plan.components == ("direct", "everything_diffuse_first", "rest_via_glass", "residual")
    np.testing.assert_allclose(sum(aovs[c] for c in integrator.plan.components), image[..., :3], rtol=1e-5, atol=1e-6)
    assert aovs["direct"].sum() > 0 and aovs["rest_via_glass"].sum() > 0


def test_max_depth_one_renders_only_emitters():
    scene = cornell({"type": "diffuse"}, {"type": "diffuse"})
    integrator = fsm_integrator(scene, max_depth=1)
    aovs = split_aovs(render(scene, integrator, 4, seed=1), integrator.plan)
    for name in integrator.plan.components:
        if name != "emission":
            assert aovs[name].max() == 0.0, name
    assert aovs["emission"].max() > 1.0


@pytest.mark.parametrize("name", ["diffuse", "glass", "glossy-below-threshold", "glossy-above-threshold"])
@pytest.mark.parametrize("hide_emitters", [False, True])
def test_the_primary_pass_sees_what_the_paths_first_vertex_sees(name, hide_emitters):
    """The primary pass's albedo and emission are the FSM integrator's primary albedo
    and `emission` (EL) component, from primary rays alone: the same means, up to
    their sampling noise. The albedo is 0 on the boxes that have no lobe classed D
    (glass, a smooth or glossy metal below the threshold), whose diffuse reflectance
    Mitsuba gives as a glossy lobe's value."""
    scene_dict = mi.cornell_box()
    scene_dict["sensor"]["film"].update({"width": SIZE, "height": SIZE, "rfilter": {"type": "box"}})
    scene_dict["small-box"]["bsdf"], scene_dict["large-box"]["bsdf"] = SCENES[name]
    scene = mi.load_dict(scene_dict)
    fsm = mi.load_dict({"type": PLUGIN_NAME, "max_depth": 6, "hide_emitters": hide_emitters})
    fsm.configure(plan_for(scene))
    pass_integrator = mi.load_dict({"type": PRIMARY_PASS_PLUGIN_NAME, "hide_emitters": hide_emitters})
    pass_integrator.configure(fsm.plan.lobes)
    aovs = split_aovs(render(scene, fsm, 64, seed=2), fsm.plan)
    primary = render(scene, pass_integrator, 64, seed=3)
    albedo, emission = primary[..., -6:-3], primary[..., -3:]
    for ours, theirs in ((albedo, aovs[PRIMARY_ALBEDO]), (emission, aovs["emission"])):
        assert abs(ours.mean() - theirs.mean()) <= 0.03 * theirs.mean() + 1e-6
        # pixel by pixel, but for which part of an edge pixel each one's samples saw
        assert np.abs(ours - theirs).mean() <= 0.15 * theirs.mean() + 1e-6
    assert (emission.max() == 0) == hide_emitters
    if name in ("glass", "glossy-below-threshold"):  # a small box with no lobe classed D
        assert np.mean(np.all(albedo == 0, axis=-1)) > 0.04  # the small box


def test_features_of_the_first_non_specular_vertex():
    scene = cornell({"type": "conductor"}, {"type": "diffuse"})
    integrator = fsm_integrator(scene)
    aovs = split_aovs(render(scene, integrator, 16, seed=4), integrator.plan)
    normal_length = np.linalg.norm(aovs["normal"], axis=-1)
    hit = aovs["depth"][..., 0] > 0
    assert hit.mean() > 0.9
    # averaged unit normals: at most 1, and exactly 1 on flat walls
    assert normal_length.max() <= 1.0 + 1e-5 and np.median(normal_length[hit]) > 0.999
    assert 0.0 <= aovs["visibility"].min() and aovs["visibility"].max() <= 1.0
    assert aovs["albedo"].max() <= 1.0 + 1e-6 and aovs["albedo"].sum() > 0
