"""The in-process executor: a whole job on this machine, no Redis, no Celery (the
embedded default of `pathfarm run` and `pathfarm demo`).

It walks the same stage graph as the farm, with the same two lanes as the farm's
queues: one thread renders frames in order, the other runs flow, filter and
finalize as soon as their inputs land, so the filter of frame 3 runs while frame 9
renders. Stages already done in the job folder (their outputs exist) are not run
again: re-running an interrupted job resumes it.
"""
from __future__ import annotations

import os
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from services.pipeline.graph import RENDER_STAGES, StageGraph, TaskKey
from services.pipeline.runner import describe, execute
from services.pipeline.spec import JobSpec
from services.pipeline.state import (
    JobStateName,
    TaskRecord,
    job_state,
    now,
    rebuild_records,
    remaining_inputs,
    save_record,
)
from services.settings import get_settings
from services.store.layout import JobLayout


@dataclass(frozen=True)
class ProgressEvent:
    key: TaskKey
    state: str
    done: int
    total: int
    error: str | None = None


@dataclass
class JobResult:
    state: JobStateName
    records: dict[TaskKey, TaskRecord]
    seconds: float


LANES = ("render", "post")


def lane_of(key: TaskKey) -> str:
    return "render" if key.stage in RENDER_STAGES else "post"


class _Run:
    def __init__(self, layout: JobLayout, spec: JobSpec, progress, attempts: int, backoff_s: float):
        self.layout, self.spec, self.progress = layout, spec, progress
        self.attempts, self.backoff_s = attempts, backoff_s
        self.graph = StageGraph.for_spec(spec)
        # A new run forgets old failures: running again is how a CLI user retries.
        self.records = rebuild_records(layout, self.graph, keep_failures=False)
        self.remaining = remaining_inputs(self.graph, self.records)
        self.cond = threading.Condition()
        self.ready: dict[str, deque[TaskKey]] = {lane: deque() for lane in LANES}
        self.running = 0
        self.crash: BaseException | None = None
        for key in self.graph.tasks:
            if self.remaining.get(key) == 0:
                self._enqueue(key)

    def _enqueue(self, key: TaskKey) -> None:
        self.records[key].state = "queued"
        self.records[key].ready_at = now()
        self.ready[lane_of(key)].append(key)

    def _finished(self) -> bool:
        return self.running == 0 and not any(self.ready.values())

    def _done_count(self) -> int:
        return sum(r.state == "done" for r in self.records.values())

    def _report(self, key: TaskKey, state: str, error: str | None = None) -> None:
        if self.progress is not None:
            self.progress(ProgressEvent(key, state, self._done_count(), len(self.records), error))

    def lane(self, name: str) -> None:
        try:
            while True:
                with self.cond:
                    while not self.ready[name] and not self._finished() and self.crash is None:
                        self.cond.wait()
                    if not self.ready[name] or self.crash is not None:
                        return  # done, or another lane crashed: start nothing more
                    key = self.ready[name].popleft()
                    self.running += 1
                    record = self.records[key]
                    record.state, record.started = "running", now()
                    record.worker, record.pid = socket.gethostname(), os.getpid()
                self._report(key, "running")
                self._attempt_until_bounded(key, record)
        except BaseException as exc:  # a bug here must not leave the main thread waiting forever
            with self.cond:
                self.crash = exc
                self.cond.notify_all()

    def _attempt_until_bounded(self, key: TaskKey, record: TaskRecord) -> None:
        while True:
            record.attempts += 1
            try:
                seconds = execute(self.layout, self.spec, key, record.attempts)
            except Exception as exc:  # a stage's failure is data: record it, retry, or give up
                record.errors.append(describe(exc))
                record.error = record.errors[-1]
                if record.attempts < self.attempts:
                    time.sleep(self.backoff_s * 2 ** (record.attempts - 1))
                    continue
                record.state, record.finished = "failed", now()
                save_record(self.layout, key, record)
                with self.cond:
                    self.running -= 1
                    self.cond.notify_all()
                self._report(key, "failed", record.error)
                return
            self.records[key] = record.completed(seconds)
            save_record(self.layout, key, self.records[key])
            with self.cond:
                for dependent in self.graph.dependents(key):
                    if dependent not in self.remaining:
                        continue  # done already (its outputs were on disk)
                    self.remaining[dependent] -= 1
                    if self.remaining[dependent] == 0:
                        self._enqueue(dependent)
                self.running -= 1
                self.cond.notify_all()
            self._report(key, "done")
            return


def run_job(
    layout: JobLayout,
    spec: JobSpec,
    progress: Callable[[ProgressEvent], None] | None = None,
    *,
    attempts: int | None = None,
    backoff_s: float | None = None,
) -> JobResult:
    """Run every stage of the job in `layout` that is not done yet; returns the final
    state (done, or failed when a stage failed `attempts` times and blocked the rest)."""
    started = time.perf_counter()
    settings = get_settings()
    run = _Run(layout, spec, progress, attempts or settings.task_attempts,
               settings.retry_backoff_s if backoff_s is None else backoff_s)
    threads = [threading.Thread(target=run.lane, args=(lane,), name=f"pathfarm-{lane}", daemon=True) for lane in LANES]
    for thread in threads:
        thread.start()
    with run.cond:
        while not (run._finished() or run.crash):
            run.cond.wait(timeout=0.5)  # wake now and then so Ctrl-C reaches this thread
    # After a crash the other lane ends its stage and starts no other: no render may
    # still run in this process (Dr.Jit, the scene) once the caller has the error.
    for thread in threads:
        thread.join()
    if run.crash is not None:
        raise run.crash
    return JobResult(job_state(run.graph, run.records, cancelled=False), run.records, time.perf_counter() - started)
