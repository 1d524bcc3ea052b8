"""Motion vectors against independent computations (issue 3).

Primary-hit motion is checked against a numpy reprojection of hit points found by
the test's own ray casts. Path-space motion is checked against a brute-force oracle:
at frame t+1 the test traces the specular chain (with Mitsuba's own reflect/refract
in the shading frame) through a fine grid of sub-pixels and takes the sub-pixel whose
chain ends nearest to the moved end vertex; for a plane mirror also against the
closed form (the mirrored point)."""
from __future__ import annotations

from pathlib import Path

import drjit as dr
import numpy as np
import pytest

from services.mitsuba_env import mitsuba
from services.render.motion import PinholeCamera, motion_layers
from services.scene.animation import AnimationSpec
from services.scene.loader import load_scene

mi = mitsuba()

WIDTH, HEIGHT = 48, 36
GLASS_IOR = 1.5
CHECKER = """<bsdf type="diffuse"><texture type="checkerboard" name="reflectance">
  <rgb name="color0" value="0.8"/><rgb name="color1" value="0.2"/>
  <transform name="to_uv"><scale x="{s}" y="{s}"/></transform></texture></bsdf>"""


def _write_scene(tmp_path, shapes: str, origin=(0, 0.6, 3.5), target=(0, 0.4, 0), fov=45, sensor_extra="",
                 film_extra="") -> str:
    xml = f"""<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="8"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="{fov}"/>
    <string name="fov_axis" value="x"/>{sensor_extra}
    <transform name="to_world">
      <lookat origin="{', '.join(map(str, origin))}" target="{', '.join(map(str, target))}" up="0, 1, 0"/>
    </transform>
    <film type="hdrfilm"><integer name="width" value="{WIDTH}"/><integer name="height" value="{HEIGHT}"/>{film_extra}</film>
  </sensor>
  <emitter type="constant"><rgb name="radiance" value="1"/></emitter>
  {shapes}
</scene>"""
    path = tmp_path / "scene.xml"
    path.write_text(xml)
    return str(path)


FLOOR = f"""<shape type="rectangle" id="floor">
    <transform name="to_world"><rotate x="1" angle="-90"/><scale value="4"/><translate y="-0.4"/></transform>
    {CHECKER.format(s=12)}</shape>"""
FRONT_WALL = f"""<shape type="rectangle" id="front">
    <transform name="to_world"><rotate y="1" angle="180"/><scale value="4"/><translate z="3.8"/></transform>
    {CHECKER.format(s=10)}</shape>"""
BACK_WALL = f"""<shape type="rectangle" id="back">
    <transform name="to_world"><scale value="4"/><translate z="-2.5"/></transform>{CHECKER.format(s=10)}</shape>"""


def _box(origin, scale=0.25, shape_id="box"):
    return f"""<shape type="cube" id="{shape_id}">
    <transform name="to_world"><scale value="{scale}"/><rotate y="1" angle="30"/>
      <translate x="{origin[0]}" y="{origin[1]}" z="{origin[2]}"/></transform>
    {CHECKER.format(s=3)}</shape>"""


def _animation(frames: int, tracks: list) -> AnimationSpec:
    return AnimationSpec.model_validate({"frames": frames, "tracks": tracks})


def _camera_track(frames, start, end, target=(0, 0.4, 0)):
    return {"target": "sensor", "keys": [
        {"frame": 0, "look_at": {"origin": list(start), "target": list(target)}},
        {"frame": frames - 1, "look_at": {"origin": list(end), "target": list(target)}}]}


def _move_track(target, frames, translate, angle=0.0):
    last = {"frame": frames - 1, "translate": list(translate)}
    if angle:
        last["rotate"] = {"axis": [0, 1, 0], "angle": angle}
    return {"target": target, "keys": [{"frame": 0}, last]}


# ---------------------------------------------------------------------------- independent helpers


def _pixel_centres():
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH]
    return (xs + 0.5).ravel(), (ys + 0.5).ravel()


def _registry_ids(scene) -> dict[int, str]:
    return {int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(s))[0]): s.id() for s in scene.shapes()}


def _cast(scene, xs, ys, width=WIDTH, height=HEIGHT):
    """Primary rays through raster positions, with Mitsuba's own sensor."""
    sensor = scene.sensors()[0]
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(xs / width, ys / height), mi.Point2f(0.5))
    return ray, scene.ray_intersect(ray)


def _numpy_project(loaded, animation, t, points):
    """Raster position of world points through the sensor of frame t: Mitsuba's
    perspective convention written out (camera looks down +z, x_fov across)."""
    to_world = loaded.sensor_to_world(animation, t)
    fov = float(mi.traverse(loaded.sensor)["x_fov"][0])
    camera = (np.linalg.inv(to_world) @ np.c_[points, np.ones(len(points))].T).T
    focal = 1 / (2 * np.tan(np.radians(fov) / 2))
    x = 0.5 - focal * camera[:, 0] / camera[:, 2]
    y = 0.5 - focal * (WIDTH / HEIGHT) * camera[:, 1] / camera[:, 2]
    return np.c_[x * WIDTH, y * HEIGHT]


def _move(loaded, animation, shape_id, t_from, t_to, points):
    start = loaded.object_transform(animation, shape_id, t_from)
    delta = loaded.object_transform(animation, shape_id, t_to) @ np.linalg.inv(start)
    return (delta @ np.c_[points, np.ones(len(points))].T).T[:, :3]


def _trace_chains(scene, xs, ys, kind, specular_ids, max_vertices=6, width=WIDTH, height=HEIGHT, breaking=("mirror",)):
    """Follow the specular chain of `kind` with Mitsuba's reflect / fresnel+refract in
    the shading frame through the shapes `specular_ids`; a shape in `breaking` (a
    specular surface without a lobe of the kind) ends the chain, any other shape is
    its diffuse end. Returns end points (N,3), end shape ids, and a signature string
    per ray (the ids along the chain), '' where no chain of the kind."""
    ids = _registry_ids(scene)
    ray, si = _cast(scene, xs, ys, width, height)
    n = len(xs)
    signature = [""] * n
    alive = np.ones(n, bool)
    ends, end_ids = np.zeros((n, 3)), np.array([""] * n, dtype=object)
    for depth in range(max_vertices + 1):
        shape = np.array([ids.get(int(r), "") for r in dr.reinterpret_array(mi.UInt32, si.shape).numpy()], dtype=object)
        valid = si.is_valid().numpy()
        p = si.p.numpy().T
        is_specular = np.isin(shape, list(specular_ids))
        if depth == 0:
            alive &= valid & is_specular
        else:
            alive &= ~np.isin(shape, [b for b in breaking if b not in specular_ids])
            finish = alive & valid & ~is_specular
            ends[finish], end_ids[finish] = p[finish], shape[finish]
            alive &= valid & is_specular
            for i in np.flatnonzero(finish):
                signature[i] += "/" + shape[i]
        for i in np.flatnonzero(alive):
            signature[i] += "/" + shape[i]
        if depth == max_vertices:
            break
        if kind == "R":
            local, ok = mi.reflect(si.wi), np.ones(n, bool)
        else:
            fresnel, cos_t, _, eta_ti = mi.fresnel(mi.Frame3f.cos_theta(si.wi), mi.Float(GLASS_IOR))
            local, ok = mi.refract(si.wi, cos_t, eta_ti), fresnel.numpy() < 1  # F = 1: total internal reflection
        alive &= ok
        si = scene.ray_intersect(si.spawn_ray(si.to_world(local)), mi.Bool(alive))
    complete = np.array([s.count("/") >= 2 for s in signature]) & (end_ids != "")
    signature = np.array([s if c else "" for s, c in zip(signature, complete)], dtype=object)
    return ends, end_ids, signature


def _oracle_motion(loaded, animation, t, t_next, kind, specular_ids, per_pixel=6):
    """Brute-force specular motion of each pixel centre: (motion (N,2), exists (N,),
    has_chain_at_t (N,)). Leaves the scene at frame t."""
    loaded.set_frame(animation, t)
    xs, ys = _pixel_centres()
    ends, end_ids, signature = _trace_chains(loaded.scene, xs, ys, kind, specular_ids)
    has_chain = signature != ""
    targets = np.zeros_like(ends)
    for shape_id in set(end_ids[has_chain]):
        pick = has_chain & (end_ids == shape_id)
        targets[pick] = _move(loaded, animation, shape_id, t, t_next, ends[pick])
    loaded.set_frame(animation, t_next)
    gy, gx = np.mgrid[0:HEIGHT * per_pixel, 0:WIDTH * per_pixel]
    gx, gy = (gx.ravel() + 0.5) / per_pixel, (gy.ravel() + 0.5) / per_pixel
    grid_ends, _, grid_signature = _trace_chains(loaded.scene, gx, gy, kind, specular_ids)
    loaded.set_frame(animation, t)
    motion = np.zeros((len(xs), 2))
    exists = np.zeros(len(xs), bool)
    for i in np.flatnonzero(has_chain):
        same = np.flatnonzero(grid_signature == signature[i])
        if same.size == 0:
            continue
        distance = np.linalg.norm(grid_ends[same] - targets[i], axis=1)
        best = same[np.argmin(distance)]
        # The footprint of one grid step at the solution: distance to its grid neighbours.
        neighbours = [best + 1, best - 1, best + WIDTH * per_pixel, best - WIDTH * per_pixel]
        steps = [np.linalg.norm(grid_ends[j] - grid_ends[best]) for j in neighbours
                 if 0 <= j < len(gx) and grid_signature[j] == signature[i]]
        if steps and distance.min() < 1.5 * max(steps):
            exists[i] = True
            motion[i] = (gx[best] - xs[i], gy[best] - ys[i])
    return motion, exists, has_chain


def _interior(shape_image):
    """Pixels whose 3x3 neighbourhood sees the same shape."""
    padded = np.pad(shape_image, 1, mode="edge")
    same = np.ones(shape_image.shape, bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            same &= padded[1 + dy:1 + dy + HEIGHT, 1 + dx:1 + dx + WIDTH] == shape_image
    return same


def _shape_image(scene, si) -> np.ndarray:
    ids = _registry_ids(scene)
    return np.array([ids.get(int(r), "") for r in dr.reinterpret_array(mi.UInt32, si.shape).numpy()], dtype=object)


def _flat(layer) -> np.ndarray:
    return layer.reshape(HEIGHT * WIDTH, -1)


# ---------------------------------------------------------------------------- the camera


@pytest.mark.parametrize("sensor_extra, film_extra, size", [
    ("", "", (WIDTH, HEIGHT)),
    # a crop window with a principal point offset: the sensor scales the offset, a
    # fraction of the film, to the crop window's samples
    ('<float name="principal_point_offset_x" value="0.1"/><float name="principal_point_offset_y" value="-0.05"/>',
     '<integer name="crop_width" value="24"/><integer name="crop_height" value="18"/>'
     '<integer name="crop_offset_x" value="12"/><integer name="crop_offset_y" value="9"/>', (24, 18)),
])
def test_pinhole_camera_projects_hits_back_to_the_sample_that_saw_them(tmp_path, sensor_extra, film_extra, size):
    loaded = load_scene(_write_scene(tmp_path, FLOOR + BACK_WALL + _box((0.2, 0.1, 0.3)), sensor_extra=sensor_extra,
                                     film_extra=film_extra))
    camera = PinholeCamera.from_sensor(loaded.sensor)
    rng = np.random.default_rng(3)
    width, height = size
    xs, ys = rng.uniform(0, width, 500), rng.uniform(0, height, 500)
    ray, si = _cast(loaded.scene, xs, ys, width, height)
    projected, in_front = camera.project(si.p)
    hit = si.is_valid().numpy()
    error = np.linalg.norm(camera.to_pixels(projected).numpy().T - np.c_[xs, ys], axis=1)[hit]
    assert hit.mean() > 0.9 and in_front.numpy()[hit].all()
    assert error.max() < 2e-3
    own = camera.ray(mi.Point2f(xs / width, ys / height))
    assert np.abs(own.d.numpy() - ray.d.numpy()).max() < 1e-4


def test_a_thin_lens_projects_as_the_pinhole_at_its_centre(tmp_path):
    """Mitsuba's thinlens has a field of view and no principal point offset."""
    path = Path(_write_scene(tmp_path, FLOOR + BACK_WALL + _box((0.2, 0.1, 0.3))))
    path.write_text(path.read_text().replace(
        '<sensor type="perspective">',
        '<sensor type="thinlens"><float name="aperture_radius" value="0.05"/>'
        '<float name="focus_distance" value="3"/>'))
    loaded = load_scene(path)
    assert loaded.sensor.class_name() == "ThinLensCamera"
    camera = PinholeCamera.from_sensor(loaded.sensor)
    rng = np.random.default_rng(5)
    xs, ys = rng.uniform(0, WIDTH, 300), rng.uniform(0, HEIGHT, 300)
    _, si = _cast(loaded.scene, xs, ys)  # through the lens's centre
    projected, _ = camera.project(si.p)
    hit = si.is_valid().numpy()
    assert hit.mean() > 0.9
    assert np.linalg.norm(camera.to_pixels(projected).numpy().T - np.c_[xs, ys], axis=1)[hit].max() < 2e-3


# ---------------------------------------------------------------------------- primary-hit motion


def test_primary_motion_matches_the_reprojected_primary_hit(tmp_path):
    frames, t = 5, 2
    loaded = load_scene(_write_scene(tmp_path, FLOOR + BACK_WALL + _box((0, 0.1, 0.3), 0.35)))
    animation = _animation(frames, [_camera_track(frames, (0, 0.6, 3.5), (0.7, 0.95, 3.1)),
                                    _move_track("box", frames, (0.5, 0.15, -0.3), angle=40)])
    # 16 jittered samples: the pixel mean of a motion field that varies across the
    # pixel (a turning box) is then within a few thousandths of its centre value.
    layers = motion_layers(loaded, animation, t, frames, ["diffuse_direct", "emission"], {}, spp=16)
    assert set(layers) == {f"{c}.{k}" for c in ("diffuse_direct", "emission")
                           for k in ("motion", "motion_valid", "motion_prev", "motion_prev_valid")}
    xs, ys = _pixel_centres()
    ray, si = _cast(loaded.scene, xs, ys)
    shape, hit, points = _shape_image(loaded.scene, si), si.is_valid().numpy(), si.p.numpy().T
    interior = _interior(shape.reshape(HEIGHT, WIDTH)).ravel()
    assert {"floor", "back", "box"} <= set(shape[interior])
    for neighbour, name in ((t + 1, "motion"), (t - 1, "motion_prev")):
        moved = points.copy()
        for shape_id in ("floor", "back", "box"):
            moved[shape == shape_id] = _move(loaded, animation, shape_id, t, neighbour, points[shape == shape_id])
        # A miss sees the environment: its direction from the new camera position.
        origin = loaded.sensor_to_world(animation, neighbour)[:3, 3]
        moved[~hit] = origin + ray.d.numpy().T[~hit]
        expected = _numpy_project(loaded, animation, neighbour, moved) - np.c_[xs, ys]
        got, valid = _flat(layers[f"diffuse_direct.{name}"]), _flat(layers[f"diffuse_direct.{name}_valid"])[:, 0]
        error = np.linalg.norm(got - expected, axis=1)[interior]
        assert np.median(np.linalg.norm(expected[interior], axis=1)) > 1.0  # the camera and box really move
        assert np.median(error) < 0.02, name
        assert np.percentile(error, 95) < 0.1, name
        assert (valid[interior] == 1).all()
        box = interior & (shape == "box")
        assert box.sum() > 20 and np.median(np.linalg.norm(got[box] - expected[box], axis=1)) < 0.02
        np.testing.assert_array_equal(layers[f"emission.{name}"], layers[f"diffuse_direct.{name}"])


def test_static_scene_has_zero_motion_everywhere(tmp_path):
    loaded = load_scene(_write_scene(tmp_path, FLOOR + BACK_WALL + GLASS_BALL + _box((-0.3, 0, -0.4)),
                                     origin=(0.3, 1.4, 2.4), target=(0.4, 0, 0.1), fov=35))
    animation = _animation(3, [])
    layers = motion_layers(loaded, animation, 1, 3, ["diffuse_direct"], {"reflection": "R", "transmission": "T"})
    xs, ys = _pixel_centres()
    chains = {kind: _trace_chains(loaded.scene, xs, ys, kind, {"glass"})[2] != "" for kind in ("R", "T")}
    for component, has_chain in (("diffuse_direct", np.ones(xs.size, bool)), ("reflection", chains["R"]),
                                 ("transmission", chains["T"])):
        interior = _interior(np.where(has_chain, "c", "").reshape(HEIGHT, WIDTH)).ravel() & has_chain
        assert interior.sum() > 20, component
        for name in ("motion", "motion_prev"):
            valid = _flat(layers[f"{component}.{name}_valid"])[:, 0]
            assert (valid[interior] == 1).mean() > 0.95, (component, name)
            # Zero up to float precision (the chains are re-traced in float32).
            assert np.abs(_flat(layers[f"{component}.{name}"])[valid > 0]).max() < 1e-2, (component, name)


def test_ends_of_the_animation_and_single_frame_jobs(tmp_path):
    frames = 4
    loaded = load_scene(_write_scene(tmp_path, FLOOR + MIRROR + _box((0, 0.2, 0.8))))
    animation = _animation(frames, [_move_track("box", frames, (0.2, 0, 0))])
    for t, missing, present in ((0, "motion_prev", "motion"), (frames - 1, "motion", "motion_prev")):
        layers = motion_layers(loaded, animation, t, frames, ["diffuse_direct"], {"reflection": "R"})
        for component in ("diffuse_direct", "reflection"):
            assert not layers[f"{component}.{missing}"].any() and not layers[f"{component}.{missing}_valid"].any()
            assert layers[f"{component}.{present}_valid"].any()
    # A job of frames 1:3 of the animation: frame 1's previous frame is not rendered.
    layers = motion_layers(loaded, animation, 1, range(1, 3), ["diffuse_direct"], {})
    assert not layers["diffuse_direct.motion_prev_valid"].any() and layers["diffuse_direct.motion_valid"].all()
    assert motion_layers(loaded, animation, 0, 1, ["diffuse_direct"], {"reflection": "R"}) == {}
    with pytest.raises(ValueError, match="kind"):
        motion_layers(loaded, animation, 1, frames, [], {"reflection": "X"})
    with pytest.raises(ValueError, match="outside"):
        motion_layers(loaded, animation, 7, frames, ["diffuse_direct"], {})


def test_motion_leaves_the_scene_at_frame_t_and_skips_specular_work_when_not_asked(tmp_path):
    frames, t = 5, 2
    loaded = load_scene(_write_scene(tmp_path, FLOOR + MIRROR + _box((0, 0.2, 0.8))))
    animation = _animation(frames, [_camera_track(frames, (0, 0.6, 3.5), (0.4, 0.7, 3.3)),
                                    _move_track("box", frames, (0.3, 0, 0))])
    loaded.set_frame(animation, t)
    expected = {key: np.array(loaded.params[key]) for key in loaded.params.keys()
                if key.endswith(("to_world", "vertex_positions"))}
    updates = len(loaded.frame_update_seconds)
    timings = {}
    motion_layers(loaded, animation, t, frames, ["diffuse_direct"], {}, timings=timings)
    assert timings["specular_s"] == 0 and len(loaded.frame_update_seconds) - updates <= 1
    motion_layers(loaded, animation, t, frames, ["diffuse_direct"], {"reflection": "R"}, timings=timings)
    assert timings["specular_s"] > 0
    for key, value in expected.items():
        np.testing.assert_array_equal(np.array(loaded.params[key]), value, err_msg=key)


# ---------------------------------------------------------------------------- path-space motion


MIRROR_Z, MIRROR_HALF = -1.0, (1.6, 1.0)
MIRROR = f"""<shape type="rectangle" id="mirror">
    <transform name="to_world"><scale x="{MIRROR_HALF[0]}" y="{MIRROR_HALF[1]}"/>
      <translate y="0.6" z="{MIRROR_Z}"/></transform>
    <bsdf type="conductor"/></shape>"""
GLASS_BALL = f"""<shape type="sphere" id="glass">
    <point name="center" x="0.5" y="0.05" z="0.2"/><float name="radius" value="0.4"/>
    <bsdf type="dielectric"><float name="int_ior" value="{GLASS_IOR}"/></bsdf></shape>"""


def _mirrored_image(loaded, animation, t, points, half=MIRROR_HALF):
    """Closed form for the plane mirror z = MIRROR_Z: a point is seen where its mirror
    image is, if the ray towards the image crosses the mirror inside its extent.
    Returns the raster position and how far inside the mirror's border the ray
    crosses (negative: outside)."""
    image = points * [1, 1, -1] + [0, 0, 2 * MIRROR_Z]
    origin = loaded.sensor_to_world(animation, t)[:3, 3]
    crossing = origin + (image - origin) * ((MIRROR_Z - origin[2]) / (image[:, 2] - origin[2]))[:, None]
    inside_by = np.minimum(half[0] - np.abs(crossing[:, 0]), half[1] - np.abs(crossing[:, 1] - 0.6))
    return _numpy_project(loaded, animation, t, image), inside_by


def _reflections_at_t(loaded, animation, t):
    loaded.set_frame(animation, t)
    xs, ys = _pixel_centres()
    ends, end_ids, signature = _trace_chains(loaded.scene, xs, ys, "R", {"mirror"})
    return xs, ys, ends, end_ids, signature


def _seen_through_mirror(loaded, animation, t, raster, targets, target_ids, within=1e-2):
    """Whether the chain through raster positions at frame t ends on the targets'
    shapes within `within` of them (nothing occludes the mirrored point)."""
    loaded.set_frame(animation, t)
    ends, end_ids, signature = _trace_chains(loaded.scene, raster[:, 0], raster[:, 1], "R", {"mirror"})
    return (signature != "") & (end_ids == target_ids) & (np.linalg.norm(ends - targets, axis=1) < within)


def test_plane_mirror_motion_is_the_motion_of_the_mirrored_point(tmp_path):
    frames, t = 5, 2
    # Seen obliquely, the box's reflection is beside the box, not hidden behind it.
    loaded = load_scene(_write_scene(tmp_path, FLOOR + MIRROR + FRONT_WALL + _box((-0.3, 0.5, 0.3), 0.25),
                                     origin=(1.6, 0.8, 2.4), target=(-0.4, 0.4, -1)))
    animation = _animation(frames, [_camera_track(frames, (1.6, 0.8, 2.4), (1.2, 1.0, 2.3), target=(-0.4, 0.4, -1)),
                                    _move_track("box", frames, (0.8, 0.3, 0.4), angle=60)])
    layers = motion_layers(loaded, animation, t, frames, ["diffuse_direct"], {"reflection": "R"})
    xs, ys, ends, end_ids, signature = _reflections_at_t(loaded, animation, t)
    chain = signature != ""
    mirror_interior = _interior(np.where(chain, "m", "").reshape(HEIGHT, WIDTH)).ravel()
    end_interior = _interior(end_ids.reshape(HEIGHT, WIDTH)).ravel()
    assert {"box", "floor", "front"} <= set(end_ids[chain])
    for neighbour, name in ((t + 1, "motion"), (t - 1, "motion_prev")):
        moved = ends.copy()
        for shape_id in ("box", "floor", "front"):
            pick = chain & (end_ids == shape_id)
            moved[pick] = _move(loaded, animation, shape_id, t, neighbour, ends[pick])
        image, inside_by = _mirrored_image(loaded, animation, neighbour, moved)
        unoccluded = _seen_through_mirror(loaded, animation, neighbour, image, moved, end_ids)
        seen = (inside_by > 0.02) & unoccluded
        # Hidden across the whole pixel (the layer's samples are jittered in it): half
        # a pixel away from the mirrored position the end shape is not seen either.
        hidden = ~unoccluded
        for offset in ((0.5, 0), (-0.5, 0), (0, 0.5), (0, -0.5)):
            hidden &= ~_seen_through_mirror(loaded, animation, neighbour, image + offset, moved, end_ids, within=np.inf)
        loaded.set_frame(animation, t)
        expected = image - np.c_[xs, ys]
        got, valid = _flat(layers[f"reflection.{name}"]), _flat(layers[f"reflection.{name}_valid"])[:, 0]
        judged = chain & mirror_interior & end_interior & seen
        assert judged.sum() > 200
        assert np.median(np.linalg.norm(expected[judged], axis=1)) > 0.5
        assert (valid[judged] == 1).mean() > 0.9, name
        compare = judged & (valid == 1)
        error = np.linalg.norm(got[compare] - expected[compare], axis=1)
        assert np.median(error) < 0.05, name
        assert np.percentile(error, 95) < 0.3, name
        # Where the mirrored point is outside the mirror or hidden at the neighbour
        # frame, nothing valid may be claimed.
        gone = chain & mirror_interior & end_interior & ((inside_by < -0.02) | ((inside_by > 0.02) & hidden))
        assert gone.sum() > 5 and not (valid[gone] > 0.5).any(), name
        box = compare & (end_ids == "box")
        assert box.sum() > 10 and np.median(np.linalg.norm(got[box] - expected[box], axis=1)) < 0.05


def test_reflection_that_leaves_the_mirror_is_invalid_not_wrong(tmp_path):
    frames, t = 3, 1
    half = (0.7, 0.5)
    small = MIRROR.replace(f'x="{MIRROR_HALF[0]}" y="{MIRROR_HALF[1]}"', f'x="{half[0]}" y="{half[1]}"')
    assert small != MIRROR
    loaded = load_scene(_write_scene(tmp_path, FLOOR + small + _box((-0.2, 0.5, 0.1), 0.25), origin=(1.6, 0.8, 2.4),
                                     target=(-0.4, 0.4, -1)))
    animation = _animation(frames, [_move_track("box", frames, (0.4, 0, 0))])
    layers = motion_layers(loaded, animation, t, frames, [], {"reflection": "R"})
    xs, ys, ends, end_ids, signature = _reflections_at_t(loaded, animation, t)
    on_box = (signature != "") & (end_ids == "box")
    assert on_box.sum() > 30
    valid = _flat(layers["reflection.motion_valid"])[:, 0]
    got = _flat(layers["reflection.motion"])
    moved = _move(loaded, animation, "box", t, t + 1, ends[on_box])
    image, inside_by = _mirrored_image(loaded, animation, t + 1, moved, half=half)
    left = np.flatnonzero(on_box)[inside_by < -0.02]
    assert left.size > 10  # the box really leaves the mirror
    assert not (valid[left] > 0).any()
    kept = inside_by > 0.02
    good = kept & (valid[on_box] == 1)
    assert good.sum() > 5, (kept.sum(), left.size, on_box.sum(), np.unique(valid[on_box], return_counts=True))
    expected = image[good] - np.c_[xs, ys][on_box][good]
    assert np.median(np.linalg.norm(got[on_box][good] - expected, axis=1)) < 0.05


def _check_against_oracle(loaded, animation, t, layers, component, kind, specular_ids, min_valid=0.8) -> int:
    """Checks both neighbours; returns how many pixels' chains are gone at the neighbour
    (judged to be invalid there), for the tests that expect some."""
    gone_pixels = 0
    for neighbour, name in ((t + 1, "motion"), (t - 1, "motion_prev")):
        oracle, exists, has_chain = _oracle_motion(loaded, animation, t, neighbour, kind, specular_ids)
        got, valid = _flat(layers[f"{component}.{name}"]), _flat(layers[f"{component}.{name}_valid"])[:, 0]
        chain_interior = _interior(np.where(has_chain, "c", "").reshape(HEIGHT, WIDTH)).ravel() & has_chain
        judged = chain_interior & exists
        assert judged.sum() > 40, name
        assert np.median(np.linalg.norm(oracle[judged], axis=1)) > 0.5, name  # something moves
        assert (valid[judged] > 0).mean() > min_valid, name
        compare = judged & (valid == 1)
        error = np.linalg.norm(got[compare] - oracle[compare], axis=1)
        assert np.median(error) < 0.5, name
        assert np.percentile(error, 90) < 1.0, name
        # No valid motion where the chain no longer exists at the neighbour frame.
        gone = chain_interior & ~exists
        if gone.any():
            assert (valid[gone] > 0.5).mean() < 0.1, name
        gone_pixels += int(gone.sum())
    return gone_pixels


def test_curved_mirror_motion_matches_the_brute_force_oracle(tmp_path):
    frames, t = 5, 2
    ball = """<shape type="sphere" id="chrome">
      <point name="center" x="0" y="0.3" z="-0.2"/><float name="radius" value="0.7"/>
      <bsdf type="conductor"/></shape>"""
    loaded = load_scene(_write_scene(tmp_path, FLOOR + BACK_WALL + ball + _box((0.6, 0.0, 1.0), 0.25),
                                     origin=(0, 0.9, 3.0), target=(0, 0.3, 0), fov=35))
    animation = _animation(frames, [_camera_track(frames, (0, 0.9, 3.0), (0.5, 1.1, 2.8), target=(0, 0.3, 0)),
                                    _move_track("box", frames, (-0.6, 0.1, 0.2), angle=60),
                                    _move_track("chrome", frames, (0.15, 0.05, 0))])
    layers = motion_layers(loaded, animation, t, frames, [], {"reflection": "R"})
    gone = _check_against_oracle(loaded, animation, t, layers, "reflection", "R", {"chrome"})
    assert gone > 5  # chains that leave the mirror: judged invalid, not wrong


def test_glass_ball_over_a_textured_floor_matches_the_brute_force_oracle(tmp_path):
    frames, t = 5, 2
    loaded = load_scene(_write_scene(tmp_path, FLOOR + BACK_WALL + GLASS_BALL, origin=(0.3, 1.4, 2.4),
                                     target=(0.4, 0, 0.1), fov=35))
    # The ball moves 15% of its radius per frame (the studio scene's glass ball), the
    # camera drifts; what the ball shows of the floor moves several pixels a frame.
    animation = _animation(frames, [_camera_track(frames, (0.3, 1.4, 2.4), (0.1, 1.5, 2.3), target=(0.4, 0, 0.1)),
                                    _move_track("glass", frames, (-0.24, 0, 0.06))])
    layers = motion_layers(loaded, animation, t, frames, ["diffuse_direct"], {"transmission": "T", "reflection": "R"})
    _check_against_oracle(loaded, animation, t, layers, "transmission", "T", {"glass"})
    _check_against_oracle(loaded, animation, t, layers, "reflection", "R", {"glass"}, min_valid=0.6)


def _uv_sphere_obj(path, radius=0.6, rings=24, segments=48):
    """A triangulated sphere with per-vertex normals: a curved mirror made of a mesh,
    whose reflections follow its interpolated shading normals."""
    lines = []
    for i in range(rings + 1):
        theta = np.pi * i / rings
        for j in range(segments + 1):
            phi = 2 * np.pi * j / segments
            n = np.array([np.sin(theta) * np.cos(phi), np.cos(theta), np.sin(theta) * np.sin(phi)])
            lines.append("v {:.6f} {:.6f} {:.6f}".format(*(radius * n)))
            lines.append("vn {:.6f} {:.6f} {:.6f}".format(*n))
    row = segments + 1
    for i in range(rings):
        for j in range(segments):
            a, b, c, d = i * row + j + 1, i * row + j + 2, (i + 1) * row + j + 1, (i + 1) * row + j + 2
            if i > 0:
                lines.append(f"f {a}//{a} {b}//{b} {c}//{c}")
            if i < rings - 1:
                lines.append(f"f {b}//{b} {d}//{d} {c}//{c}")
    path.write_text("\n".join(lines) + "\n")


def test_curved_mesh_mirror_with_shading_normals_matches_the_brute_force_oracle(tmp_path):
    frames, t = 5, 2
    _uv_sphere_obj(tmp_path / "ball.obj")
    ball = """<shape type="obj" id="chrome"><string name="filename" value="ball.obj"/>
      <transform name="to_world"><translate y="0.3" z="-0.2"/></transform><bsdf type="conductor"/></shape>"""
    loaded = load_scene(_write_scene(tmp_path, FLOOR + BACK_WALL + ball + _box((0.6, 0.0, 1.0), 0.25),
                                     origin=(0, 0.9, 3.0), target=(0, 0.3, 0), fov=35))
    animation = _animation(frames, [_camera_track(frames, (0, 0.9, 3.0), (0.4, 1.0, 2.9), target=(0, 0.3, 0)),
                                    _move_track("box", frames, (-0.6, 0.1, 0.2), angle=60),
                                    _move_track("chrome", frames, (0.15, 0.05, 0), angle=40)])
    layers = motion_layers(loaded, animation, t, frames, [], {"reflection": "R"})
    gone = _check_against_oracle(loaded, animation, t, layers, "reflection", "R", {"chrome"})
    assert gone > 5  # chains that leave the mirror: judged invalid, not wrong


def test_a_sensor_without_a_perspective_projection_is_refused_by_name(tmp_path):
    path = _write_scene(tmp_path, FLOOR + _box((0, 0, 0)))
    (tmp_path / "scene.xml").write_text((tmp_path / "scene.xml").read_text().replace(
        '<sensor type="perspective">\n    <float name="fov" value="45"/>\n    <string name="fov_axis" value="x"/>',
        '<sensor type="orthographic">'))
    loaded = load_scene(path)
    with pytest.raises(ValueError, match="perspective or thinlens sensor"):
        motion_layers(loaded, _animation(3, []), 1, 3, ["diffuse_direct"], {})
