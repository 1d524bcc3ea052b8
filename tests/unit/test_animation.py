"""The animation spec: validation with clear errors, and its evaluation (interpolation,
holds, pivots, look_at), checked as numbers and, through the loader, on real scenes."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
from pydantic import ValidationError

from services.mitsuba_env import mitsuba
from services.scene.animation import (
    AnimationSpec,
    axis_angle_matrix,
    look_at_matrix,
    offset_matrix,
    track_pose,
)
from services.scene.loader import load_scene


def spec(*tracks, frames=24) -> AnimationSpec:
    return AnimationSpec.model_validate({"frames": frames, "tracks": list(tracks)})


def rotation_angle(r: np.ndarray) -> float:
    return math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(r) - 1) / 2))))


# --- validation ---------------------------------------------------------------------


@pytest.mark.parametrize("document, expected", [
    ({"tracks": [{"target": "ball", "keys": []}]}, "track 'ball' has no keys"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 4}, {"frame": 4}]}]}, "key frames must increase, got 4 then 4"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 5}, {"frame": 2}]}]}, "key frames must increase, got 5 then 2"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 0, "translate": [0, float("nan"), 0]}]}]}, "nan is not a finite number"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 0, "scale": float("inf")}]}]}, "inf is not a finite number"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 0, "rotate": {"axis": [0, 1, 0], "angle": float("-inf")}}]}]},
     "-inf is not a finite number"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 0, "rotate": {"axis": [0, 0, 0], "angle": 3}}]}]},
     "rotate axis is the zero vector"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 0, "scale": 0}]}]}, "scale must be positive"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": -1}]}]}, "greater than or equal to 0"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 0, "look_at": {"origin": [0, 0, 1], "target": [0, 0, 0]}}]}]},
     "look_at is only for the sensor"),
    ({"tracks": [{"target": "sensor", "keys": [{"frame": 0, "look_at": {"origin": [0, 0, 1], "target": [0, 0, 1]}}]}]},
     "look_at origin and target coincide"),
    ({"tracks": [{"target": "sensor", "keys": [{"frame": 0, "look_at": {"origin": [0, 0, 0], "target": [0, 2, 0]}}]}]},
     "look_at up is parallel to the view direction"),
    ({"tracks": [{"target": "sensor", "keys": [
        {"frame": 0, "look_at": {"origin": [0, 0, 1], "target": [0, 0, 0]}}, {"frame": 3, "translate": [1, 0, 0]}]}]},
     "use look_at or translate/rotate keys, not both"),
    ({"tracks": [{"target": "sensor", "keys": [
        {"frame": 0, "look_at": {"origin": [0, 0, 1], "target": [0, 0, 0]}}, {"frame": 3}]}]},
     "every key needs a look_at once one has it (missing at frames [3])"),
    ({"tracks": [{"target": "sensor", "keys": [{"frame": 0, "scale": 2}]}]}, "scale does not apply to a camera"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 0}]}, {"target": "ball", "keys": [{"frame": 1}]}]},
     "two tracks animate 'ball'"),
    ({"tracks": [{"target": "ball", "keys": [{"frame": 0, "spin": 3}]}]}, "Extra inputs are not permitted"),
    ({"frames": 0}, "greater than or equal to 1"),
])
def test_bad_specs_are_rejected_with_a_clear_message(document, expected):
    with pytest.raises(ValidationError) as error:
        AnimationSpec.model_validate(document)
    assert expected in str(error.value)


@pytest.mark.parametrize("second_key, words", [
    ({"origin": [0, 0, 0], "target": [0, 0, 4]}, "look_at origin and target coincide"),  # swapped through frame 1
    ({"origin": [0, 0, 4], "target": [0, 0, 0], "up": [0, -1, 0]}, "look_at up is the zero vector"),  # flipped
])
def test_a_camera_degenerate_between_sound_keys_is_refused_naming_the_frame(second_key, words):
    animation = AnimationSpec.model_validate({"frames": 3, "tracks": [{"target": "sensor", "keys": [
        {"frame": 0, "look_at": {"origin": [0, 0, 4], "target": [0, 0, 0]}}, {"frame": 2, "look_at": second_key}]}]})
    animation.check_cameras(range(0, 1))  # frame 1 is no frame of these
    with pytest.raises(ValueError, match=f"sensor track at frame 1, between its keys: {words}"):
        animation.check_cameras(range(0, 3))


def test_non_finite_numbers_in_json_text_are_rejected():
    text = '{"frames": 4, "tracks": [{"target": "ball", "keys": [{"frame": 0, "translate": [NaN, 0, 0]}]}]}'
    with pytest.raises(ValidationError, match="nan is not a finite number"):
        AnimationSpec.model_validate(json.loads(text))


def test_unknown_target_is_rejected_naming_the_scene_ids():
    loaded = load_scene("builtin:diffuse-box", resolution=(8, 6))
    animation = spec({"target": "teapot", "keys": [{"frame": 0}]})
    with pytest.raises(ValueError) as error:
        loaded.set_frame(animation, 0)
    assert "animation target 'teapot' is not an object of the scene" in str(error.value)
    assert "block" in str(error.value) and "floor" in str(error.value)


def test_spheres_refuse_non_uniform_scale():
    loaded = load_scene("builtin:studio", resolution=(8, 6))
    with pytest.raises(ValueError, match="'glass_ball' frame 5: a sphere can only be scaled uniformly"):
        loaded.check_animation(spec({"target": "glass_ball", "keys": [{"frame": 0}, {"frame": 5, "scale": [1, 2, 1]}]}))


# --- evaluation (pure) ------------------------------------------------------------


def test_translation_interpolates_linearly_and_holds_outside_the_keys():
    track = spec({"target": "ball", "keys": [
        {"frame": 4, "translate": [1, 0, 0]}, {"frame": 8, "translate": [3, 2, 0]}, {"frame": 12}]}).tracks[0]
    expected = {0: [1, 0, 0], 4: [1, 0, 0], 5: [1.5, 0.5, 0], 6.5: [2.25, 1.25, 0], 8: [3, 2, 0],
                10: [1.5, 1, 0], 12: [0, 0, 0], 40: [0, 0, 0]}
    for t, value in expected.items():
        np.testing.assert_allclose(track_pose(track, t).translate, value, atol=1e-12, err_msg=f"frame {t}")


def test_missing_attributes_are_identity_at_that_key():
    track = spec({"target": "ball", "keys": [
        {"frame": 0, "translate": [2, 0, 0]}, {"frame": 10, "rotate": {"axis": [0, 0, 1], "angle": 90}, "scale": 3}]}).tracks[0]
    middle = track_pose(track, 5)
    np.testing.assert_allclose(middle.translate, [1, 0, 0])
    np.testing.assert_allclose(middle.scale, [2, 2, 2])
    assert rotation_angle(middle.rotation) == pytest.approx(45)


def test_rotation_about_one_axis_interpolates_the_angle_beyond_180():
    track = spec({"target": "ball", "keys": [
        {"frame": 0}, {"frame": 4, "rotate": {"axis": [0, 2, 0], "angle": 360}}]}).tracks[0]
    for t, degrees in ((1, 90), (2, 180), (3, 270)):
        np.testing.assert_allclose(track_pose(track, t).rotation, axis_angle_matrix([0, 1, 0], degrees), atol=1e-12)
    np.testing.assert_allclose(track_pose(track, 1).rotation @ [1, 0, 0], [0, 0, -1], atol=1e-12)  # right-handed


def test_a_zero_degree_key_about_another_axis_is_no_rotation():
    """0° about x then 270° about y turns as 0° about y would: +135° at the middle, not
    the slerp's short way round (−45°)."""
    for first in ({"frame": 0}, {"frame": 0, "rotate": {"axis": [1, 0, 0], "angle": 0}}):
        track = spec({"target": "ball", "keys": [first, {"frame": 10, "rotate": {"axis": [0, 1, 0], "angle": 270}}]}).tracks[0]
        np.testing.assert_allclose(track_pose(track, 5).rotation, axis_angle_matrix([0, 1, 0], 135), atol=1e-12)


def test_rotation_between_different_axes_is_slerped():
    track = spec({"target": "ball", "keys": [
        {"frame": 0, "rotate": {"axis": [1, 0, 0], "angle": 90}},
        {"frame": 2, "rotate": {"axis": [0, 1, 0], "angle": 90}}]}).tracks[0]
    r0, r1 = axis_angle_matrix([1, 0, 0], 90), axis_angle_matrix([0, 1, 0], 90)
    middle = track_pose(track, 1).rotation
    np.testing.assert_allclose(middle @ middle.T, np.eye(3), atol=1e-12)
    # Halfway along the geodesic: equally far from both ends, half the total angle.
    total = rotation_angle(r1 @ r0.T)
    assert rotation_angle(middle @ r0.T) == pytest.approx(total / 2)
    assert rotation_angle(r1 @ middle.T) == pytest.approx(total / 2)


def test_offsets_turn_and_scale_about_the_pivot():
    track = spec({"target": "ball", "keys": [
        {"frame": 0, "rotate": {"axis": [0, 0, 1], "angle": 90}, "scale": 2, "translate": [0, 0, 5]}]}).tracks[0]
    pivot = np.array([1.0, 1.0, 0.0])
    m = offset_matrix(track_pose(track, 0), pivot)
    np.testing.assert_allclose(m @ [*pivot, 1], [1, 1, 5, 1], atol=1e-12)  # the pivot only translates
    np.testing.assert_allclose(m @ [2, 1, 0, 1], [1, 3, 5, 1], atol=1e-12)  # +x from the pivot -> +2y
    assert np.array_equal(offset_matrix(track_pose(spec({"target": "b", "keys": [{"frame": 0}]}).tracks[0], 0), pivot),
                          np.eye(4))


def test_look_at_matches_mitsuba():
    mi = mitsuba()
    origin, target, up = [1.0, 2.0, 3.0], [0.5, 0.0, -1.0], [0.1, 1.0, 0.0]
    ours = look_at_matrix(origin, target, up)
    theirs = np.array(mi.ScalarTransform4f().look_at(origin=origin, target=target, up=up).matrix, dtype=np.float64)
    np.testing.assert_allclose(ours, theirs, atol=1e-6)


def test_look_at_keys_interpolate_origin_and_target():
    track = spec({"target": "sensor", "keys": [
        {"frame": 0, "look_at": {"origin": [0, 0, 4], "target": [0, 0, 0]}},
        {"frame": 10, "look_at": {"origin": [2, 0, 4], "target": [1, 0, 0]}}]}).tracks[0]
    origin, target, _ = track_pose(track, 5).look_at
    np.testing.assert_allclose(origin, [1, 0, 4])
    np.testing.assert_allclose(target, [0.5, 0, 0])


def test_time_must_be_finite():
    track = spec({"target": "ball", "keys": [{"frame": 0}]}).tracks[0]
    with pytest.raises(ValueError, match="frame time nan is not a finite number"):
        track_pose(track, float("nan"))


# --- evaluation on loaded scenes -------------------------------------------------


def vertices(loaded, shape_id: str) -> np.ndarray:
    return np.array(loaded.params[f"{shape_id}.vertex_positions"], dtype=np.float64).reshape(-1, 3)


def test_mesh_rotates_about_its_bounding_box_centre():
    loaded = load_scene("builtin:diffuse-box", resolution=(8, 6))
    before = vertices(loaded, "block")
    centre = (before.min(axis=0) + before.max(axis=0)) / 2
    animation = spec({"target": "block", "keys": [{"frame": 0}, {"frame": 2, "rotate": {"axis": [0, 1, 0], "angle": 90}}]})
    loaded.set_frame(animation, 2)
    after = vertices(loaded, "block")
    expected = (before - centre) @ axis_angle_matrix([0, 1, 0], 90).T + centre
    np.testing.assert_allclose(after, expected, atol=1e-5)
    bbox = loaded.scene.shapes()[loaded.shape_ids.index("block")].bbox()
    np.testing.assert_allclose((np.array(bbox.min) + np.array(bbox.max)) / 2, centre, atol=1e-5)
    # Normals turned with the mesh.
    normals = np.array(loaded.params["block.vertex_normals"]).reshape(-1, 3)
    np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-5)
    loaded.set_frame(animation, 1)
    np.testing.assert_allclose(vertices(loaded, "block"),
                               (before - centre) @ axis_angle_matrix([0, 1, 0], 45).T + centre, atol=1e-5)


def test_object_transform_moves_points_between_frames():
    loaded = load_scene("builtin:diffuse-box", resolution=(8, 6))
    animation = loaded.default_animation
    before = vertices(loaded, "block")
    homogeneous = np.c_[before, np.ones(len(before))]
    for t in (2, 3):
        loaded.set_frame(animation, t)
        at_t = (loaded.object_transform(animation, "block", t) @ homogeneous.T).T[:, :3]
        np.testing.assert_allclose(vertices(loaded, "block"), at_t, atol=1e-5)
    step = loaded.object_transform(animation, "block", 3) @ np.linalg.inv(loaded.object_transform(animation, "block", 2))
    at_2 = np.c_[(loaded.object_transform(animation, "block", 2) @ homogeneous.T).T[:, :3], np.ones(len(before))]
    np.testing.assert_allclose((step @ at_2.T).T[:, :3], vertices(loaded, "block"), atol=1e-5)
    np.testing.assert_array_equal(loaded.object_transform(animation, "floor", 3), np.eye(4))
    np.testing.assert_array_equal(loaded.object_transform(animation, "", 3), np.eye(4))
    with pytest.raises(ValueError, match="'teapot' is not an object of scene 'diffuse-box'"):
        loaded.object_transform(animation, "teapot", 3)


def test_sphere_moves_through_its_to_world():
    loaded = load_scene("builtin:studio", resolution=(8, 6))
    ball = loaded.scene.shapes()[loaded.shape_ids.index("glass_ball")]
    centre = (np.array(ball.bbox().min) + np.array(ball.bbox().max)) / 2
    animation = spec({"target": "glass_ball", "keys": [{"frame": 0}, {"frame": 4, "translate": [0.8, 0, 0], "scale": 1.5}]})
    loaded.set_frame(animation, 2)
    bbox = ball.bbox()
    np.testing.assert_allclose((np.array(bbox.min) + np.array(bbox.max)) / 2, centre + [0.4, 0, 0], atol=1e-5)
    np.testing.assert_allclose(np.array(bbox.max) - np.array(bbox.min), 2 * 0.38 * 1.25, rtol=1e-5)


def test_sensor_follows_look_at_keys_and_offsets():
    loaded = load_scene("builtin:cornell-glass", resolution=(8, 6))
    animation = loaded.default_animation
    loaded.set_frame(animation, 23)
    camera = np.array(loaded.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    np.testing.assert_allclose(camera, look_at_matrix([0.3, 0.08, 3.85], [0, -0.05, 0], [0, 1, 0]), atol=1e-6)
    np.testing.assert_allclose(loaded.sensor_to_world(animation, 23), camera, atol=1e-6)
    loaded.set_frame(None, 0)
    as_loaded = np.array(loaded.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    np.testing.assert_allclose(as_loaded[:3, 3], [0, 0, 3.9], atol=1e-6)
    # Offsets move the camera on top of its loaded pose: a world-space translation and a
    # turn about its own position.
    offsets = spec({"target": "sensor", "keys": [{"frame": 0}, {"frame": 2, "translate": [0, 1, 0],
                                                                  "rotate": {"axis": [0, 1, 0], "angle": 90}}]})
    loaded.set_frame(offsets, 2)
    moved = np.array(loaded.sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
    np.testing.assert_allclose(moved[:3, 3], [0, 1, 3.9], atol=1e-6)
    np.testing.assert_allclose(moved[:3, 2], axis_angle_matrix([0, 1, 0], 90) @ as_loaded[:3, 2], atol=1e-6)
    np.testing.assert_allclose(loaded.object_transform(offsets, "sensor", 2) @ as_loaded, moved, atol=1e-6)


def test_frame_zero_with_identity_keys_is_the_scene_as_loaded():
    mi = mitsuba()
    loaded = load_scene("builtin:studio", resolution=(24, 16))
    animation = loaded.default_animation
    before_vertices = vertices(loaded, "plastic_block").copy()
    before_ball = np.array(loaded.params["glass_ball.to_world"].matrix)
    as_loaded = np.array(mi.render(loaded.scene, spp=2, seed=3))
    # The studio's camera track starts off the loaded pose: compare objects only, the
    # sensor with an animation that keys it at its loaded place.
    objects_only = AnimationSpec.model_validate({**animation.model_dump(), "tracks": [
        t.model_dump() for t in animation.tracks if t.target != "sensor"]})
    loaded.set_frame(objects_only, 0)
    np.testing.assert_array_equal(np.array(mi.render(loaded.scene, spp=2, seed=3)), as_loaded)
    loaded.set_frame(objects_only, 10)
    assert not np.array_equal(vertices(loaded, "plastic_block"), before_vertices)
    assert not np.array_equal(np.array(loaded.params["glass_ball.to_world"].matrix), before_ball)
    loaded.set_frame(objects_only, 0)
    np.testing.assert_array_equal(vertices(loaded, "plastic_block"), before_vertices)
    np.testing.assert_array_equal(np.array(loaded.params["glass_ball.to_world"].matrix), before_ball)
    np.testing.assert_array_equal(np.array(mi.render(loaded.scene, spp=2, seed=3)), as_loaded)


def test_a_frame_that_cannot_be_evaluated_leaves_the_scene_untouched():
    loaded = load_scene("builtin:cornell-glass", resolution=(8, 6))
    through_target = spec(
        {"target": "sensor", "keys": [
            {"frame": 0, "look_at": {"origin": [0, 0, 3], "target": [0, 0, 0]}},
            {"frame": 3, "look_at": {"origin": [0, 0, -3], "target": [0, 0, 0]}}]},
        {"target": "glass_ball", "keys": [{"frame": 0}, {"frame": 3, "translate": [0.5, 0, 0]}]})
    ball_before = np.array(loaded.params["glass_ball.to_world"].matrix)
    # sound at every frame (the spec checks those), through the target half-way between 1 and 2
    with pytest.raises(ValueError, match="look_at origin and target coincide at \\[0.0, 0.0, 0.0\\]"):
        loaded.set_frame(through_target, 1.5)
    np.testing.assert_array_equal(np.array(loaded.params["glass_ball.to_world"].matrix), ball_before)
    loaded.set_frame(through_target, 3)
    np.testing.assert_allclose(np.array(loaded.sensor.world_transform().matrix).reshape(4, 4)[:3, 3], [0, 0, -3], atol=1e-6)
