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
    elapsed = (time.time() - first) if first is not None and state in ("queued", "running") else None
    eta = elapsed * (total - done) / done if elapsed is not None and done else None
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
        "timings": stage_timings(records),
        "errors": errors,
        "spec": job.spec.model_dump(mode="json"),
    }
