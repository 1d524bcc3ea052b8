"""The stage graph of a job (DESIGN.md, "Stages and their data").

For frames start..stop-1, neighbours clamped at the ends of the job's range:

    render(t)   needs nothing but the scene
    flow(t)     needs render(t), render(t+1)                    (t < stop-1)
    filter(t)   needs render(t-1..t+1) and flow(t-1), flow(t)   where they exist
    finalize    needs every filter(t)

A stage becomes ready the moment its own inputs exist, so the filter of frame 3 may
run while frame 9 still renders. A filter that is spatial only (no temporal window, or
no filtering at all) reads render(t) alone and the job has no flow stage.

The graph is pure: both executors (in-process and Celery) walk the same one, and the
files a stage writes (`outputs`) are what says it is done.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from services.pipeline.spec import JobSpec
from services.store.layout import JobLayout

STAGES = ("render", "flow", "filter", "finalize")
RENDER_STAGES = frozenset({"render"})


@dataclass(frozen=True, order=True)
class TaskKey:
    """One stage instance: `render:3`, `flow:3` (frames 3 and 4), `filter:3`, `finalize`."""

    stage: str
    t: int | None = None

    def __post_init__(self):
        if self.stage not in STAGES:
            raise ValueError(f"unknown stage {self.stage!r} (stages: {', '.join(STAGES)})")
        if (self.stage == "finalize") != (self.t is None):
            raise ValueError(f"stage {self.stage!r} {'takes no' if self.stage == 'finalize' else 'needs a'} frame number")

    def __str__(self) -> str:
        return self.stage if self.t is None else f"{self.stage}:{self.t}"

    @property
    def filename(self) -> str:
        """The name used for its log and state record: `render-0003`, `finalize`."""
        return self.stage if self.t is None else f"{self.stage}-{self.t:04d}"

    @classmethod
    def parse(cls, text: str) -> TaskKey:
        stage, sep, frame = text.partition(":")
        return cls(stage, int(frame) if sep else None)


class StageGraph:
    def __init__(self, frames: range, temporal: bool):
        if len(frames) == 0 or frames.step != 1:
            raise ValueError(f"a job needs a non-empty contiguous frame range, got {frames}")
        self.frames = frames
        # With one frame there is no neighbour to flow to, whatever the filter asks.
        self.temporal = temporal and len(frames) > 1
        self._deps: dict[TaskKey, tuple[TaskKey, ...]] = {}
        first, last = frames.start, frames.stop - 1
        for t in frames:
            self._deps[TaskKey("render", t)] = ()
        if self.temporal:
            for t in range(first, last):
                self._deps[TaskKey("flow", t)] = (TaskKey("render", t), TaskKey("render", t + 1))
        for t in frames:
            if self.temporal:
                renders = [TaskKey("render", s) for s in range(max(first, t - 1), min(last, t + 1) + 1)]
                flows = [TaskKey("flow", s) for s in (t - 1, t) if first <= s < last]
                self._deps[TaskKey("filter", t)] = tuple(renders + flows)
            else:
                self._deps[TaskKey("filter", t)] = (TaskKey("render", t),)
        self._deps[TaskKey("finalize")] = tuple(TaskKey("filter", t) for t in frames)
        dependents: dict[TaskKey, list[TaskKey]] = {key: [] for key in self._deps}
        for key, deps in self._deps.items():
            for dep in deps:
                dependents[dep].append(key)
        self._dependents = {key: tuple(value) for key, value in dependents.items()}

    @classmethod
    def for_spec(cls, spec: JobSpec) -> StageGraph:
        temporal = spec.filter.method == "nlmeans" and spec.filter.temporal
        return cls(spec.frame_range, temporal)

    @property
    def tasks(self) -> list[TaskKey]:
        """Every stage instance, in an order where each comes after its inputs."""
        return list(self._deps)

    def __contains__(self, key: TaskKey) -> bool:
        return key in self._deps

    def __len__(self) -> int:
        return len(self._deps)

    def deps(self, key: TaskKey) -> tuple[TaskKey, ...]:
        return self._deps[key]

    def dependents(self, key: TaskKey) -> tuple[TaskKey, ...]:
        return self._dependents[key]

    def roots(self) -> list[TaskKey]:
        return [key for key, deps in self._deps.items() if not deps]


def outputs(layout: JobLayout, key: TaskKey) -> list[Path]:
    """The files a stage instance writes; all of them present means it is done. The
    report is finalize's last write, so the contact sheet exists whenever it does."""
    if key.stage == "render":
        return [layout.render(key.t)]
    if key.stage == "flow":
        return [layout.flow(key.t)]
    if key.stage == "filter":
        return [layout.filtered(key.t), layout.preview(key.t), layout.noisy_preview(key.t)]
    return [layout.contact_sheet, layout.report]


def is_done(layout: JobLayout, key: TaskKey) -> bool:
    # is_file, not exists: a directory squatting on an output path is not an output.
    return all(path.is_file() for path in outputs(layout, key))
