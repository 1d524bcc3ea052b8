"""The animation spec (DESIGN.md, "Animation spec"): tracks of keys on scene objects
or the sensor, interpolated linearly in the frame number and held outside the keys."""
from __future__ import annotations

import math
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator


def _finite(values):
    seq = values if isinstance(values, (list, tuple)) else [values]
    for v in seq:
        if not math.isfinite(v):
            raise ValueError(f"{v} is not a finite number")
    return values


Vec3 = Annotated[tuple[float, float, float], AfterValidator(_finite)]
Finite = Annotated[float, AfterValidator(_finite)]


class LookAt(BaseModel):
    model_config = ConfigDict(extra="forbid")
    origin: Vec3
    target: Vec3
    up: Vec3 = (0.0, 1.0, 0.0)

    @model_validator(mode="after")
    def _non_degenerate(self):
        d = [t - o for t, o in zip(self.target, self.origin)]
        if sum(x * x for x in d) == 0:
            raise ValueError("look_at origin and target coincide")
        cross = (d[1] * self.up[2] - d[2] * self.up[1], d[2] * self.up[0] - d[0] * self.up[2], d[0] * self.up[1] - d[1] * self.up[0])
        if sum(x * x for x in cross) == 0:
            raise ValueError("look_at up is parallel to the view direction")
        return self


class Rotate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    axis: Vec3
    angle: Finite = Field(description="degrees")

    @model_validator(mode="after")
    def _axis_nonzero(self):
        if sum(a * a for a in self.axis) == 0:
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
    keys: list[Key] = Field(min_length=1)

    @model_validator(mode="after")
    def _keys_increasing(self):
        frames = [k.frame for k in self.keys]
        for a, b in zip(frames, frames[1:]):
            if b <= a:
                raise ValueError(f"track {self.target!r}: key frames must increase, got {a} then {b}")
        if self.target == "sensor":
            if any(k.translate or k.rotate or k.scale is not None for k in self.keys) and any(k.look_at for k in self.keys):
                raise ValueError("sensor track: use look_at or translate/rotate keys, not both")
        elif any(k.look_at for k in self.keys):
            raise ValueError(f"track {self.target!r}: look_at is only for the sensor")
        return self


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

    def check_targets(self, scene_ids: set[str]) -> None:
        """Reject tracks whose target the scene does not have (names what it has)."""
        for track in self.tracks:
            if track.target != "sensor" and track.target not in scene_ids:
                known = ", ".join(sorted(scene_ids)) or "none"
                raise ValueError(f"animation target {track.target!r} is not an object of the scene (ids: {known})")
