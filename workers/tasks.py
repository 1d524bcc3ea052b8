"""One Celery task per stage instance: render(t), flow(t, t+1), filter(t), finalize.

Each task asks the ledger whether to run (stale generation, cancelled, done already,
or out of attempts say no), runs the stage through the same runner as the in-process
executor, and on success lets the ledger decide, atomically, which dependents' last
input just landed; exactly those are published, by exactly this task.
"""
from __future__ import annotations

import logging
import os
import socket
import threading
from pathlib import Path

from celery.exceptions import Reject
from celery.signals import worker_ready

from services.pipeline.graph import StageGraph, TaskKey, is_done
from services.pipeline.runner import describe, execute
from services.pipeline.spec import JobSpec
from services.pipeline.state import save_record
from services.settings import get_settings
from services.store.layout import JobLayout
from workers import scheduler
from workers.celery_app import BROKER_ERRORS, TASK_NAMES, app
from workers.heartbeat import Heartbeat

log = logging.getLogger("pathfarm.tasks")
TASK_OPTIONS = dict(bind=True, acks_late=True, reject_on_worker_lost=True, max_retries=None, ignore_result=True)


def run_stage_task(task, job_id: str, root: str, key: TaskKey, gen: str) -> str:
    """Run the stage under the ledger's rules, its heartbeat (the message's lease, the
    job's cancel) beside it. If Redis stays away longer than the client rides out, the
    message goes back to its queue (Reject, requeue) instead of being acknowledged as
    failed: the stage is then simply delivered again."""
    delivery_tag = (task.request.properties or {}).get("delivery_tag")
    try:
        with Heartbeat(scheduler.ledger(), job_id, JobLayout(Path(root)), delivery_tag,
                       get_settings().visibility_timeout_s):
            return _run_stage_task(task, job_id, root, key, gen)
    except BROKER_ERRORS as error:
        log.warning("%s of job %s: Redis unavailable (%s); requeueing", key, job_id, error)
        raise Reject(str(error), requeue=True) from None


def _run_stage_task(task, job_id: str, root: str, key: TaskKey, gen: str) -> str:
    """Returns what happened (for the worker's log): ran, skipped, failed, or why not."""
    settings = get_settings()
    layout = JobLayout(Path(root))
    try:
        spec = JobSpec.model_validate_json(layout.spec.read_bytes())
    except FileNotFoundError:
        return "job deleted"
    dependents = StageGraph.for_spec(spec).dependents(key)
    ledger = scheduler.ledger()
    verdict = ledger.begin(job_id, gen, key, socket.gethostname(), os.getpid(), task.request.id or "",
                           settings.task_attempts, dependents)
    if verdict.status == "done":  # a redelivery: make sure its dependents went out
        scheduler.publish(job_id, root, spec.priority, gen, verdict.publish)
        return "duplicate"
    if verdict.status == "exhausted":
        save_record(layout, key, verdict.record)
        ledger.count(key.stage, "failed")
        return "failed: out of attempts"
    if verdict.status != "run":
        return verdict.status
    attempt = verdict.record.attempts
    seconds = None
    if not is_done(layout, key):  # outputs already there (rebuilt state): nothing to run
        try:
            seconds = execute(layout, spec, key, attempt)
        except Exception as exc:  # the stage's failure is data: count it, retry or give up
            if not layout.spec.exists():  # deleted while it ran: nothing to record it in
                return "job deleted"
            failure = ledger.fail_attempt(job_id, gen, key, describe(exc), settings.task_attempts, attempt)
            if failure.status == "failed":
                save_record(layout, key, failure.record)
                ledger.count(key.stage, "failed")
                return "failed"
            if failure.status == "retry":
                ledger.count(key.stage, "retried")
                raise task.retry(countdown=settings.retry_backoff_s * 2 ** (attempt - 1), max_retries=None)
            return failure.status
    # The store first: once the outputs are there, the record saying so must be too,
    # whatever kills this process next (a cancel's SIGKILL, say).
    done = verdict.record.completed(seconds)
    if seconds is not None or not layout.task_record(key.filename).exists():
        try:
            save_record(layout, key, done)
        except FileNotFoundError:
            return "job deleted"
    finished = ledger.finish(job_id, gen, key, seconds, dependents, finished=done.finished)
    if finished.status == "stale":
        return "stale"
    if finished.status == "ok":
        ledger.count(key.stage, "done")
        if seconds is not None:
            ledger.observe(key.stage, seconds)
    scheduler.publish(job_id, root, spec.priority, gen, finished.publish)
    return "ran" if seconds is not None else "skipped"


@app.task(name=TASK_NAMES["render"], **TASK_OPTIONS)
def render(self, job_id: str, root: str, t: int, gen: str) -> str:
    return run_stage_task(self, job_id, root, TaskKey("render", t), gen)


@app.task(name=TASK_NAMES["flow"], **TASK_OPTIONS)
def flow(self, job_id: str, root: str, t: int, gen: str) -> str:
    return run_stage_task(self, job_id, root, TaskKey("flow", t), gen)


@app.task(name=TASK_NAMES["filter"], **TASK_OPTIONS)
def filter_(self, job_id: str, root: str, t: int, gen: str) -> str:
    return run_stage_task(self, job_id, root, TaskKey("filter", t), gen)


@app.task(name=TASK_NAMES["finalize"], **TASK_OPTIONS)
def finalize(self, job_id: str, root: str, t: None, gen: str) -> str:
    return run_stage_task(self, job_id, root, TaskKey("finalize"), gen)


@worker_ready.connect
def _rebuild_forgotten_jobs(**_) -> None:
    """A worker coming up after Redis lost its data picks the store's unfinished jobs up."""
    def run():
        try:
            resubmitted = scheduler.reconcile_all()
        except Exception:  # recovery is best effort; the API retries it periodically
            log.exception("rebuilding jobs from the store failed")
            return
        if resubmitted:
            log.warning("resubmitted jobs %s from the store", ", ".join(resubmitted))

    threading.Thread(target=run, name="pathfarm-reconcile", daemon=True).start()
