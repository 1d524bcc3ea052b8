"""The ledger's Lua scripts on a real redis-server: exactly-once dispatch under
concurrent finishers, the bounded attempt counter, retries, stale generations,
cancellation. No workers: the scripts are called the way the tasks call them."""
from __future__ import annotations

import threading
import uuid

import pytest

from services.pipeline.graph import StageGraph, TaskKey
from services.pipeline.state import TaskRecord, remaining_inputs
from workers.ledger import Ledger, connect

pytestmark = pytest.mark.integration


@pytest.fixture
def ledger(redis_server):
    return Ledger(connect(redis_server.url.rsplit("/", 1)[0] + "/2"))


def _init(ledger: Ledger, frames: range = range(0, 4)) -> tuple[str, str, StageGraph]:
    graph = StageGraph(frames, temporal=True)
    records = {key: TaskRecord() for key in graph.tasks}
    for key in graph.roots():
        records[key].state = "queued"
    job_id, gen = uuid.uuid4().hex[:12], uuid.uuid4().hex[:12]
    ledger.init_job(job_id, gen, "/nowhere", 0, "alice", records, remaining_inputs(graph, records))
    return job_id, gen, graph


def _run(ledger, job_id, gen, graph, key, pid=1):
    verdict = ledger.begin(job_id, gen, key, "host", pid, f"celery-{key}", 3, graph.dependents(key))
    assert verdict.status == "run", verdict
    return ledger.finish(job_id, gen, key, 0.5, graph.dependents(key))


def test_the_last_input_to_land_dispatches_its_dependent_exactly_once(ledger):
    job_id, gen, graph = _init(ledger, range(0, 3))
    for t in range(3):
        ledger.begin(job_id, gen, TaskKey("render", t), "host", 10 + t, f"r{t}", 3, graph.dependents(TaskKey("render", t)))
    published: list[TaskKey] = []
    lock = threading.Lock()
    barrier = threading.Barrier(3)

    def finish(t):
        key = TaskKey("render", t)
        barrier.wait()
        verdict = ledger.finish(job_id, gen, key, 0.1, graph.dependents(key))
        with lock:
            published.extend(verdict.publish)

    threads = [threading.Thread(target=finish, args=(t,)) for t in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    # renders 0..2 done: flow 0 and flow 1 are ready, each claimed by exactly one finisher
    assert sorted(published) == [TaskKey("flow", 0), TaskKey("flow", 1)]
    _, records = ledger.read(job_id)
    assert records[TaskKey("flow", 0)].state == "ready" and records[TaskKey("flow", 0)].ready_at is not None
    assert records[TaskKey("filter", 0)].state == "pending"
    # a finish asked again (lost reply) changes nothing and hands back what is still unsent
    again = ledger.finish(job_id, gen, TaskKey("render", 1), 0.1, graph.dependents(TaskKey("render", 1)))
    assert again.status == "duplicate" and set(again.publish) == {TaskKey("flow", 0), TaskKey("flow", 1)}
    ledger.mark_sent(job_id, gen, published)
    assert ledger.read(job_id)[1][TaskKey("flow", 0)].state == "queued"
    redelivered = ledger.begin(job_id, gen, TaskKey("render", 1), "host", 99, "r1", 3, graph.dependents(TaskKey("render", 1)))
    assert redelivered.status == "done" and redelivered.publish == ()
    assert ledger.read(job_id)[1][TaskKey("render", 1)].runs == 1


def test_a_whole_job_walks_to_finalize(ledger):
    job_id, gen, graph = _init(ledger, range(0, 4))
    ready = list(graph.roots())
    ran = []
    while ready:
        key = ready.pop(0)
        ran.append(key)
        ready += list(_run(ledger, job_id, gen, graph, key).publish)
    assert sorted(ran) == sorted(graph.tasks)
    _, records = ledger.read(job_id)
    assert all(record.state == "done" and record.runs == 1 for record in records.values())
    assert all(ledger.record(job_id, key) == record for key, record in records.items())
    assert ledger.record(job_id, TaskKey("render", 99)) is None


def test_lost_workers_are_counted_and_bounded(ledger):
    job_id, gen, graph = _init(ledger)
    key = TaskKey("render", 2)
    for attempt, pid in enumerate((100, 101, 102), start=1):
        verdict = ledger.begin(job_id, gen, key, "host", pid, "same-celery-id", 3, graph.dependents(key))
        assert verdict.status == "run" and verdict.record.attempts == attempt
        # the same start asked again (a lost reply) is not a new attempt
        assert ledger.begin(job_id, gen, key, "host", pid, "same-celery-id", 3, ()).record.attempts == attempt
    exhausted = ledger.begin(job_id, gen, key, "host", 103, "same-celery-id", 3, graph.dependents(key))
    assert exhausted.status == "exhausted" and exhausted.record.state == "failed"
    assert exhausted.record.errors == [f"worker lost during attempt {n} (host)" for n in (1, 2, 3)]
    assert ledger.begin(job_id, gen, key, "host", 104, "x", 3, ()).status == "failed"


def test_failures_retry_then_fail_and_answer_the_same_when_asked_twice(ledger):
    job_id, gen, graph = _init(ledger)
    key = TaskKey("render", 0)
    for attempt in (1, 2):
        ledger.begin(job_id, gen, key, "host", attempt, "c", 3, ())
        verdict = ledger.fail_attempt(job_id, gen, key, f"boom {attempt}", 3, attempt)
        assert verdict.status == "retry" and verdict.record.state == "queued"
        assert ledger.fail_attempt(job_id, gen, key, f"boom {attempt}", 3, attempt).status == "retry"
    ledger.begin(job_id, gen, key, "host", 3, "c", 3, ())
    final = ledger.fail_attempt(job_id, gen, key, "boom 3", 3, 3)
    assert final.status == "failed" and final.record.errors == ["boom 1", "boom 2", "boom 3"]
    assert ledger.fail_attempt(job_id, gen, key, "boom 3", 3, 3).status == "failed"


def test_stale_generations_and_cancellation(ledger):
    job_id, gen, graph = _init(ledger)
    key = TaskKey("render", 0)
    assert ledger.begin(job_id, "old-generation", key, "host", 1, "c", 3, ()).status == "stale"
    assert ledger.finish(job_id, "old-generation", key, 1.0, ()).status == "stale"
    ledger.begin(job_id, gen, key, "host", 1, "celery-render-0", 3, ())
    assert ledger.cancel(job_id) == ["celery-render-0"]
    meta, records = ledger.read(job_id)
    assert meta["cancelled"] == "1"
    assert not [k for k, r in records.items() if r.state in ("running", "queued", "ready")]
    assert ledger.begin(job_id, gen, TaskKey("render", 1), "host", 2, "c", 3, ()).status == "cancelled"
    ledger.forget(job_id)
    assert ledger.read(job_id) is None and ledger.cancel(job_id) == []
