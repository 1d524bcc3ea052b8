"""Job and stage-instance state, and how it is rebuilt from the store.

The store is the truth: a stage whose outputs all exist is done, whatever any queue
or Redis says. Each finished or failed stage instance also leaves a small record
(`state/<name>.json`: attempts, timings, worker, errors) so a job's timings and its
failures survive the loss of every in-memory or Redis copy.

Stage states are those of DESIGN.md (pending, running, done, failed) plus `ready`
(its inputs landed, claimed for dispatch) and `queued` (dispatched, waiting for a
worker), both of which the API shows as pending.
"""
from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Literal

from pydantic import BaseModel, Field, field_validator

from services.pipeline.graph import StageGraph, TaskKey, is_done
from services.store.atomic import write_bytes_atomic
from services.store.layout import JobLayout

TaskStateName = Literal["pending", "ready", "queued", "running", "done", "failed"]
JobStateName = Literal["queued", "running", "done", "failed", "cancelled"]
JOB_STATES: tuple[str, ...] = ("queued", "running", "done", "failed", "cancelled")
TERMINAL_JOB_STATES = frozenset({"done", "failed", "cancelled"})
ACTIVE_JOB_STATES = tuple(state for state in JOB_STATES if state not in TERMINAL_JOB_STATES)  # what cancel applies to
RETRYABLE_JOB_STATES = ("failed", "cancelled")  # what retry applies to


class TaskRecord(BaseModel):
    state: TaskStateName = "pending"
    attempts: int = Field(0, description="times the stage was started (a lost worker counts too)")
    runs: int = Field(0, description="times the stage ran to completion; 1 for a healthy job")
    ready_at: float | None = Field(None, description="when its last input landed (epoch seconds)")
    started: float | None = None
    finished: float | None = None
    seconds: float | None = Field(None, description="wall time of the successful run")
    worker: str | None = None
    pid: int | None = None
    task_id: str | None = Field(None, description="the Celery task id of the current start (farm only)")
    error: str | None = Field(None, description="the last error, when it failed")
    errors: list[str] = Field(default_factory=list, description="every failed attempt's error, oldest first")

    @field_validator("errors", mode="before")
    @classmethod
    def _empty_lua_table(cls, value):
        # Redis' cjson writes an empty array back as {}: the same nothing.
        return [] if value == {} else value

    def completed(self, seconds: float | None) -> "TaskRecord":
        """This record once its stage is done: by a run of `seconds`, or, with None,
        found done (its outputs were there), which is no run."""
        done = self.model_copy(update={"state": "done", "finished": now(), "error": None})
        if seconds is not None:
            done.seconds, done.runs = seconds, done.runs + 1
        return done


def save_record(layout: JobLayout, key: TaskKey, record: TaskRecord) -> None:
    write_bytes_atomic(layout.task_record(key.filename), record.model_dump_json().encode())


def load_record(layout: JobLayout, key: TaskKey) -> TaskRecord | None:
    path = layout.task_record(key.filename)
    try:
        return TaskRecord.model_validate_json(path.read_bytes())
    except FileNotFoundError:
        return None
    except ValueError:
        return None  # a torn or foreign file says nothing; the outputs still do


def rebuild_records(layout: JobLayout, graph: StageGraph, *, keep_failures: bool = True) -> dict[TaskKey, TaskRecord]:
    """State from the files alone: outputs present -> done (with the saved timings if
    any), a saved failure -> failed (unless `keep_failures` is False, as on retry),
    anything else -> pending."""
    records: dict[TaskKey, TaskRecord] = {}
    for key in graph.tasks:
        saved = load_record(layout, key)
        if is_done(layout, key):
            record = saved if saved is not None and saved.state == "done" else TaskRecord()
            records[key] = record.model_copy(update={"state": "done"})
        elif keep_failures and saved is not None and saved.state == "failed":
            records[key] = saved
        else:
            records[key] = TaskRecord()
    return records


def remaining_inputs(graph: StageGraph, records: Mapping[TaskKey, TaskRecord]) -> dict[TaskKey, int]:
    """For every stage not done: how many of its inputs are not done yet."""
    return {
        key: sum(records[dep].state != "done" for dep in graph.deps(key))
        for key in graph.tasks
        if records[key].state != "done"
    }


def blocked(graph: StageGraph, records: Mapping[TaskKey, TaskRecord]) -> set[TaskKey]:
    """Stages that can never run because an input (directly or further up) failed."""
    stuck: set[TaskKey] = set()
    for key in graph.tasks:  # inputs come first, so one pass sees every upstream failure
        if records[key].state != "done" and any(records[dep].state == "failed" or dep in stuck for dep in graph.deps(key)):
            stuck.add(key)
    return stuck


def job_state(graph: StageGraph, records: Mapping[TaskKey, TaskRecord], cancelled: bool) -> JobStateName:
    """cancelled by request; done when finalize is; failed when a stage failed and
    nothing left can make progress; queued before any stage started; else running."""
    if cancelled:
        return "cancelled"
    states = [records[key].state for key in graph.tasks]
    if records[TaskKey("finalize")].state == "done":
        return "done"
    if "failed" in states:
        stuck = blocked(graph, records)
        progress_possible = any(
            records[key].state in ("pending", "ready", "queued", "running") and key not in stuck for key in graph.tasks
        )
        return "running" if progress_possible else "failed"
    if all(state in ("pending", "ready", "queued") for state in states):
        return "queued"
    return "running"


def stage_timings(records: Mapping[TaskKey, TaskRecord]) -> dict[str, dict[str, float]]:
    """Per stage: count, total, mean and max wall seconds of the successful runs."""
    by_stage: dict[str, list[float]] = {}
    for key, record in records.items():
        if record.state == "done" and record.seconds is not None:
            by_stage.setdefault(key.stage, []).append(record.seconds)
    return {
        stage: {"count": len(values), "total_s": sum(values), "mean_s": sum(values) / len(values), "max_s": max(values)}
        for stage, values in by_stage.items()
    }


def errors(records: Mapping[TaskKey, TaskRecord]) -> list[dict]:
    """Every failed attempt, including those a later attempt recovered from."""
    out = []
    for key, record in sorted(records.items()):
        for message in record.errors:
            out.append({"task": str(key), "stage": key.stage, "frame": key.t, "error": message,
                        "final": record.state == "failed" and message == record.error})
    return out


def now() -> float:
    """Epoch seconds to the millisecond: a timestamp then reads back the same from
    Redis' Lua (cjson keeps 14 significant digits) as from Python."""
    return round(time.time(), 3)
