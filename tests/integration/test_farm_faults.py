"""Faults on the real farm: a worker SIGKILLed mid-render, a worker stopped mid-render,
a stage longer than the visibility timeout, redis-server restarted mid-job, a message
the broker lost, cancel mid-job, a cancel whose revoke never arrived, a forced failure
then retry, and a poisoned frame that kills its worker process every time it runs."""
from __future__ import annotations

import json
import os
import signal
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from services.pipeline.graph import StageGraph, TaskKey
from services.pipeline.spec import JobSpec
from services.pipeline.state import load_record
from services.store.atomic import atomic_path
from services.store.exr import read_exr
from tests.integration.conftest import VISIBILITY_TIMEOUT_S, Workers, wait_until
from workers.broker import message_id, messages_present, priority_lists
from workers.ledger import Ledger

pytestmark = pytest.mark.integration

# Renders long enough (a few hundred ms) to be caught running.
SLOW = {"spp": 32, "resolution": [64, 48]}
# A render of seconds, longer than a heartbeat.
LONG = {"spp": 256, "resolution": [256, 256], "max_depth": 16}


def _every_output_finite(farm, job_id: str, frames: range) -> None:
    layout = farm.layout(job_id)
    for t in frames:
        for path in (layout.render(t), layout.filtered(t)):
            layers, _ = read_exr(path)
            assert all(np.isfinite(a).all() for a in layers.values()), path
    assert layout.report.is_file() and layout.contact_sheet.is_file()


def _runs_on_disk(farm, job_id: str, frames: str) -> dict[str, int]:
    graph = StageGraph.for_spec(JobSpec(frames=frames))
    layout = farm.layout(job_id)
    return {str(key): load_record(layout, key).runs for key in graph.tasks}


def test_sigkill_a_worker_mid_render_and_the_job_completes_with_each_frame_once(farm):
    job_id = farm.submit(frames="0:6", **SLOW)
    name, record = wait_until(lambda: (farm.running(job_id) or [None])[0], 60, interval=0.01,
                              what="a render to start")
    victim = farm.workers.owner_of(record["pid"])
    assert victim is not None
    farm.workers.kill(victim)  # main process and pool child, no goodbye
    final = farm.wait(job_id, "done", timeout=300)  # the broker gives the message back after its visibility timeout
    records = farm.records(job_id)
    killed = records[name]
    assert killed["attempts"] == 2, killed
    assert killed["errors"][0].startswith("worker lost during attempt 1"), killed
    assert all(record["runs"] == 1 for record in records.values()), {n: r["runs"] for n, r in records.items()}
    assert _runs_on_disk(farm, job_id, "0:6") == dict.fromkeys(records, 1)
    assert final["errors"] == []
    _every_output_finite(farm, job_id, range(6))


def test_a_worker_stopped_mid_render_gives_the_render_back_at_once(farm, farm_env, farm_dir):
    """As docker compose stops a worker: its stop_signal to the main process alone. The
    render it ran goes back to the queue then, not after the broker's visibility timeout
    (made long here, 5 minutes in compose), and another worker does it."""
    compose = yaml.safe_load((Path(__file__).parents[2] / "docker-compose.yml").read_text())
    stop_signal = signal.Signals[compose["services"]["worker"].get("stop_signal", "SIGTERM")]
    farm.workers.stop_all()
    visibility_timeout_s = 90
    stopping = Workers({**farm_env, "PATHFARM_WORKER_STOP_WAIT_S": "0",
                        "PATHFARM_VISIBILITY_TIMEOUT_S": str(visibility_timeout_s)}, farm_dir)
    try:
        first = stopping.start()
        job_id = farm.submit(frames="0:4", **SLOW)
        name, _ = wait_until(lambda: (farm.running(job_id) or [None])[0], 60, interval=0.01, what="a render to start")
        stopped_at = time.monotonic()
        stopping.processes[first].send_signal(stop_signal)
        stopping.processes[first].wait(30)
        assert farm.records(job_id)[name]["state"] != "done", "the render finished before the worker stopped"
        stopping.start()
        final = farm.wait(job_id, "done", timeout=visibility_timeout_s / 2)
        assert time.monotonic() - stopped_at < visibility_timeout_s / 2
        assert final["errors"] == []
        assert farm.records(job_id)[name]["attempts"] == 2
        _every_output_finite(farm, job_id, range(4))
    finally:
        stopping.stop_all()
        farm.workers.ensure(2)


def test_a_stage_outlasting_the_visibility_timeout_stays_with_its_worker(farm, farm_env, farm_dir):
    """kombu gives an unacknowledged message back to its queue once its delivery is older
    than the visibility timeout, whether or not its worker still runs it; the lease a
    running stage renews keeps it with that worker. Here the timeout is 2 s (renewed
    every 0.5 s, the broker looking every second), the one render takes several, and a
    second worker is idle to take the message if it came back."""
    farm.workers.stop_all()
    short = Workers({**farm_env, "PATHFARM_VISIBILITY_TIMEOUT_S": "2"}, farm_dir)
    try:
        short.start()
        short.start()
        job_id = farm.submit(frames="0:1", **LONG)
        final = farm.wait(job_id, "done", timeout=180)
        records = farm.records(job_id)
        assert records["render:0"]["seconds"] > 4, \
            "the render ended before the broker would give its message back: the test shows nothing"
        assert final["errors"] == []
        # (Lua's cjson writes an empty list as {}.)
        assert {name: (record["attempts"], record["runs"], record["errors"] or []) for name, record in records.items()} \
            == dict.fromkeys(records, (1, 1, []))
    finally:
        short.stop_all()
        farm.workers.ensure(2)


def test_restart_redis_mid_job_and_the_job_completes(farm, api_server, tokens):
    job_id = farm.submit(frames="0:6", **SLOW)
    wait_until(lambda: sum(r["state"] == "done" for r in farm.records(job_id).values()) >= 2, 60, interval=0.05,
               what="two stages done")
    farm.redis_server.stop()
    health = httpx.get(f"{api_server.url}/healthz", timeout=10)
    assert health.status_code == 503 and health.json()["redis"].startswith("unreachable")
    # The dashboard says so at once: the ledger's client would ride out the outage for a minute.
    started = time.monotonic()
    page = httpx.get(f"{api_server.url}/jobs/{job_id}", cookies={"pathfarm_token": tokens["alice"]}, timeout=60)
    assert page.status_code == 503 and "The farm is unavailable" in page.text, page.text
    assert time.monotonic() - started < 10
    time.sleep(1.0)
    farm.redis_server.start()  # same folder: its AOF brings the ledger and the queues back
    final = farm.wait(job_id, "done", timeout=180)
    assert final["errors"] == []
    records = farm.records(job_id)
    assert all(record["runs"] == 1 for record in records.values()), {n: r["runs"] for n, r in records.items()}
    _every_output_finite(farm, job_id, range(6))


def _queued_message_ids(client) -> Counter:
    return Counter(json.loads(raw)["headers"]["id"] for name in priority_lists() for raw in client.lrange(name, 0, -1))


def test_a_message_the_broker_lost_is_sent_again_and_no_other_twice(farm):
    """What a Redis restart can do: a worker's BRPOP pops a message, and Redis goes away
    before the worker records it as delivered. Made here by deleting one waiting render's
    message while no worker runs; the API's reconcile sends that one again, and only it."""
    farm.workers.stop_all()
    job_id = farm.submit(frames="0:3")
    client = farm.redis_server.client()
    gen = client.hget(f"pathfarm:job:{job_id}", "gen")
    ids = [message_id(job_id, gen, TaskKey("render", t)) for t in range(3)]
    wait_until(lambda: all(_queued_message_ids(client)[i] == 1 for i in ids), 10, what="the renders' messages")
    lost = ids[1]
    for name in priority_lists():
        for raw in client.lrange(name, 0, -1):
            if json.loads(raw)["headers"]["id"] == lost:
                assert client.lrem(name, 1, raw) == 1
    assert _queued_message_ids(client)[lost] == 0
    wait_until(lambda: _queued_message_ids(client)[lost] == 1, 45, interval=0.5, what="the lost message sent again")
    time.sleep(2.0)
    assert [_queued_message_ids(client)[i] for i in ids] == [1, 1, 1], "a message that was there was sent twice"
    farm.workers.ensure(2)
    final = farm.wait(job_id, "done", timeout=120)
    assert final["errors"] == []
    records = farm.records(job_id)
    assert all(r["attempts"] == 1 and r["runs"] == 1 for r in records.values()), records


def test_cancel_mid_job_stops_queued_and_running_work(farm, alice):
    job_id = farm.submit(frames="0:8", **SLOW)
    wait_until(lambda: farm.running(job_id) and any(r["state"] == "done" for r in farm.records(job_id).values()),
               60, interval=0.01, what="a render running after another finished")
    response = alice.post(f"/jobs/{job_id}/cancel")
    assert response.status_code == 200 and response.json()["state"] == "cancelled"
    layout = farm.layout(job_id)
    assert layout.cancelled_marker.is_file()
    time.sleep(3.0)
    rendered = sorted(p.name for p in layout.render(0).parent.glob("*.exr"))
    assert len(rendered) < 8
    finished_before = {n: r["finished"] for n, r in farm.records(job_id).items() if r["state"] == "done"}
    assert not [n for n, r in farm.records(job_id).items() if r["state"] in ("running", "queued", "ready")]
    time.sleep(3.0)
    assert sorted(p.name for p in layout.render(0).parent.glob("*.exr")) == rendered, "work went on after cancel"
    assert farm.status(job_id)["state"] == "cancelled"
    assert alice.post(f"/jobs/{job_id}/cancel").status_code == 409
    assert len(farm.workers.alive()) == 2, "killing a running stage must not take its worker down"
    # retry resumes a cancelled job with what it already has, less what the killed
    # stages left half-written (planted here too: whether the kill caught one mid-write
    # is chance)
    planted = atomic_path(layout.render(7)).__enter__()  # entered and never left
    assert alice.post(f"/jobs/{job_id}/retry").status_code == 202
    assert not planted.exists()
    farm.wait(job_id, "done", timeout=180)
    assert not [p.name for folder in layout.written_folders for p in folder.glob(".*")], "temporaries left"
    after = farm.records(job_id)
    assert finished_before and all(after[n]["finished"] == finished for n, finished in finished_before.items())
    _every_output_finite(farm, job_id, range(8))


def test_a_cancel_whose_revoke_never_arrived_still_stops_the_running_stage(farm):
    """The revoke that kills a cancelled job's running stages is a broadcast, which a
    worker reconnecting to Redis at that moment never hears. Here the cancel is the
    ledger's half alone, as such a worker sees it; the stage's heartbeat reads it and
    stops the stage (SIGKILL, the revoke's own) within one beat (2.5 s here)."""
    job_id = farm.submit(frames="0:1", **LONG)
    _, record = wait_until(lambda: (farm.running(job_id) or [None])[0], 60, interval=0.01, what="the render to start")
    Ledger(farm.redis_server.client()).cancel(job_id)
    cancelled_at = time.monotonic()

    def stage_process_gone() -> bool:
        try:
            os.kill(record["pid"], 0)
        except ProcessLookupError:
            return True
        return False

    wait_until(stage_process_gone, 30, what="the render's process to be stopped")
    stopped_after_s = time.monotonic() - cancelled_at
    assert not farm.layout(job_id).render(0).exists(), "the render ran to its end"
    assert stopped_after_s < VISIBILITY_TIMEOUT_S / 4 + 2, stopped_after_s
    assert farm.status(job_id)["state"] == "cancelled"
    # its message, given back by the killed process, is delivered again, finds the job
    # cancelled and is acknowledged: nothing of it is left in the broker
    wait_until(lambda: not messages_present(farm.redis_server.client(), [record["task_id"]]), 30,
               what="the render's message acknowledged")
    wait_until(lambda: len(farm.workers.alive()) == 2 and all(farm.workers.children(n) for n in farm.workers.alive()),
               30, what="the worker's pool process replaced")


def test_a_stage_outrun_by_its_jobs_deletion_does_not_bring_the_folder_back(farm):
    # The folder removed as DELETE removes it, but no revoke sent: the SIGKILL that
    # would stop the running render is what arrives late here.
    from services.pipeline.jobs import delete_job, load_job

    from workers.ledger import Ledger

    job_id = farm.submit(frames="0:2", **SLOW)
    _, record = wait_until(lambda: (farm.running(job_id) or [None])[0], 60, interval=0.01, what="a render to start")
    layout = farm.layout(job_id)
    assert delete_job(load_job(layout.root))

    def render_outcomes() -> dict[str, str]:
        """Each of the job's renders that ended: its task id -> the worker's line."""
        ended = {}
        for log in farm.workers.folder.glob("worker-*.log"):
            for line in log.read_text(errors="replace").splitlines():
                if f"[{job_id}." in line and ".render:" in line and "] succeeded" in line:
                    ended[line.split("[", 2)[2].split("]")[0]] = line
        return ended
    def both_ended():  # the running render, and the job's other one, delivered after the folder went
        found = render_outcomes()
        return found if len(found) == 2 else None

    ended = wait_until(both_ended, 60, what="both renders to end")
    assert "'job deleted'" in ended[record["task_id"]], ended
    assert not layout.root.exists(), sorted(str(p.relative_to(layout.root)) for p in layout.root.rglob("*"))
    assert len(farm.workers.alive()) == 2
    Ledger(farm.redis_server.client()).forget(job_id)  # what DELETE would have done


def test_retry_after_a_forced_failure_requeues_only_the_failed_frame(farm, alice):
    job_id = farm.submit(frames="0:4")
    layout = farm.layout(job_id)
    # A folder where the filter's output belongs: every attempt to rename onto it fails.
    layout.filtered(2).mkdir(parents=True)
    failed = farm.wait(job_id, "failed", timeout=120)
    filter_2 = failed["frames"][2]["filter"]
    assert filter_2["state"] == "failed" and filter_2["attempts"] == 3
    assert "IsADirectoryError" in filter_2["error"] or "Is a directory" in filter_2["error"]
    assert [e["task"] for e in failed["errors"]] == ["filter:2"]
    assert all(f["filter"]["state"] == "done" for f in failed["frames"] if f["t"] != 2)
    assert failed["finalize"]["state"] == "pending"
    log = alice.get(f"/jobs/{job_id}/logs/filter-0002").text
    assert log.count("=== filter:2 attempt") == 3 and "Traceback" in log
    before = farm.records(job_id)

    layout.filtered(2).rmdir()
    assert alice.post(f"/jobs/{job_id}/retry").status_code == 202
    done = farm.wait(job_id, "done", timeout=120)
    after = farm.records(job_id)
    assert after["filter:2"]["attempts"] == 1 and after["filter:2"]["runs"] == 1
    for name, record in before.items():
        if name not in ("filter:2", "finalize"):
            assert after[name]["finished"] == record["finished"], f"{name} ran again"
    assert done["errors"] == []
    _every_output_finite(farm, job_id, range(4))


def test_a_poisoned_frame_fails_alone_after_its_bounded_attempts(farm):
    job_id = farm.submit(frames="0:4", **SLOW)
    killed: list[int] = []

    def poison():
        record = farm.records(job_id).get("render:2", {})
        if record.get("state") == "failed":
            return True
        if record.get("state") == "running" and record["pid"] not in killed:
            os.kill(record["pid"], signal.SIGKILL)  # the pool process rendering frame 2 dies, every time
            killed.append(record["pid"])
        return False

    wait_until(poison, 120, interval=0.01, what="render:2 to fail")
    final = farm.wait(job_id, "failed", timeout=120)
    record = farm.records(job_id)["render:2"]
    assert len(killed) == 3 and record["attempts"] == 3
    assert record["error"].startswith("worker lost during attempt 3")
    frames = {f["t"]: f for f in final["frames"]}
    for t in (0, 1, 3):
        assert frames[t]["render"]["state"] == "done"
    # what does not need frame 2 still ran; what does waits, blocked
    assert frames[0]["flow"]["state"] == "done" and frames[0]["filter"]["state"] == "done"
    assert [frames[t]["filter"]["state"] for t in (1, 2, 3)] == ["pending"] * 3
    assert final["finalize"]["state"] == "pending"
    assert [e["task"] for e in final["errors"]] == ["render:2"]
    assert load_record(farm.layout(job_id), TaskKey("render", 2)).state == "failed"
    time.sleep(4.0)  # no looping: nothing runs it again
    assert farm.records(job_id)["render:2"]["attempts"] == 3
    assert len(farm.workers.alive()) == 2


def test_redis_losing_its_data_loses_no_finished_work(farm):
    job_id = farm.submit(frames="0:6", **SLOW)
    layout = farm.layout(job_id)
    wait_until(lambda: len(list(layout.render(0).parent.glob("0*.exr"))) >= 3, 60, interval=0.05,
               what="three renders on disk")
    finished = {path: path.stat().st_mtime_ns for path in layout.render(0).parent.glob("0*.exr")}
    farm.redis_server.client().flushall()  # the ledger, the queues, everything
    assert farm.status(job_id)["live"] is False  # the API answers from the store meanwhile
    # the API rebuilds the job from its files within its reconcile period and the job ends
    farm.wait(job_id, "done", timeout=180)
    for path, mtime in finished.items():
        assert path.stat().st_mtime_ns == mtime, f"{path.name} was rendered again"
    _every_output_finite(farm, job_id, range(6))
