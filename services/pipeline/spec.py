"""The job spec (DESIGN.md, "REST API"), shared by the CLI, the API and the workers."""
from __future__ import annotations

import json
import re
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from services.scene.animation import AnimationSpec

DEFAULT_SPP = 16


def loads_user_json(text: str | bytes) -> Any:
    """json.loads for what a user sent: JSON nested deeper than the parser recurses
    (100 KB of '[') is a ValueError like any other malformed JSON, not the
    RecursionError json.loads raises, which reached the API's caller as a 500."""
    try:
        return json.loads(text)
    except RecursionError:
        raise ValueError("it is nested too deeply to parse") from None


class FilterSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    method: Literal["nlmeans", "none"] = "nlmeans"
    temporal: bool = True


class ComponentSpec(BaseModel):
    """One of a user's components: {"name": ..., "expression": ...}, or the pair
    [name, expression] that DESIGN.md's "(name, expression)" reads as."""
    model_config = ConfigDict(extra="forbid")
    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$")
    expression: str = Field(min_length=2)

    @model_validator(mode="before")
    @classmethod
    def _from_pair(cls, data):
        if isinstance(data, (list, tuple)):
            if len(data) != 2:
                raise ValueError(f"a component is [name, expression] or {{name, expression}}; got {len(data)} items")
            return {"name": data[0], "expression": data[1]}
        return data


class JobSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scene: str | None = Field(None, description="builtin:NAME, or absent when a bundle is uploaded")
    animation: AnimationSpec | None = None
    frames: str | None = Field(None, description="start:stop, stop exclusive; default the whole animation")
    spp: int = Field(DEFAULT_SPP, ge=1)
    resolution: tuple[int, int] | None = Field(None, description="width, height; default the scene's film")
    components: list[ComponentSpec] | None = None
    filter: FilterSpec = Field(default_factory=FilterSpec)
    priority: int = Field(0, ge=0, le=9)
    max_depth: int | None = Field(None, ge=1, description="default: the scene's integrator setting")

    @field_validator("frames")
    @classmethod
    def _frames_syntax(cls, value):
        if value is not None and not re.fullmatch(r"\d+:\d+", value):
            raise ValueError(f"frames must be start:stop, got {value!r}")
        if value is not None:
            start, stop = map(int, value.split(":"))
            if stop <= start:
                raise ValueError(f"frames {value!r} is empty or reversed (stop is exclusive)")
        return value

    @field_validator("resolution")
    @classmethod
    def _resolution_positive(cls, value):
        if value is not None and min(value) < 1:
            raise ValueError(f"resolution must be positive, got {list(value)}")
        return value

    @model_validator(mode="after")
    def _frames_within_animation(self):
        if self.frames is not None and self.animation is not None:
            stop = int(self.frames.split(":")[1])
            if stop > self.animation.frames:
                raise ValueError(f"frames {self.frames!r} run past the animation's {self.animation.frames} frames")
        return self

    @property
    def frame_range(self) -> range:
        if self.frames is not None:
            start, stop = map(int, self.frames.split(":"))
            return range(start, stop)
        return range(self.animation.frames if self.animation else 1)

    @property
    def frame_count(self) -> int:
        """How many frames: a Python int however many (len of a range past 2^63 raises)."""
        frames = self.frame_range
        return frames.stop - frames.start

    def check_limits(self, limits) -> None:
        """Raise ValueError naming the field when a configured limit is exceeded."""
        if self.spp > limits.spp:
            raise ValueError(f"spp {self.spp} is over the limit of {limits.spp}")
        if self.resolution and max(self.resolution) > limits.resolution:
            raise ValueError(f"resolution {list(self.resolution)} is over the limit of {limits.resolution} pixels a side")
        if self.frame_count > limits.frames:
            raise ValueError(f"{self.frame_count} frames is over the limit of {limits.frames}")
        if self.max_depth is not None and self.max_depth > limits.max_depth:
            raise ValueError(f"max_depth {self.max_depth} is over the limit of {limits.max_depth}")
