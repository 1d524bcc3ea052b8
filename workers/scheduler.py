"""The farm's scheduler glue: put a job's stage graph into Redis and publish what is
ready, publish dependents as inputs land, cancel, retry, rebuild after Redis lost its
data or a message, and read a job's status. Used by the API, `pathfarm run` (with a
farm) and the tasks themselves."""
from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

from services.pipeline.graph import StageGraph, TaskKey
from services.pipeline.jobs import Job, clear_cancelled, iter_jobs, mark_cancelled
from services.pipeline.state import (TERMINAL_JOB_STATES, TaskRecord, job_state, load_record, now, rebuild_records,
                                     remaining_inputs)
from services.pipeline.status import summarize
from services.store.atomic import remove_leftover_temporaries
from workers.broker import message_id, messages_present
from workers.celery_app import TASK_NAMES, app, broker_priority, queue_for, redis_url
from workers.ledger import Ledger, connect

log = logging.getLogger("pathfarm.scheduler")
RECONCILE_LOCK = "pathfarm:reconcile"
STALE_READY_S = 30.0  # publishing takes milliseconds; a claim this old lost its publisher
CONFIRM_FORGOTTEN_S = 5.0  # a job its creator is submitting right now shows in Redis by then
# A message is out of the broker's keys only between a worker's BRPOP and its write to
# `unacked`, milliseconds: one still missing this much later was lost.
CONFIRM_LOST_S = 5.0

_ledger: Ledger | None = None
_ledger_lock = threading.Lock()


def _forget_ledger_in_child() -> None:
    """A pool process forked while another thread of its parent held the lock would
    wait on it for ever; it makes a client of its own anyway."""
    global _ledger, _ledger_lock
    _ledger, _ledger_lock = None, threading.Lock()


os.register_at_fork(after_in_child=_forget_ledger_in_child)


def ledger() -> Ledger:
    global _ledger
    with _ledger_lock:
        if _ledger is None:
            _ledger = Ledger(connect(redis_url()))
        return _ledger


def publish(job_id: str, root: str, priority: int, gen: str, keys: tuple[TaskKey, ...] | list[TaskKey]) -> None:
    """Send one message per stage instance, then record them as queued."""
    for key in keys:
        app.send_task(TASK_NAMES[key.stage], args=[job_id, root, key.t, gen], task_id=message_id(job_id, gen, key),
                      queue=queue_for(key.stage), priority=broker_priority(priority))
    ledger().mark_sent(job_id, gen, list(keys))


def submit(job: Job, *, keep_failures: bool = True) -> str:
    """(Re)build the job's live state from its files and publish every stage whose
    inputs are all there. A new generation: messages of an older one are ignored."""
    graph = StageGraph.for_spec(job.spec)
    records = rebuild_records(job.layout, graph, keep_failures=keep_failures)
    remaining = remaining_inputs(graph, records)
    ready = [key for key in graph.tasks if remaining.get(key) == 0 and records[key].state == "pending"]
    landed = now()
    for key in ready:
        records[key].state, records[key].ready_at = "ready", landed
    gen = uuid.uuid4().hex[:12]
    root = str(job.layout.root.resolve())
    ledger().init_job(job.id, gen, root, job.spec.priority, job.owner, records, remaining)
    publish(job.id, root, job.spec.priority, gen, ready)
    return gen


def cancel(job: Job) -> None:
    """Stop the job: the marker file (which outlives Redis), then the ledger, which
    makes queued messages no-ops, then a revoke that kills its running stages."""
    mark_cancelled(job)
    running = ledger().cancel(job.id)
    if running:
        app.control.revoke(running, terminate=True, signal="SIGKILL")


def retry(job: Job) -> None:
    """Run the failed stages again (and whatever waited on them); done work stays."""
    graph = StageGraph.for_spec(job.spec)
    for key in graph.tasks:
        record = load_record(job.layout, key)
        if record is not None and record.state == "failed":
            job.layout.task_record(key.filename).unlink(missing_ok=True)
    # Nothing of a failed or cancelled job runs (a cancel SIGKILLs its stages, which
    # leaves their temporaries behind).
    remove_leftover_temporaries(job.layout.written_folders)
    clear_cancelled(job)
    submit(job, keep_failures=False)


def forget(job: Job) -> None:
    cancel(job)
    ledger().forget(job.id)


def live_records(job: Job, graph: StageGraph):
    """(records, cancelled, live): from Redis when it knows the job, else from files."""
    live = ledger().read(job.id)
    if live is None:
        return rebuild_records(job.layout, graph), job.cancelled, False
    meta, records = live
    return records, meta.get("cancelled") == "1" or job.cancelled, True


def status(job: Job) -> dict:
    graph = StageGraph.for_spec(job.spec)
    records, cancelled, live = live_records(job, graph)
    summary = summarize(job, graph, records, cancelled)
    summary["live"] = live
    return summary


def watch(job: Job, interval_s: float = 0.25) -> Iterator[dict]:
    """Yield the status whenever it changes, until the job ends. Resubmits the job if
    Redis forgot it (lost its data) while it was not finished."""
    seen = None
    while True:
        version = ledger().version(job.id)
        if version is None:
            current = status(job)
            if current["state"] in TERMINAL_JOB_STATES:
                yield current
                return
            log.warning("Redis holds no state for job %s; rebuilding it from the store", job.id)
            submit(job)
            continue
        if version != seen:
            seen = version
            current = status(job)
            yield current
            if current["state"] in TERMINAL_JOB_STATES:
                return
        time.sleep(interval_s)


def _finished_on_disk(job: Job) -> bool:
    if job.layout.report.exists() or job.cancelled:  # the cheap answers first
        return True
    graph = StageGraph.for_spec(job.spec)
    return job_state(graph, rebuild_records(job.layout, graph), False) in TERMINAL_JOB_STATES


def reconcile_all(store: Path | None = None) -> list[str]:
    """Repair what a dead process or a lost message left undone, under a Redis lock
    (one at a time), and return the ids of the jobs it touched:
    - resubmit every unfinished job of the store that Redis knows nothing of (Redis
      lost its data, or the API died between creating and submitting a job). A job is
      taken as forgotten only when Redis still lacks it CONFIRM_FORGOTTEN_S after first
      seen so: a job being created has its files a moment before its state;
    - send again the message of every stage the broker lost (`queued`, or claimed
      `ready` long ago by a publisher that died), when it is still missing
      CONFIRM_LOST_S after first seen missing. One that is there is never sent twice:
      a second message for a running stage would count its worker as lost."""
    client = ledger().redis
    if not client.set(RECONCILE_LOCK, "1", nx=True, ex=120):
        return []
    touched = []
    try:
        forgotten, waiting = [], {}
        for job in iter_jobs(store):
            live = ledger().read(job.id)
            if live is None:
                if not _finished_on_disk(job):
                    forgotten.append(job)
                continue
            keys = _awaiting_a_worker(*live)
            if keys:
                waiting[job.id] = (job, live[0], keys)
        touched += _resend_lost(waiting)
        if forgotten:
            time.sleep(CONFIRM_FORGOTTEN_S)
        for job in forgotten:
            if ledger().version(job.id) is not None or not job.layout.meta.exists():
                continue
            log.warning("rebuilding job %s from the store", job.id)
            submit(job)
            touched.append(job.id)
    finally:
        client.delete(RECONCILE_LOCK)
    return touched


def _awaiting_a_worker(meta: dict[str, str], records: dict[TaskKey, TaskRecord]) -> list[TaskKey]:
    """The stages whose message should be in the broker: queued ones, and those claimed
    `ready` longer ago than a publisher takes (a younger claim is being published now)."""
    if meta.get("cancelled") == "1":
        return []
    return [key for key, record in records.items()
            if record.state == "queued"
            or (record.state == "ready" and record.ready_at is not None and now() - record.ready_at > STALE_READY_S)]


def _resend_lost(waiting: dict[str, tuple[Job, dict[str, str], list[TaskKey]]]) -> list[str]:
    missing = _missing_messages(waiting)
    if not missing:
        return []
    time.sleep(CONFIRM_LOST_S)
    still = _missing_messages({job_id: waiting[job_id] for job_id in missing})
    touched = []
    for job_id, keys in missing.items():
        job, meta, _ = waiting[job_id]
        live = ledger().read(job_id)  # after the broker's answer: a stage done meanwhile is no longer waiting
        if live is None or live[0].get("gen") != meta["gen"]:
            continue
        lost = [key for key in _awaiting_a_worker(*live) if key in keys and key in still.get(job_id, ())]
        if lost:
            log.warning("sending %s of job %s again: the broker lost its message", ", ".join(map(str, lost)), job_id)
            publish(job_id, meta["root"], job.spec.priority, meta["gen"], lost)
            touched.append(job_id)
    return touched


def _missing_messages(waiting: dict[str, tuple[Job, dict[str, str], list[TaskKey]]]) -> dict[str, list[TaskKey]]:
    ids = {message_id(job_id, meta["gen"], key): (job_id, key)
           for job_id, (_, meta, keys) in waiting.items() for key in keys}
    present = messages_present(ledger().redis, list(ids))
    missing: dict[str, list[TaskKey]] = {}
    for id_, (job_id, key) in ids.items():
        if id_ not in present:
            missing.setdefault(job_id, []).append(key)
    return missing
