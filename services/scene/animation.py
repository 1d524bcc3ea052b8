"""The animation spec (DESIGN.md, "Animation spec"): tracks of keys on scene objects
or the sensor, interpolated linearly in the frame number and held outside the keys.

A key is a whole pose offset: whatever it leaves out is the identity at that key
(no translation, no rotation, scale 1). So `{"frame": 0}` followed by
`{"frame": 10, "rotate": ...}` turns the object from its loaded pose, and frame 0
of an animation whose first keys are all identity is the scene exactly as loaded.

Offsets sit on top of the object's own transform as loaded: the point x of an
object (world space, as loaded) is at

    M(t) x,   M(t) = Translate(translate) · Translate(c) · R(rotate) · S(scale) · Translate(-c)

at frame t, where c is the pivot (the centre of the object's bounding box as
loaded; the camera position for the sensor). Rotation angles are interpolated
linearly when neighbouring keys share an axis (so a 0 -> 360 degree key pair spins a
full turn); keys with different axes are interpolated by quaternion slerp.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, ValidationError, model_validator


def _finite(values):
    seq = values if isinstance(values, (list, tuple)) else [values]
    for v in seq:
        if not math.isfinite(v):
            raise ValueError(f"{v} is not a finite number")
    return values


Vec3 = Annotated[tuple[float, float, float], AfterValidator(_finite)]
Finite = Annotated[float, AfterValidator(_finite)]

# Directions closer than this (relative) to parallel are treated as parallel.
_PARALLEL_TOLERANCE = 1e-9


def _norm(v) -> float:
    return math.sqrt(sum(x * x for x in v))


class LookAt(BaseModel):
    model_config = ConfigDict(extra="forbid")
    origin: Vec3
    target: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)

    @model_validator(mode="after")
    def _non_degenerate(self):
        d = [t - o for t, o in zip(self.target, self.origin)]
        if _norm(d) == 0:
            raise ValueError("look_at origin and target coincide")
        if _norm(self.up) == 0:
            raise ValueError("look_at up is the zero vector")
        cross = (d[1] * self.up[2] - d[2] * self.up[1], d[2] * self.up[0] - d[0] * self.up[2], d[0] * self.up[1] - d[1] * self.up[0])
        if _norm(cross) <= _PARALLEL_TOLERANCE * _norm(d) * _norm(self.up):
            raise ValueError("look_at up is parallel to the view direction")
        return self


class Rotate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    axis: Vec3
    angle: Finite = Field(description="degrees")

    @model_validator(mode="after")
    def _axis_nonzero(self):
        if _norm(self.axis) == 0:
            raise ValueError("rotate axis is the zero vector")
        return self


class Key(BaseModel):
    model_config = ConfigDict(extra="forbid")
    frame: int = Field(ge=0)
    translate: Vec3 | None = None
    rotate: Rotate | None = None
    scale: Finite | Vec3 | None = None
    look_at: LookAt | None = None

    @model_validator(mode="after")
    def _scale_positive(self):
        scales = self.scale if isinstance(self.scale, tuple) else ([self.scale] if self.scale is not None else [])
        if any(s <= 0 for s in scales):
            raise ValueError("scale must be positive")
        return self


class Track(BaseModel):
    model_config = ConfigDict(extra="forbid")
    target: str = Field(min_length=1, description="a scene object id (the XML id), or 'sensor'")
    keys: list[Key]

    @model_validator(mode="after")
    def _keys_valid(self):
        if not self.keys:
            raise ValueError(f"track {self.target!r} has no keys")
        frames = [k.frame for k in self.keys]
        for a, b in zip(frames, frames[1:]):
            if b <= a:
                raise ValueError(f"track {self.target!r}: key frames must increase, got {a} then {b}")
        with_look_at = [k.look_at is not None for k in self.keys]
        if self.target == "sensor":
            if any(with_look_at):
                if any(k.translate or k.rotate or k.scale is not None for k in self.keys):
                    raise ValueError("sensor track: use look_at or translate/rotate keys, not both")
                if not all(with_look_at):
                    missing = [k.frame for k in self.keys if k.look_at is None]
                    raise ValueError(f"sensor track: every key needs a look_at once one has it (missing at frames {missing})")
            if any(k.scale is not None for k in self.keys):
                raise ValueError("sensor track: scale does not apply to a camera; use translate/rotate or look_at")
        elif any(with_look_at):
            raise ValueError(f"track {self.target!r}: look_at is only for the sensor")
        return self

    @property
    def uses_look_at(self) -> bool:
        return self.keys[0].look_at is not None


class AnimationSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    frames: int = Field(1, ge=1)
    fps: Finite = Field(24.0, gt=0)
    tracks: list[Track] = Field(default_factory=list)

    @model_validator(mode="after")
    def _one_track_per_target(self):
        seen = set()
        for track in self.tracks:
            if track.target in seen:
                raise ValueError(f"two tracks animate {track.target!r}; merge their keys")
            seen.add(track.target)
        return self

    def check_cameras(self, frames: range) -> None:
        """Raise ValueError naming the frame where a look_at sensor track is degenerate
        at one of `frames`. Each key's look_at is checked alone; between two sound keys
        the camera can still pass through origin = target (keys that swap them) or a
        zero up (keys that flip it), and every frame's render would fail there. The
        job's frames (and their neighbours) are what is checked, never the whole
        animation, whose length no limit bounds."""
        for track in self.tracks:
            if not track.uses_look_at:
                continue
            for t in frames:
                origin, target, up = track_pose(track, t).look_at
                try:
                    LookAt(origin=tuple(origin), target=tuple(target), up=tuple(up))
                except ValidationError as error:
                    reason = error.errors()[0]["msg"].removeprefix("Value error, ")
                    raise ValueError(f"sensor track at frame {t}, between its keys: {reason}") from None

    def check_targets(self, scene_ids: set[str]) -> None:
        """Reject tracks whose target the scene does not have (names what it has)."""
        for track in self.tracks:
            if track.target != "sensor" and track.target not in scene_ids:
                known = ", ".join(sorted(scene_ids)) or "none"
                raise ValueError(f"animation target {track.target!r} is not an object of the scene (ids: {known}; "
                                 "the camera is 'sensor')")

    def track_for(self, target: str) -> Track | None:
        return next((track for track in self.tracks if track.target == target), None)


# --- evaluation -------------------------------------------------------------------


@dataclass(frozen=True)
class Pose:
    """A track evaluated at one time: the offset on top of the loaded transform, or,
    for look_at sensor tracks, the camera placement itself."""

    translate: np.ndarray  # (3,)
    rotation: np.ndarray  # (3, 3)
    scale: np.ndarray  # (3,)
    look_at: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def axis_angle_matrix(axis, degrees: float) -> np.ndarray:
    """Rodrigues' rotation (right-handed, counter-clockwise about `axis`); exactly the
    identity for a zero angle."""
    x, y, z = _unit(axis)
    theta = math.radians(degrees)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(theta) * k + (1.0 - math.cos(theta)) * (k @ k)


def _quaternion(axis, degrees: float) -> np.ndarray:
    half = math.radians(degrees) / 2
    return np.concatenate([[math.cos(half)], math.sin(half) * _unit(axis)])


def _quaternion_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def _slerp(q0: np.ndarray, q1: np.ndarray, w: float) -> np.ndarray:
    cos_omega = float(np.dot(q0, q1))
    if cos_omega < 0:  # q and -q are the same rotation: take the short way round
        q1, cos_omega = -q1, -cos_omega
    if cos_omega > 1 - 1e-12:
        q = (1 - w) * q0 + w * q1
        return q / np.linalg.norm(q)
    omega = math.acos(min(1.0, cos_omega))
    return (math.sin((1 - w) * omega) * q0 + math.sin(w * omega) * q1) / math.sin(omega)


def _interpolate_rotation(r0: Rotate | None, r1: Rotate | None, w: float) -> np.ndarray:
    # Zero degrees about any axis is no rotation: such a key is one without (its axis
    # made the spin to the next key go the long way, -45° where +135° was meant).
    r0 = None if r0 is not None and r0.angle == 0 else r0
    r1 = None if r1 is not None and r1.angle == 0 else r1
    if r0 is None and r1 is None:
        return np.eye(3)
    # A key without a rotation is zero degrees about its neighbour's axis.
    a0 = _unit(r0.axis if r0 is not None else r1.axis)
    a1 = _unit(r1.axis if r1 is not None else r0.axis)
    angle0 = r0.angle if r0 is not None else 0.0
    angle1 = r1.angle if r1 is not None else 0.0
    alignment = float(np.dot(a0, a1))
    if alignment > 1 - _PARALLEL_TOLERANCE:
        return axis_angle_matrix(a0, (1 - w) * angle0 + w * angle1)
    if alignment < -1 + _PARALLEL_TOLERANCE:
        return axis_angle_matrix(a0, (1 - w) * angle0 - w * angle1)
    return _quaternion_matrix(_slerp(_quaternion(a0, angle0), _quaternion(a1, angle1), w))


def _scale3(scale) -> np.ndarray:
    if scale is None:
        return np.ones(3)
    if isinstance(scale, tuple):
        return np.asarray(scale, dtype=np.float64)
    return np.full(3, float(scale))


def _key_pose(key: Key) -> Pose:
    look_at = None
    if key.look_at is not None:
        look_at = tuple(np.asarray(v, dtype=np.float64) for v in (key.look_at.origin, key.look_at.target, key.look_at.up))
    rotation = axis_angle_matrix(key.rotate.axis, key.rotate.angle) if key.rotate else np.eye(3)
    return Pose(np.asarray(key.translate or (0.0, 0.0, 0.0), dtype=np.float64), rotation, _scale3(key.scale), look_at)


def track_pose(track: Track, t: float) -> Pose:
    """The track at (possibly fractional) frame t: linear between keys, held outside."""
    if not math.isfinite(t):
        raise ValueError(f"frame time {t} is not a finite number")
    keys = track.keys
    if t <= keys[0].frame:
        return _key_pose(keys[0])
    if t >= keys[-1].frame:
        return _key_pose(keys[-1])
    i = max(j for j, key in enumerate(keys) if key.frame <= t)
    k0, k1 = keys[i], keys[i + 1]
    if t == k0.frame:
        return _key_pose(k0)
    w = (t - k0.frame) / (k1.frame - k0.frame)
    p0, p1 = _key_pose(k0), _key_pose(k1)
    look_at = None
    if p0.look_at is not None:
        look_at = tuple((1 - w) * a + w * b for a, b in zip(p0.look_at, p1.look_at))
    return Pose(
        translate=(1 - w) * p0.translate + w * p1.translate,
        rotation=_interpolate_rotation(k0.rotate, k1.rotate, w),
        scale=(1 - w) * p0.scale + w * p1.scale,
        look_at=look_at,
    )


def offset_matrix(pose: Pose, pivot) -> np.ndarray:
    """4x4 world-space M = T(translate) T(c) R S T(-c); exactly the identity for an
    identity pose, whatever the pivot."""
    c = np.asarray(pivot, dtype=np.float64)
    linear = pose.rotation @ np.diag(pose.scale)
    m = np.eye(4)
    m[:3, :3] = linear
    m[:3, 3] = pose.translate + c - linear @ c
    return m


def look_at_matrix(origin, target, up) -> np.ndarray:
    """Camera-to-world with Mitsuba's convention (columns: left, up, forward, origin)."""
    origin = np.asarray(origin, dtype=np.float64)
    forward = np.asarray(target, dtype=np.float64) - origin
    if np.linalg.norm(forward) == 0:
        raise ValueError(f"look_at origin and target coincide at {origin.tolist()}")
    forward = forward / np.linalg.norm(forward)
    left = np.cross(np.asarray(up, dtype=np.float64), forward)
    if np.linalg.norm(left) <= _PARALLEL_TOLERANCE * np.linalg.norm(up):
        raise ValueError(f"look_at up {np.asarray(up).tolist()} is parallel to the view direction {forward.tolist()}")
    left = left / np.linalg.norm(left)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, np.cross(forward, left), forward, origin
    return m


def target_matrix(animation: AnimationSpec | None, target: str, t: float, pivot) -> np.ndarray:
    """The world-space offset M(t) of a non-sensor target (identity if unanimated)."""
    track = animation.track_for(target) if animation is not None else None
    if track is None:
        return np.eye(4)
    return offset_matrix(track_pose(track, t), pivot)


def sensor_matrix(animation: AnimationSpec | None, t: float, loaded_to_world: np.ndarray) -> np.ndarray:
    """Camera-to-world at frame t: look_at keys place the camera outright; offset keys
    move it about its own position, on top of the loaded transform."""
    track = animation.track_for("sensor") if animation is not None else None
    if track is None:
        return np.array(loaded_to_world, dtype=np.float64)
    pose = track_pose(track, t)
    if pose.look_at is not None:
        return look_at_matrix(*pose.look_at)
    return offset_matrix(pose, loaded_to_world[:3, 3]) @ loaded_to_world
