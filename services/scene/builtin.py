"""Built-in animated scenes, made in code (Mitsuba dicts; no files, no downloads).

Together they exercise every default component of DESIGN.md: diffuse walls and a
checkerboard floor (texture for the flow to lock on to), a smooth plastic block
(diffuse base under a specular coat), a near-mirror metal sphere (Beckmann alpha
0.03, below the 0.1 threshold), a glass sphere moving over the textured floor, an
area light the camera sees, a moving camera, and rotating objects.
`diffuse-box` is diffuse only, for tests that need no reflection or transmission.

Each builder returns a fresh dict, so the loader may edit it.
"""
from __future__ import annotations

from typing import Callable

from services.mitsuba_env import mitsuba
from services.scene.animation import AnimationSpec

DEFAULT_FILM = (320, 240)
# The builtins' own integrator settings, which the render stage reads and honours.
BUILTIN_INTEGRATOR = {"type": "path", "max_depth": 8, "rr_depth": 5, "hide_emitters": False}


def _rgb(value) -> dict:
    return {"type": "rgb", "value": list(value)}


def _diffuse(value) -> dict:
    return {"type": "diffuse", "reflectance": _rgb(value)}


def _sensor(origin, target, fov: float, up=(0, 1, 0)) -> dict:
    mi = mitsuba()
    return {
        "type": "perspective",
        "fov": fov,
        "fov_axis": "x",
        "to_world": mi.ScalarTransform4f().look_at(origin=list(origin), target=list(target), up=list(up)),
        "sampler": {"type": "independent", "sample_count": 16},
        "film": {"type": "hdrfilm", "width": DEFAULT_FILM[0], "height": DEFAULT_FILM[1], "rfilter": {"type": "box"}},
    }


def _box_walls(left_colour, right_colour) -> dict:
    """The five walls of a Cornell-like box spanning [-1, 1]^3, open towards +z."""
    mi = mitsuba()
    T = mi.ScalarTransform4f
    white = _diffuse((0.73, 0.71, 0.68))
    return {
        "floor": {"type": "rectangle", "to_world": T().translate([0, -1, 0]).rotate([1, 0, 0], -90),
                  "bsdf": {"type": "diffuse", "reflectance": {
                      "type": "checkerboard", "color0": _rgb((0.75, 0.73, 0.70)), "color1": _rgb((0.35, 0.34, 0.33)),
                      "to_uv": T().scale([6, 6, 1])}}},
        "ceiling": {"type": "rectangle", "to_world": T().translate([0, 1, 0]).rotate([1, 0, 0], 90), "bsdf": white},
        "back_wall": {"type": "rectangle", "to_world": T().translate([0, 0, -1]), "bsdf": white},
        "left_wall": {"type": "rectangle", "to_world": T().translate([-1, 0, 0]).rotate([0, 1, 0], 90),
                      "bsdf": _diffuse(left_colour)},
        "right_wall": {"type": "rectangle", "to_world": T().translate([1, 0, 0]).rotate([0, 1, 0], -90),
                       "bsdf": _diffuse(right_colour)},
        "ceiling_light": {"type": "rectangle",
                          "to_world": T().translate([0, 0.99, 0]).rotate([1, 0, 0], 90).scale([0.3, 0.3, 1]),
                          "bsdf": _diffuse((0, 0, 0)),
                          "emitter": {"type": "area", "radiance": _rgb((17, 15, 12))}},
    }


def cornell_glass() -> tuple[dict, AnimationSpec]:
    """A Cornell-like box: a glass ball and a mirror ball rolling on a checkered floor,
    a plastic block turning, the camera drifting; the ceiling light is in view."""
    mi = mitsuba()
    T = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "integrator": dict(BUILTIN_INTEGRATOR),
        "sensor": _sensor(origin=(0, 0, 3.9), target=(0, 0, 0), fov=39.3),
        **_box_walls((0.63, 0.065, 0.05), (0.14, 0.45, 0.091)),
        "glass_ball": {"type": "sphere", "center": [-0.55, -0.65, 0.45], "radius": 0.35,
                       "bsdf": {"type": "dielectric", "int_ior": 1.5}},
        "mirror_ball": {"type": "sphere", "center": [0.55, -0.7, -0.45], "radius": 0.3,
                        "bsdf": {"type": "roughconductor", "material": "Al", "alpha": 0.03, "distribution": "beckmann"}},
        "plastic_block": {"type": "cube", "to_world": T().translate([-0.1, -0.78, -0.6]).rotate([0, 1, 0], 20).scale(0.22),
                          "bsdf": {"type": "plastic", "diffuse_reflectance": _rgb((0.1, 0.25, 0.7)), "int_ior": 1.5}},
    }
    animation = AnimationSpec.model_validate({"frames": 24, "fps": 24, "tracks": [
        {"target": "sensor", "keys": [
            {"frame": 0, "look_at": {"origin": [0, 0, 3.9], "target": [0, 0, 0], "up": [0, 1, 0]}},
            {"frame": 23, "look_at": {"origin": [0.3, 0.08, 3.85], "target": [0, -0.05, 0], "up": [0, 1, 0]}}]},
        {"target": "glass_ball", "keys": [
            {"frame": 0}, {"frame": 23, "translate": [0.5, 0, 0]}]},
        {"target": "mirror_ball", "keys": [
            {"frame": 0}, {"frame": 23, "translate": [0, 0, 0.3]}]},
        {"target": "plastic_block", "keys": [
            {"frame": 0}, {"frame": 23, "rotate": {"axis": [0, 1, 0], "angle": 60}}]},
    ]})
    return scene, animation


def studio() -> tuple[dict, AnimationSpec]:
    """A studio set: checkered floor, backdrop, a rotating plastic block, a metal ball,
    a glass ball crossing the floor, a light panel in view, the camera orbiting."""
    mi = mitsuba()
    T = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "integrator": dict(BUILTIN_INTEGRATOR),
        "sensor": _sensor(origin=(0, 1.3, 4.6), target=(0, 0.45, 0), fov=50),
        "floor": {"type": "rectangle", "to_world": T().rotate([1, 0, 0], -90).scale(4),
                  "bsdf": {"type": "diffuse", "reflectance": {
                      "type": "checkerboard", "color0": _rgb((0.8, 0.8, 0.78)), "color1": _rgb((0.15, 0.15, 0.17)),
                      "to_uv": T().scale([10, 10, 1])}}},
        "backdrop": {"type": "rectangle", "to_world": T().translate([0, 2, -2.5]).scale([4, 2, 1]),
                     "bsdf": _diffuse((0.35, 0.4, 0.5))},
        "key_light": {"type": "rectangle", "to_world": T().translate([0, 3.5, 0.5]).rotate([1, 0, 0], 90).scale(1.2),
                      "emitter": {"type": "area", "radiance": _rgb((5, 5, 4.6))}},
        "panel_light": {"type": "rectangle",
                        "to_world": T().translate([1.9, 1.9, -2.3]).rotate([0, 1, 0], -25).scale([0.5, 0.3, 1]),
                        "emitter": {"type": "area", "radiance": _rgb((12, 10, 8))}},
        "plastic_block": {"type": "cube", "to_world": T().translate([-1.15, 0.4, -0.2]).rotate([0, 1, 0], 15).scale(0.4),
                          "bsdf": {"type": "plastic", "diffuse_reflectance": _rgb((0.7, 0.12, 0.08)), "int_ior": 1.5}},
        "metal_ball": {"type": "sphere", "center": [1.05, 0.5, -0.4], "radius": 0.5,
                       "bsdf": {"type": "roughconductor", "material": "Au", "alpha": 0.03, "distribution": "beckmann"}},
        "glass_ball": {"type": "sphere", "center": [-0.7, 0.38, 1.0], "radius": 0.38,
                       "bsdf": {"type": "dielectric", "int_ior": 1.5}},
    }
    orbit = []
    for frame, angle in ((0, -12.0), (8, -4.0), (16, 4.0), (23, 11.0)):
        rotation = T().rotate([0, 1, 0], angle)
        origin = rotation @ mi.ScalarPoint3f(0, 1.3, 4.6)
        orbit.append({"frame": frame, "look_at": {"origin": [float(v) for v in origin],
                                                  "target": [0, 0.45, 0], "up": [0, 1, 0]}})
    animation = AnimationSpec.model_validate({"frames": 24, "fps": 24, "tracks": [
        {"target": "sensor", "keys": orbit},
        {"target": "plastic_block", "keys": [{"frame": 0}, {"frame": 23, "rotate": {"axis": [0, 1, 0], "angle": 90}}]},
        {"target": "glass_ball", "keys": [{"frame": 0}, {"frame": 23, "translate": [1.3, 0, -0.1]}]},
        {"target": "metal_ball", "keys": [{"frame": 0}, {"frame": 23, "translate": [0, 0, 0.35]}]},
    ]})
    return scene, animation


def diffuse_box() -> tuple[dict, AnimationSpec]:
    """A small diffuse-only box (no reflection, no transmission) with a block sliding."""
    mi = mitsuba()
    T = mi.ScalarTransform4f
    scene = {
        "type": "scene",
        "integrator": dict(BUILTIN_INTEGRATOR),
        "sensor": _sensor(origin=(0, 0, 3.9), target=(0, 0, 0), fov=39.3),
        **_box_walls((0.6, 0.1, 0.1), (0.1, 0.5, 0.1)),
        "block": {"type": "cube", "to_world": T().translate([-0.3, -0.7, 0]).rotate([0, 1, 0], 25).scale(0.3),
                  "bsdf": _diffuse((0.6, 0.6, 0.3))},
    }
    animation = AnimationSpec.model_validate({"frames": 8, "fps": 24, "tracks": [
        {"target": "block", "keys": [{"frame": 0}, {"frame": 7, "translate": [0.5, 0, 0],
                                                    "rotate": {"axis": [0, 1, 0], "angle": 30}}]},
    ]})
    return scene, animation


_BUILDERS: dict[str, Callable[[], tuple[dict, AnimationSpec]]] = {
    "cornell-glass": cornell_glass,
    "studio": studio,
    "diffuse-box": diffuse_box,
}


def builtin_names() -> list[str]:
    return list(_BUILDERS)


def builtin_scene(name: str) -> tuple[dict, AnimationSpec]:
    """(Mitsuba scene dict, default AnimationSpec) of built-in scene `name`
    (with or without the `builtin:` prefix)."""
    name = name.removeprefix("builtin:")
    if name not in _BUILDERS:
        from services.scene.bundle import SceneError

        raise SceneError(f"unknown built-in scene {name!r}; built-ins: {', '.join(_BUILDERS)}")
    return _BUILDERS[name]()
