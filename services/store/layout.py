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
    def meta(self) -> Path:
        """Who owns the job and when it was made (job.json; never changes after creation)."""
        return self.root / "job.json"

    @property
    def state_dir(self) -> Path:
        """One record per finished or failed stage instance: attempts, timings, errors."""
        return self.root / "state"

    def task_record(self, name: str) -> Path:
        """`name` is a stage instance's file name, e.g. `render-0003` or `finalize`."""
        return self.state_dir / f"{name}.json"

    @property
    def cancelled_marker(self) -> Path:
        return self.state_dir / "cancelled"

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

    @property
    def job_entries(self) -> list[Path]:
        """What a job writes at the top of its folder, job.json aside."""
        return [self.spec, self.state_dir, self.scene_dir, self.report, self.logs_dir, self.render(0).parent,
                self.flow(0).parent, self.filtered(0).parent, self.preview(0).parent]

    @property
    def written_folders(self) -> list[Path]:
        """Every folder whose files the stages write (atomically, `store/atomic.py`)."""
        return [self.root, self.state_dir, self.render(0).parent, self.flow(0).parent, self.filtered(0).parent,
                self.preview(0).parent]

    def log(self, name: str) -> Path:
        """`name` is a stage instance's file name, as for `task_record`."""
        return self.logs_dir / f"{name}.log"
