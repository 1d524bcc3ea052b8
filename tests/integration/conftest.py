"""Real services for the farm's integration tests: a redis-server (AOF on) on a free
loopback port, `pathfarm worker` processes, and the API on uvicorn (`pathfarm serve`).

Everything runs from this checkout's venv with its own store folder and settings in
the environment of each process; nothing is mocked."""
from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import redis

ROOT = Path(__file__).resolve().parents[2]
PATHFARM = [str(Path(sys.executable).with_name("pathfarm"))]  # the console script of this venv
TOKENS = {"alice": "alice-token", "bob": "bob-token"}
# How long a SIGKILLed worker's stage waits before another worker gets it: running
# stages renew their lease, so it need not outlast any stage, only the longest pause of
# a renewing thread (1.4 s seen while numba compiled every kernel cold).
VISIBILITY_TIMEOUT_S = 10
TASK_ATTEMPTS = 3


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def wait_until(predicate, timeout: float, interval: float = 0.1, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


class RedisServer:
    def __init__(self, folder: Path):
        self.folder = folder
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        self.process = subprocess.Popen(
            ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--dir", str(self.folder),
             "--appendonly", "yes", "--appendfsync", "always", "--save", "", "--protected-mode", "no"],
            stdout=open(self.folder / "redis.log", "ab"), stderr=subprocess.STDOUT)
        client = redis.Redis(port=self.port, socket_connect_timeout=0.5)
        wait_until(lambda: _pings(client), 10, what="redis-server")

    def stop(self) -> None:
        if self.process and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)  # redis flushes its AOF on SIGTERM
            self.process.wait(10)

    def restart(self, down_s: float = 1.0) -> None:
        self.stop()
        time.sleep(down_s)
        self.start()

    def client(self) -> redis.Redis:
        return redis.Redis.from_url(self.url, decode_responses=True)


def _pings(client) -> bool:
    try:
        return client.ping()
    except redis.RedisError:
        return False


class Workers:
    """`pathfarm worker` processes, each the leader of its own process group so a
    test can SIGKILL one whole worker (main process and its pool child)."""

    def __init__(self, env: dict, folder: Path):
        self.env, self.folder = env, folder
        self.processes: dict[str, subprocess.Popen] = {}
        self._count = 0

    def start(self, queues: str = "post,render") -> str:
        self._count += 1
        name = f"w{self._count}@pathfarm-test"
        log = open(self.folder / f"worker-{self._count}.log", "ab")
        process = subprocess.Popen([*PATHFARM, "worker", "--name", name, "--queues", queues, "--loglevel", "INFO"],
                                   cwd=ROOT, env=self.env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.processes[name] = process
        wait_until(lambda: b" ready." in (self.folder / f"worker-{self._count}.log").read_bytes() or process.poll() is not None,
                   60, interval=0.2, what=f"worker {name}")
        assert process.poll() is None, (self.folder / f"worker-{self._count}.log").read_text()[-3000:]
        return name

    def alive(self) -> list[str]:
        return [name for name, process in self.processes.items() if process.poll() is None]

    def ensure(self, count: int) -> None:
        while len(self.alive()) < count:
            self.start()

    def children(self, name: str) -> list[int]:
        out = subprocess.run(["pgrep", "-P", str(self.processes[name].pid)], capture_output=True, text=True).stdout
        return [int(pid) for pid in out.split()]

    def owner_of(self, pid: int) -> str | None:
        for name, process in self.processes.items():
            if process.poll() is None and (pid == process.pid or pid in self.children(name)):
                return name
        return None

    def kill(self, name: str) -> None:
        """SIGKILL the whole worker: no warm shutdown, no acknowledgement, nothing."""
        process = self.processes[name]
        os.killpg(process.pid, signal.SIGKILL)
        process.wait(10)

    def stop_all(self) -> None:
        for name, process in self.processes.items():
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGTERM)
        for process in self.processes.values():
            try:
                process.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait(5)


class ApiServer:
    def __init__(self, env: dict, folder: Path, name: str = "api"):
        self.env, self.folder, self.name = env, folder, name
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process = subprocess.Popen([*PATHFARM, "serve", "--port", str(self.port)], cwd=ROOT, env=env,
                                        stdout=open(folder / f"{name}.log", "ab"), stderr=subprocess.STDOUT,
                                        start_new_session=True)
        wait_until(self._healthy, 60, interval=0.2, what="uvicorn")

    def _healthy(self) -> bool:
        assert self.process.poll() is None, (self.folder / f"{self.name}.log").read_text()[-3000:]
        try:
            return httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def stop(self) -> None:
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(15)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)


def farm_environment(redis_url: str, store: Path, **limits) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PATHFARM_")}
    env.update({
        "PATHFARM_REDIS_URL": redis_url,
        "PATHFARM_STORE": str(store),
        "PATHFARM_TOKENS": ",".join(f"{token}:{owner}" for owner, token in TOKENS.items()),
        "PATHFARM_VISIBILITY_TIMEOUT_S": str(VISIBILITY_TIMEOUT_S),
        "PATHFARM_TASK_ATTEMPTS": str(TASK_ATTEMPTS),
        "PATHFARM_RETRY_BACKOFF_S": "0.2",
        "PATHFARM_LIMIT_UPLOAD_BYTES": str(limits.get("upload_bytes", 2 * 1024 * 1024)),
        "PATHFARM_LIMIT_RESOLUTION": str(limits.get("resolution", 256)),
        "PATHFARM_LIMIT_SPP": str(limits.get("spp", 256)),
        "PATHFARM_LIMIT_FRAMES": str(limits.get("frames", 16)),
        "PATHFARM_LIMIT_MAX_DEPTH": str(limits.get("max_depth", 16)),
        "PYTHONUNBUFFERED": "1",
    })
    return env


@pytest.fixture(scope="session")
def farm_dir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("farm")


@pytest.fixture(scope="session")
def redis_server(farm_dir):
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not installed; run `make setup` (Debian package redis-server)")
    server = RedisServer(farm_dir)
    server.start()
    yield server
    server.stop()


@pytest.fixture(scope="session")
def store(farm_dir) -> Path:
    path = farm_dir / "store"
    path.mkdir()
    return path


@pytest.fixture(scope="session")
def farm_env(redis_server, store) -> dict:
    return farm_environment(redis_server.url, store)


@pytest.fixture(scope="session")
def workers(farm_env, farm_dir, redis_server):
    pool = Workers(farm_env, farm_dir)
    pool.ensure(2)
    yield pool
    pool.stop_all()


@pytest.fixture
def two_workers(workers):
    """Two live workers at the start of the test (a fault test may have killed one)."""
    workers.ensure(2)
    return workers


@pytest.fixture(scope="session")
def api_server(farm_env, farm_dir):
    server = ApiServer(farm_env, farm_dir)
    yield server
    server.stop()


def client_for(server: ApiServer, owner: str | None = "alice") -> httpx.Client:
    headers = {"Authorization": f"Bearer {TOKENS[owner]}"} if owner else {}
    return httpx.Client(base_url=f"{server.url}/api/v1", headers=headers, timeout=30)


@pytest.fixture
def alice(api_server):
    with client_for(api_server, "alice") as client:
        yield client


@pytest.fixture
def bob(api_server):
    with client_for(api_server, "bob") as client:
        yield client


@pytest.fixture
def anonymous(api_server):
    with client_for(api_server, None) as client:
        yield client


TINY_JOB = {"scene": "builtin:cornell-glass", "frames": "0:4", "spp": 2, "resolution": [32, 24]}
TERMINAL = ("done", "failed", "cancelled")


class Farm:
    """What the tests do to the farm: submit over HTTP, poll, and look at the ledger in
    Redis and at the store directly (the store is the truth)."""

    def __init__(self, client: httpx.Client, redis_server: RedisServer, store: Path, workers: Workers):
        self.client, self.redis_server, self.store, self.workers = client, redis_server, store, workers

    def submit(self, **overrides) -> str:
        response = self.client.post("/jobs", json={**TINY_JOB, **overrides})
        assert response.status_code == 201, response.text
        created = response.json()
        assert created["status"] == created["state"] == "queued", created
        return created["id"]

    def status(self, job_id: str) -> dict:
        response = self.client.get(f"/jobs/{job_id}")
        assert response.status_code == 200, response.text
        return response.json()

    def wait(self, job_id: str, state: str = "done", timeout: float = 120) -> dict:
        def reached():
            current = self.status(job_id)
            if current["state"] in TERMINAL and current["state"] != state:
                raise AssertionError(f"job {job_id} ended {current['state']}, expected {state}: {current['errors']}")
            return current if current["state"] == state else None
        return wait_until(reached, timeout, interval=0.2, what=f"job {job_id} to be {state}")

    def records(self, job_id: str) -> dict[str, dict]:
        import json

        raw = self.redis_server.client().hgetall(f"pathfarm:job:{job_id}:tasks")
        return {name: json.loads(value) for name, value in raw.items()}

    def layout(self, job_id: str):
        from services.store.layout import JobLayout

        return JobLayout(self.store / job_id)

    def running(self, job_id: str, stage: str = "render") -> list[tuple[str, dict]]:
        return [(name, record) for name, record in self.records(job_id).items()
                if name.startswith(stage + ":") and record["state"] == "running"]


@pytest.fixture
def farm(alice, redis_server, store, two_workers) -> Farm:
    return Farm(alice, redis_server, store, two_workers)


@pytest.fixture(scope="session")
def pathfarm_cli() -> list[str]:
    """The `pathfarm` console script of this venv, to run with cwd=ROOT."""
    return list(PATHFARM)


@pytest.fixture(scope="session")
def tokens() -> dict[str, str]:
    return dict(TOKENS)


@pytest.fixture(scope="session")
def start_api(farm_dir, redis_server):
    """Start another API server: its own store, Redis database and limits."""
    started: list[ApiServer] = []

    def start(name: str, redis_db: int, **limits) -> ApiServer:
        store = farm_dir / f"{name}-store"
        store.mkdir(exist_ok=True)
        url = redis_server.url.rsplit("/", 1)[0] + f"/{redis_db}"
        server = ApiServer(farm_environment(url, store, **limits), farm_dir, name=name)
        started.append(server)
        return server

    yield start
    for server in started:
        server.stop()
