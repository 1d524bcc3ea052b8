"""How the dashboard says things: durations, ages, and the parts of a job's status and
report that its pages show. Pure functions of what the API already returns."""
from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timezone

from services.pipeline.graph import TaskKey

GRID_STAGES = ("render", "flow", "filter")
# What a person reads in a cell; the API's state plus `queued` (dispatched, no worker yet).
CELL_GLYPHS = {"pending": "·", "queued": "○", "running": "◐", "done": "✓", "failed": "✕"}


def duration(seconds: float | None) -> str:
    """12.3 s, 4 min 05 s, 2 h 07 min; an em dash for unknown. A negative span reads
    0.0 s: it is two hosts' clocks apart (a worker's start against the API's now)."""
    if seconds is None or not math.isfinite(seconds):
        return "—"
    seconds = max(seconds, 0.0)
    if seconds < 10:
        return f"{seconds:.1f} s"
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    if minutes < 60:
        return f"{minutes} min {secs:02d} s"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes:02d} min"


def ago(epoch: float | None, now: float) -> str:
    if epoch is None:
        return "—"
    age = max(0.0, now - epoch)
    if age < 5:
        return "just now"
    if age < 60:
        return f"{age:.0f} s ago"
    if age < 3600:
        return f"{age // 60:.0f} min ago"
    if age < 86400:
        return f"{age // 3600:.0f} h ago"
    return f"{age // 86400:.0f} d ago"


def iso_utc(epoch: float | None) -> str:
    if epoch is None:
        return ""
    return datetime.fromtimestamp(epoch, tz=timezone.utc).isoformat(timespec="seconds")


def clock_utc(epoch: float | None) -> str:
    if epoch is None:
        return "—"
    return datetime.fromtimestamp(epoch, tz=timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def cell_state(stage: dict | None) -> str:
    """A stage view of the API -> the cell's state: pending, queued, running, done, failed;
    `none` where the stage does not exist (no flow out of the last frame)."""
    if stage is None:
        return "none"
    if stage["state"] == "pending" and stage.get("queued"):
        return "queued"
    return stage["state"]


def log_name(stage: str, t: int | None) -> str:
    """The API's log name: render-0003, finalize."""
    return TaskKey(stage, t).filename


@dataclass(frozen=True)
class Cell:
    stage: str
    t: int | None
    state: str
    label: str

    @property
    def task(self) -> str:
        return self.stage if self.t is None else f"{self.stage}:{self.t}"

    @property
    def glyph(self) -> str:
        return CELL_GLYPHS.get(self.state, "")


def grid_rows(status: dict) -> list[tuple[str, list[Cell]]]:
    """(stage, one cell per frame) for render, flow and filter; rows of stages the job
    does not have (no flow for a spatial-only filter) are left out."""
    rows = []
    for stage in GRID_STAGES:
        cells = []
        for frame in status["frames"]:
            state = cell_state(frame.get(stage))
            cells.append(Cell(stage, frame["t"], state, f"{stage} of frame {frame['t']}: {state}"))
        if any(cell.state != "none" for cell in cells):
            rows.append((stage, cells))
    return rows


def finalize_cell(status: dict) -> Cell:
    state = cell_state(status["finalize"])
    return Cell("finalize", None, state, f"finalize: {state}")


def report_components(report: dict | None) -> tuple[list[tuple[str, str, str]], list[tuple[str, str]]]:
    """(modelled as (component, light-path expression, why), dropped as (component,
    why)) from report.json's `components` and `dropped`."""
    if not report:
        return [], []
    modelled = [(name, str(about.get("expression") or ""), str(about.get("why") or ""))
                for name, about in (report.get("components") or {}).items()]
    dropped = [(name, str(why)) for name, why in (report.get("dropped") or {}).items()]
    return modelled, dropped


def flatten_figures(figures, prefix: str = "") -> list[tuple[str, str]]:
    """Speed/accuracy figures (any nesting of dicts and numbers) as (name, value) rows."""
    rows: list[tuple[str, str]] = []
    if isinstance(figures, dict):
        for key, value in figures.items():
            rows += flatten_figures(value, f"{prefix}{key} · " if isinstance(value, dict) else f"{prefix}{key}")
    elif isinstance(figures, float):
        rows.append((prefix, f"{figures:.4g}"))
    else:
        rows.append((prefix, str(figures)))
    return rows


# Where a report keeps its speed/accuracy figures, when the job measured them.
FIGURE_SECTIONS = ("quality", "tradeoff", "accuracy")


def report_figures(report: dict | None) -> list[tuple[str, str]]:
    if not report:
        return []
    rows = []
    for section in FIGURE_SECTIONS:
        if report.get(section):
            rows += flatten_figures(report[section], f"{section} · ")
    return rows
