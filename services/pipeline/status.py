"""A job's status as users see it (GET /jobs/{id}, the SSE stream, the CLI): state,
per-frame per-stage state, progress, ETA, timings and errors. Pure: built from the
records, wherever they came from (Redis, the in-process executor, or the files)."""
from __future__ import annotations

import time
from collections.abc import Mapping

from services.pipeline.graph import StageGraph, TaskKey
from services.pipeline.state import TaskRecord, job_state, stage_timings

# DESIGN.md's stage states: a stage dispatched but not yet started is still pending.
_SHOWN_STATE = {"ready": "pending", "queued": "pending"}


def stage_view(record: TaskRecord) -> dict:
    return {
        "state": _SHOWN_STATE.get(record.state, record.state),
        "queued": record.state in ("ready", "queued"),
        "attempts": record.attempts,
        "seconds": record.seconds,
        "started": record.started,
        "finished": record.finished,
        "worker": record.worker,
        "pid": record.pid,
        "error": record.error,
    }


def remaining_seconds(records: Mapping[TaskKey, TaskRecord], now: float) -> float | None:
    """Seconds until the stages not done yet are, from what the finished ones took: each
    at the mean of its stage's successful runs (of every stage's, where none of its
    kind has finished), a running one less the time it has run, and shared between
    as many workers as ever ran this job's stages at once (one at least: the
    count running now fell at each stage's end and nearly doubled the ETA until the
    next began). Only run time counts, so that neither a
    wait for workers nor the time a job lay failed before a retry inflates it (an ETA
    of the elapsed time over the stages done read 175 s a moment before the retried
    job was done); None before any stage has finished."""
    timings = stage_timings(records)
    if not timings:
        return None
    overall = sum(t["total_s"] for t in timings.values()) / sum(t["count"] for t in timings.values())
    remaining = 0.0
    for key, record in records.items():
        if record.state == "done":
            continue
        mean = timings[key.stage]["mean_s"] if key.stage in timings else overall
        if record.state == "running" and record.started is not None:
            remaining += max(mean - (now - record.started), 0.0)
        else:
            remaining += mean
    return remaining / max(_most_at_once(records, now), 1)


def _most_at_once(records: Mapping[TaskKey, TaskRecord], now: float) -> int:
    """The most stages whose last runs overlapped in time (a running one up to now)."""
    events = []
    for record in records.values():
        if record.started is None:
            continue
        end = record.finished if record.finished is not None else now if record.state == "running" else None
        if end is not None and end >= record.started:
            events += [(record.started, 1), (end, -1)]
    most = running = 0
    # An end sorts before a start at the same instant: back-to-back runs do not overlap.
    for _, change in sorted(events):
        running += change
        most = max(most, running)
    return most


def summarize(job, graph: StageGraph, records: Mapping[TaskKey, TaskRecord], cancelled: bool) -> dict:
    """`job` is a services.pipeline.jobs.Job."""
    records = {key: records.get(key, TaskRecord()) for key in graph.tasks}
    state = job_state(graph, records, cancelled)
    done = sum(record.state == "done" for record in records.values())
    total = len(records)
    frames = []
    for t in graph.frames:
        stages = {}
        for stage in ("render", "flow", "filter"):
            key = TaskKey(stage, t)
            if key in graph:
                stages[stage] = stage_view(records[key])
        frames.append({"t": t, **stages})
    started = [r.started for r in records.values() if r.started is not None]
    finished = [r.finished for r in records.values() if r.finished is not None]
    first = min(started) if started else None
    now = time.time()
    eta = remaining_seconds(records, now) if state in ("queued", "running") else None
    errors = [{"task": str(key), "stage": key.stage, "frame": key.t, "error": record.error, "attempts": record.attempts}
              for key, record in records.items() if record.state == "failed"]
    return {
        "id": job.id,
        "owner": job.owner,
        "state": state,
        "created": job.created,
        "priority": job.spec.priority,
        "scene": job.spec.scene,
        "frames": frames,
        "finalize": stage_view(records[TaskKey("finalize")]),
        "frame_range": [graph.frames.start, graph.frames.stop],
        "done": done,
        "total": total,
        "progress": done / total,
        "started": first,
        "finished": max(finished) if state == "done" and finished else None,
        "eta_s": eta,
        "eta_at": now if eta is not None else None,
        "timings": stage_timings(records),
        "errors": errors,
        "spec": job.spec.model_dump(mode="json"),
    }
