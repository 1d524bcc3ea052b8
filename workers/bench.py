"""`pathfarm bench farm`: what the farm costs and how fast it answers.

On this machine it starts a redis-server (AOF on, as deployed), `pathfarm worker`
processes and the API (`pathfarm serve`) on free loopback ports, then measures:

- the same job through Celery + Redis and in-process: wall-time ratio (farm wall is
  from POST to finalize done, in-process from create_job to run_job's return; each
  side warmed up once with the same job, so both have the scene loaded and its
  kernels compiled, as a running farm has);
- dispatch latency: for every stage that waits on inputs (flow, filter, finalize),
  from its last input landing (the ledger's `ready_at`) to its start on a worker,
  the clock starting instead when that worker came free if it was busy then (and,
  apart, the raw ready -> start, which includes that wait);
- GET /jobs/{id} latency with N concurrent pollers on loopback, each polling every
  `poll_interval_s`, against an idle farm and against one that is rendering.
"""
from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import httpx
import numpy as np

from services.pipeline.executor import run_job
from services.pipeline.graph import TaskKey
from services.pipeline.jobs import create_job
from services.pipeline.spec import JobSpec
from services.quality.tables import BenchmarkOutput, write_benchmark
from workers.ledger import Ledger, connect

TOKEN = "bench-token"
FINALIZE = TaskKey("finalize")
TARGETS = {"wall_ratio": 1.10, "dispatch_p99_ms": 50.0, "poll_p99_ms": 20.0}


@dataclass
class FarmBenchConfig:
    scene: str = "builtin:cornell-glass"
    frames: str = "0:8"
    spp: int = 8
    resolution: tuple[int, int] = (128, 96)  # stages of a few hundred ms, not all overhead
    workers: int = 2
    repeats: int = 3
    pollers: int = 50
    poll_interval_s: float = 1.0  # a dashboard refreshing once a second
    poll_duration_s: float = 10.0

    @property
    def job(self) -> dict:
        return {"scene": self.scene, "frames": self.frames, "spp": self.spp, "resolution": list(self.resolution)}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _wait(predicate, timeout: float, what: str, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(interval)
    raise RuntimeError(f"bench: timed out waiting for {what}")


@dataclass
class _Farm:
    folder: Path
    processes: list[subprocess.Popen] = field(default_factory=list)
    redis_url: str = ""
    api_url: str = ""

    def spawn(self, args: list[str], log: str, env: dict) -> subprocess.Popen:
        process = subprocess.Popen(args, env=env, stdout=open(self.folder / log, "ab"), stderr=subprocess.STDOUT,
                                   start_new_session=True)
        self.processes.append(process)
        return process

    def start(self, workers: int) -> None:
        redis_port, api_port = _free_port(), _free_port()
        self.redis_url = f"redis://127.0.0.1:{redis_port}/0"
        self.api_url = f"http://127.0.0.1:{api_port}"
        self.spawn(["redis-server", "--port", str(redis_port), "--bind", "127.0.0.1", "--dir", str(self.folder),
                    "--appendonly", "yes", "--appendfsync", "everysec", "--save", ""], "redis.log", dict(os.environ))
        client = connect(self.redis_url)
        _wait(lambda: _pings(client), 20, "redis-server")
        env = {k: v for k, v in os.environ.items() if not k.startswith("PATHFARM_")}
        env.update(PATHFARM_REDIS_URL=self.redis_url, PATHFARM_STORE=str(self.folder / "store"),
                   PATHFARM_TOKENS=f"{TOKEN}:bench", PYTHONUNBUFFERED="1")
        script = str(Path(sys.executable).with_name("pathfarm"))
        logs = []
        for i in range(workers):
            logs.append(self.folder / f"worker-{i}.log")
            self.spawn([script, "worker", "--name", f"bench{i}@%h"], logs[-1].name, env)
        self.spawn([script, "serve", "--port", str(api_port)], "api.log", env)
        _wait(lambda: all(log.exists() and b" ready." in log.read_bytes() for log in logs), 120, "workers")
        _wait(self._api_up, 60, "the API")

    def _api_up(self) -> bool:
        try:
            return httpx.get(f"{self.api_url}/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def stop(self) -> None:
        for process in reversed(self.processes):
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process in self.processes:
            try:
                process.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)


def _pings(client) -> bool:
    try:
        return client.ping()
    except Exception:  # not up yet: any failure to answer means "wait"
        return False


def _percentiles(values_ms: list[float]) -> dict:
    if not values_ms:
        return {"count": 0, "p50_ms": None, "p99_ms": None, "max_ms": None}
    array = np.asarray(values_ms)
    return {"count": int(array.size), "p50_ms": float(np.percentile(array, 50)),
            "p99_ms": float(np.percentile(array, 99)), "max_ms": float(array.max())}


def _farm_job(farm: _Farm, ledger: Ledger, job: dict) -> tuple[float, str]:
    """Submit over HTTP, wait for finalize in the ledger; (wall seconds, job id)."""
    started = time.time()
    response = httpx.post(f"{farm.api_url}/api/v1/jobs", json=job, headers={"Authorization": f"Bearer {TOKEN}"},
                          timeout=60)
    response.raise_for_status()
    job_id = response.json()["id"]

    def finalized():
        live = ledger.read(job_id)
        record = live[1].get(FINALIZE) if live else None
        if record is not None and record.state == "failed":
            raise RuntimeError(f"bench job {job_id} failed: {record.error}")
        return record is not None and record.state == "done"

    _wait(finalized, 1800, f"farm job {job_id}", interval=0.02)
    return ledger.read(job_id)[1][FINALIZE].finished - started, job_id


def _in_process_job(folder: Path, job: dict) -> float:
    started = time.perf_counter()
    spec = JobSpec.model_validate(job)
    created = create_job(spec, job["scene"], root=folder, owner="bench")
    result = run_job(created.layout, created.spec)
    if result.state != "done":
        raise RuntimeError(f"bench in-process job in {folder} ended {result.state}")
    return time.perf_counter() - started


def _dispatch_latencies_ms(ledger: Ledger, job_ids: list[str]) -> tuple[list[float], list[float]]:
    """For every stage that waits on inputs (flow, filter, finalize): (ready -> start,
    and dispatch proper). Dispatch proper starts the clock when the input landed or,
    if the worker that ran the stage was still busy then, when it came free: waiting
    for a worker is a matter of how many there are, not of dispatching (a worker that
    is free takes a ready stage the moment it is published)."""
    raw, dispatch = [], []
    for job_id in job_ids:
        records = ledger.read(job_id)[1]
        runs = [(r.pid, r.started, r.finished) for r in records.values() if r.started is not None and r.finished]
        for key, record in records.items():
            if key.stage == "render" or record.ready_at is None or record.started is None:
                continue
            before = [end for pid, start, end in runs if pid == record.pid and end <= record.started]
            free = max([record.ready_at, *before])
            raw.append((record.started - record.ready_at) * 1000.0)
            dispatch.append((record.started - free) * 1000.0)
    return raw, dispatch


async def _poll(url: str, pollers: int, interval_s: float, duration_s: float) -> dict:
    latencies: list[float] = []
    failures = 0
    limits = httpx.Limits(max_connections=pollers, max_keepalive_connections=pollers)
    async with httpx.AsyncClient(headers={"Authorization": f"Bearer {TOKEN}"}, limits=limits, timeout=30) as client:
        deadline = time.perf_counter() + duration_s

        async def poller(offset: float):
            nonlocal failures
            await asyncio.sleep(offset)  # spread the pollers over one interval
            while time.perf_counter() < deadline:
                began = time.perf_counter()
                response = await client.get(url)
                latencies.append((time.perf_counter() - began) * 1000.0)
                failures += response.status_code != 200
                await asyncio.sleep(max(0.0, interval_s - (time.perf_counter() - began)))

        await asyncio.gather(*(poller(i * interval_s / pollers) for i in range(pollers)))
    return {**_percentiles(latencies), "failures": failures,
            "requests_per_s": len(latencies) / duration_s}


def run_farm_bench(config: FarmBenchConfig, out: Path, log=print) -> BenchmarkOutput:
    folder = Path(tempfile.mkdtemp(prefix="pathfarm-bench-farm-"))
    farm = _Farm(folder)
    try:
        log(f"starting redis-server, {config.workers} workers and the API in {folder}")
        farm.start(config.workers)
        ledger = Ledger(connect(farm.redis_url))
        log("warming up (one farm job, one in-process job)")
        _farm_job(farm, ledger, config.job)
        _in_process_job(folder / "warm-in-process", config.job)
        farm_walls, local_walls, farm_ids = [], [], []
        for repeat in range(config.repeats):
            local_walls.append(_in_process_job(folder / f"in-process-{repeat}", config.job))
            wall, job_id = _farm_job(farm, ledger, config.job)
            farm_walls.append(wall)
            farm_ids.append(job_id)
            log(f"repeat {repeat}: in-process {local_walls[-1]:.2f} s, farm {farm_walls[-1]:.2f} s")
        waited, dispatched = _dispatch_latencies_ms(ledger, farm_ids)
        all_dispatch = _percentiles(dispatched)
        ready_to_start = _percentiles(waited)

        status_url = f"{farm.api_url}/api/v1/jobs/{farm_ids[-1]}"
        log(f"{config.pollers} pollers on GET /jobs/{{id}}, idle farm")
        idle = asyncio.run(_poll(status_url, config.pollers, config.poll_interval_s, config.poll_duration_s))
        log(f"{config.pollers} pollers on GET /jobs/{{id}}, farm rendering")
        busy_job = httpx.post(f"{farm.api_url}/api/v1/jobs", json=config.job, timeout=60,
                              headers={"Authorization": f"Bearer {TOKEN}"}).json()["id"]
        busy = asyncio.run(_poll(f"{farm.api_url}/api/v1/jobs/{busy_job}", config.pollers, config.poll_interval_s,
                                 config.poll_duration_s))
    finally:
        farm.stop()
        shutil.rmtree(folder, ignore_errors=True)

    farm_wall, local_wall = float(np.median(farm_walls)), float(np.median(local_walls))
    result = {
        "config": asdict(config),
        "targets": TARGETS,
        "wall": {"farm_s": farm_walls, "in_process_s": local_walls, "farm_median_s": farm_wall,
                 "in_process_median_s": local_wall, "ratio": farm_wall / local_wall},
        "dispatch": all_dispatch,
        "ready_to_start": ready_to_start,
        "poll_idle": idle,
        "poll_busy": busy,
    }
    rows = [
        {"metric": "wall farm / in-process", "value": result["wall"]["ratio"], "target": f"<= {TARGETS['wall_ratio']}",
         "detail": f"{farm_wall:.2f} s vs {local_wall:.2f} s (median of {config.repeats})"},
        {"metric": "dispatch p50 (ms)", "value": all_dispatch["p50_ms"], "target": "",
         "detail": f"{all_dispatch['count']} flow/filter/finalize starts"},
        {"metric": "dispatch p99 (ms)", "value": all_dispatch["p99_ms"], "target": f"<= {TARGETS['dispatch_p99_ms']:g}",
         "detail": f"max {all_dispatch['max_ms']:.1f} ms"},
        {"metric": "ready -> start p99 (ms)", "value": ready_to_start["p99_ms"], "target": "",
         "detail": f"p50 {ready_to_start['p50_ms']:.1f} ms; includes waiting while every worker was busy"},
        {"metric": "GET /jobs/{id} p99, idle (ms)", "value": idle["p99_ms"], "target": f"<= {TARGETS['poll_p99_ms']:g}",
         "detail": f"p50 {idle['p50_ms']:.2f} ms, {idle['requests_per_s']:.0f} req/s, {idle['failures']} failed"},
        {"metric": "GET /jobs/{id} p99, rendering (ms)", "value": busy["p99_ms"], "target": "",
         "detail": f"p50 {busy['p50_ms']:.2f} ms, {busy['requests_per_s']:.0f} req/s, {busy['failures']} failed"},
    ]
    notes = (f"Job: {config.scene}, frames {config.frames}, {config.resolution[0]}x{config.resolution[1]}, "
             f"{config.spp} spp; {config.workers} workers (`pathfarm worker`, one stage process each); "
             f"{config.pollers} pollers, each every {config.poll_interval_s:g} s for {config.poll_duration_s:g} s, "
             f"on loopback. Dispatch latency: from the ledger's ready_at (last input landed), or from the moment "
             f"the worker that ran the stage came free if it was busy then, to the stage's start; "
             f"ready -> start counts the wait for a busy farm too.")
    return write_benchmark(out, "farm", result, rows, "pathfarm bench farm", ["metric", "value", "target", "detail"],
                           notes)
