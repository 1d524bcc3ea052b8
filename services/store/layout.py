"""Where a job's files live (DESIGN.md, "Stages and their data"). Paths are relative
to the job folder; TTTT is the frame number padded to four digits."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class JobLayout:
    root: Path

    @property
    def spec(self) -> Path:
        return self.root / "spec.json"

    @property
    def scene_dir(self) -> Path:
        """The job's own copy of the scene bundle (validated before Mitsuba sees it)."""
        return self.root / "scene"

    @property
    def report(self) -> Path:
        return self.root / "report.json"

    @property
    def logs_dir(self) -> Path:
        return self.root / "logs"

    def render(self, t: int) -> Path:
        return self.root / "render" / f"{t:04d}.exr"

    def flow(self, t: int) -> Path:
        """Flow between frames t and t+1 (forward and backward)."""
        return self.root / "flow" / f"{t:04d}.exr"

    def filtered(self, t: int) -> Path:
        return self.root / "filtered" / f"{t:04d}.exr"

    def preview(self, t: int) -> Path:
        return self.root / "preview" / f"{t:04d}.png"

    def noisy_preview(self, t: int) -> Path:
        return self.root / "preview" / f"{t:04d}-noisy.png"

    @property
    def contact_sheet(self) -> Path:
        return self.root / "preview" / "contact.png"

    @property
    def animation_mp4(self) -> Path:
        return self.root / "preview" / "animation.mp4"

    def log(self, stage: str, t: int | None = None) -> Path:
        name = stage if t is None else f"{stage}-{t:04d}"
        return self.logs_dir / f"{name}.log"
