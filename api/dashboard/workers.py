"""The workers seen in the last minute and what each is doing.

The farm's workers answer Celery's remote control (workers/celery_app.py keeps it on
for cancel), so asking them `active` is both the heartbeat and the answer to "doing
what": each live worker replies with the tasks it runs. Each answer is remembered in
Redis (`pathfarm:dashboard:workers`, one field per worker) so that a worker that stops
answering, killed say, stays listed as last seen N s ago for a minute, whichever API
process served the page. Asking costs INSPECT_TIMEOUT_S, so answers are reused for
ASK_EVERY_S; a task the ledger no longer has running is not shown, however fresh the
answer. Start times come from the ledger (epoch seconds, the same clock for all);
another owner's job is shown as busy, not named.
"""
from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

import redis

from api.deps import find_job_cached
from services.pipeline.graph import TaskKey
from workers import scheduler
from workers.celery_app import TASK_NAMES, app

SEEN_WINDOW_S = 60.0
INSPECT_TIMEOUT_S = 1.0
ASK_EVERY_S = 2.0
# A busy worker may miss one answer; one that missed a few in a row is not answering.
ANSWERING_WITHIN_S = 3 * ASK_EVERY_S
SEEN_KEY = "pathfarm:dashboard:workers"
STAGE_OF_TASK = {name: stage for stage, name in TASK_NAMES.items()}


@dataclass(frozen=True)
class Activity:
    stage: str
    t: int | None
    job_id: str | None = None  # None when the job is not the viewer's
    started: float | None = None

    @property
    def label(self) -> str:
        return self.stage if self.t is None else f"{self.stage} of frame {self.t}"


@dataclass(frozen=True)
class WorkerSeen:
    name: str
    seen: float
    answering: bool
    activities: tuple[Activity, ...]


def tasks_from_reply(active: list[dict]) -> list[dict]:
    """A worker's `active` reply -> [{stage, t, job}] for the farm's stage tasks."""
    tasks = []
    for request in active or []:
        stage = STAGE_OF_TASK.get(request.get("name"))
        args = request.get("args") or []
        if stage is None or len(args) < 3:
            continue
        tasks.append({"stage": stage, "t": args[2], "job": args[0]})
    return tasks


def merge(remembered: dict[str, dict], replies: dict[str, list[dict]], now: float) -> dict[str, dict]:
    """What is known of each worker after this round of answers: those that answered,
    with their tasks, and those that answered within SEEN_WINDOW_S, as they were."""
    merged = {name: seen for name, seen in remembered.items() if now - seen["seen"] <= SEEN_WINDOW_S}
    for name, active in replies.items():
        merged[name] = {"seen": now, "tasks": tasks_from_reply(active)}
    return merged


class WorkerWatch:
    def __init__(self):
        self._lock = threading.Lock()
        self._asked_at = 0.0

    def _client(self) -> redis.Redis:
        return scheduler.ledger().redis

    def _ask(self, now: float) -> None:
        replies = app.control.inspect(timeout=INSPECT_TIMEOUT_S).active() or {}
        client = self._client()
        remembered = {name: json.loads(value) for name, value in client.hgetall(SEEN_KEY).items()}
        merged = merge(remembered, replies, now)
        with client.pipeline(transaction=True) as pipe:
            pipe.delete(SEEN_KEY)
            if merged:
                pipe.hset(SEEN_KEY, mapping={name: json.dumps(seen) for name, seen in merged.items()})
            pipe.execute()

    def seen(self, owner: str) -> list[WorkerSeen]:
        """Workers seen within SEEN_WINDOW_S, busiest and most recently seen first."""
        now = time.time()
        with self._lock:
            if now - self._asked_at >= ASK_EVERY_S:
                self._ask(now)
                self._asked_at = now
        remembered = {name: json.loads(value) for name, value in self._client().hgetall(SEEN_KEY).items()}
        workers = []
        for name, seen in remembered.items():
            if now - seen["seen"] > SEEN_WINDOW_S:
                continue
            activities = tuple(a for a in (_activity(task, owner) for task in seen["tasks"]) if a is not None)
            workers.append(WorkerSeen(name, seen["seen"], now - seen["seen"] <= ANSWERING_WITHIN_S, activities))
        return sorted(workers, key=lambda w: (not w.activities, not w.answering, -w.seen, w.name))


def _activity(task: dict, owner: str) -> Activity | None:
    """The task as the viewer may see it; None when the ledger says it is no longer
    running (the answer it came from is up to ASK_EVERY_S old) or its job is gone."""
    job = find_job_cached(str(task["job"]))
    if job is None:
        return None
    record = scheduler.ledger().record(job.id, TaskKey(task["stage"], task["t"]))
    if record is not None and record.state != "running":
        return None
    mine = job.owner == owner
    return Activity(task["stage"], task["t"], job.id if mine else None, record.started if record else None)


watch = WorkerWatch()
