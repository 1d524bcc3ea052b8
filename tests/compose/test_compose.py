"""docker compose, for real: the image built from deploy/Dockerfile (on a base image
made without any registry where none answers), redis + api + two workers up and
healthy, a job sent over HTTP to the published port that completes although a worker
is killed mid-job, and again although redis restarts mid-job, and `down -v` leaving no
container, volume or network behind.

One compose project for the module, with a name and a host port of its own, so it
cannot collide with a farm already running here. Skipped (with the reason printed)
where no Docker engine answers."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import uuid
from pathlib import Path

import httpx
import pytest

from tests.integration.conftest import free_port, wait_until

pytestmark = [pytest.mark.compose, pytest.mark.timeout(2400)]

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = str(ROOT / "deploy" / "compose.sh")
DEV_TOKEN = "dev-token"  # what .env ships: PATHFARM_TOKENS=dev-token:dev
TINY_JOB = {"scene": "builtin:cornell-glass", "frames": "0:4", "spp": 2, "resolution": [32, 24]}
# A killed worker's task comes back after this long: short, so the test does not wait
# the deployment default (5 minutes).
VISIBILITY_TIMEOUT_S = 20
JOB_TIMEOUT_S = 420


def engine_problem() -> str | None:
    """Why compose cannot run here, or None."""
    if shutil.which("docker") is None:
        return "no docker client on PATH"
    try:
        info = subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"], capture_output=True, text=True,
                              timeout=30)
    except subprocess.TimeoutExpired:
        return "the Docker engine did not answer `docker info` within 30 s"
    if info.returncode != 0:
        return f"no Docker engine answers: {info.stderr.strip().splitlines()[-1] if info.stderr.strip() else info.returncode}"
    return None


def has_compose() -> bool:
    return (subprocess.run(["docker", "compose", "version"], capture_output=True).returncode == 0
            or shutil.which("docker-compose") is not None)


class ComposeFarm:
    def __init__(self, project: str, port: int, logs: Path):
        self.project, self.port, self.logs = project, port, logs
        self.flower_port = free_port()
        self.env = {**os.environ, "API_PORT": str(port), "FLOWER_PORT": str(self.flower_port),
                    "PATHFARM_VISIBILITY_TIMEOUT_S": str(VISIBILITY_TIMEOUT_S)}
        self.url = f"http://127.0.0.1:{port}"
        self.client = httpx.Client(base_url=f"{self.url}/api/v1", headers={"Authorization": f"Bearer {DEV_TOKEN}"},
                                   timeout=15)

    def compose(self, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        result = subprocess.run([COMPOSE, "-p", self.project, *args], cwd=ROOT, env=self.env, capture_output=True,
                                text=True, timeout=timeout)
        with open(self.logs / "compose-commands.log", "a") as log:
            log.write(f"$ compose {' '.join(args)}\n{result.stdout}{result.stderr}\n")
        assert result.returncode == 0, f"compose {' '.join(args)} failed:\n{result.stderr[-4000:]}"
        return result

    def containers(self, service: str | None = None, all_states: bool = False) -> list[str]:
        filters = ["--filter", f"label=com.docker.compose.project={self.project}"]
        if service:
            filters += ["--filter", f"label=com.docker.compose.service={service}"]
        out = subprocess.run(["docker", "ps", "-q", "--no-trunc", *(["-a"] if all_states else []), *filters],
                             capture_output=True, text=True, check=True).stdout
        return out.split()

    def hostname(self, container: str) -> str:
        return subprocess.run(["docker", "inspect", "-f", "{{.Config.Hostname}}", container], capture_output=True,
                              text=True, check=True).stdout.strip()

    def submit(self) -> str:
        response = self.client.post("/jobs", json=TINY_JOB)
        assert response.status_code == 201, response.text
        return response.json()["id"]

    def status(self, job_id: str) -> dict | None:
        """The job's status, or None while the api cannot answer (redis restarting)."""
        try:
            response = self.client.get(f"/jobs/{job_id}")
        except httpx.HTTPError:
            return None
        if response.status_code == 503:
            return None
        assert response.status_code == 200, response.text
        return response.json()

    def wait_done(self, job_id: str) -> dict:
        def finished():
            current = self.status(job_id)
            if current and current["state"] in ("failed", "cancelled"):
                raise AssertionError(f"job {job_id} ended {current['state']}: {current['errors']}")
            return current if current and current["state"] == "done" else None
        return wait_until(finished, JOB_TIMEOUT_S, interval=0.5, what=f"job {job_id} to be done")

    def save_logs(self) -> None:
        logs = subprocess.run([COMPOSE, "-p", self.project, "logs", "--no-color"], cwd=ROOT, env=self.env,
                              capture_output=True, text=True, timeout=120)
        (self.logs / "compose-services.log").write_text(logs.stdout + logs.stderr)


def running_stages(status: dict) -> list[tuple[str, dict]]:
    found = []
    for frame in status["frames"]:
        for stage in ("render", "flow", "filter"):
            record = frame.get(stage)
            if record and record["state"] == "running":
                found.append((f"{stage}:{frame['t']}", record))
    if status["finalize"]["state"] == "running":
        found.append(("finalize", status["finalize"]))
    return found


def assert_complete(farm: ComposeFarm, job_id: str, status: dict) -> None:
    """Every stage of every frame done, and its outputs served over HTTP."""
    for frame in status["frames"]:
        assert frame["render"]["state"] == frame["filter"]["state"] == "done", frame
        if frame.get("flow") is not None:
            assert frame["flow"]["state"] == "done", frame
    report = farm.client.get(f"/jobs/{job_id}/report")
    assert report.status_code == 200, report.text
    assert report.json()["frames"] == [0, 4]
    assert report.json()["outputs"]["no_animation"] is None  # the image's workers have ffmpeg
    preview = farm.client.get(f"/jobs/{job_id}/frames/3/preview.png")
    assert preview.status_code == 200 and preview.content[:8] == b"\x89PNG\r\n\x1a\n"
    video = farm.client.get(f"{farm.url}/dashboard/jobs/{job_id}/animation.mp4")
    assert video.status_code == 200 and video.content[4:8] == b"ftyp", video.status_code


@pytest.fixture(scope="module")
def farm(tmp_path_factory):
    problem = engine_problem()
    if problem:
        pytest.skip(problem)
    if not has_compose():  # make setup installs it; only the engine is the machine's
        pytest.fail("neither `docker compose` nor `docker-compose` is installed: run `make setup` (Debian package "
                    "docker-compose)")
    logs = ROOT / "test-artifacts" / "compose"
    logs.mkdir(parents=True, exist_ok=True)
    farm = ComposeFarm(f"pathfarm-test-{uuid.uuid4().hex[:8]}", free_port(), logs)
    try:
        # A first build on a fresh machine makes the base image too (debootstrap,
        # wheels): minutes. Later runs reuse every cached layer.
        farm.compose("up", "--build", "-d", "--wait", "--scale", "worker=2", timeout=1800)
        yield farm
    finally:
        if farm.containers(all_states=True):  # a test failed before the `down` test
            farm.save_logs()
        farm.client.close()
        subprocess.run([COMPOSE, "-p", farm.project, "down", "-v", "--remove-orphans"], cwd=ROOT, env=farm.env,
                       capture_output=True, timeout=300)


def test_up_waits_for_healthy_services(farm):
    assert len(farm.containers("worker")) == 2
    assert len(farm.containers("redis")) == 1 and len(farm.containers("api")) == 1
    health = httpx.get(f"{farm.url}/healthz", timeout=10)
    assert health.status_code == 200 and health.json() == {"status": "ok", "redis": "ok", "store": "ok"}
    assert httpx.get(f"{farm.url}/api/v1/jobs", timeout=10).status_code == 401  # the dev token is needed
    # AOF is on in the redis that compose runs (deploy/redis.conf)
    redis_container = farm.containers("redis")[0]
    aof = subprocess.run(["docker", "exec", redis_container, "redis-cli", "config", "get", "appendonly"],
                         capture_output=True, text=True, check=True).stdout.split()
    assert aof == ["appendonly", "yes"]


def test_workers_find_their_kernels_compiled_in_the_image(farm):
    worker = farm.containers("worker")[0]
    warm_up = subprocess.run(["docker", "exec", worker, "pathfarm", "warm-up"], capture_output=True, text=True,
                             timeout=300)
    assert warm_up.returncode == 0, warm_up.stderr[-4000:]
    compiled, loaded = re.match(r"(\d+) kernels compiled, (\d+) read from numba's cache", warm_up.stdout).groups()
    assert (int(compiled), int(loaded) > 0) == (0, True), warm_up.stdout


def test_flower_comes_up_behind_its_profile(farm):
    assert farm.containers("flower") == []  # not without the profile
    farm.compose("--profile", "flower", "up", "-d", "--no-recreate", "flower", timeout=300)

    def flower_answers():
        try:
            return httpx.get(f"http://127.0.0.1:{farm.flower_port}/", timeout=5).status_code == 200
        except httpx.HTTPError:
            return False

    wait_until(flower_answers, 90, interval=0.5, what="flower's web UI")
    # Left running: a plain `down` takes it too (test_down_removes_containers_volumes_and_network).


def test_job_completes_when_a_worker_is_killed_mid_job(farm):
    job_id = farm.submit()
    workers = {farm.hostname(container): container for container in farm.containers("worker")}

    def a_stage_running_on_a_worker():
        current = farm.status(job_id)
        for task, record in running_stages(current or {"frames": [], "finalize": {"state": ""}}):
            if record["worker"] in workers:
                return task, record, current
        return None

    task, record, before = wait_until(a_stage_running_on_a_worker, 300, interval=0.05,
                                      what="a stage running on a compose worker")
    assert before["state"] == "running"
    victim = workers[record["worker"]]
    subprocess.run(["docker", "kill", victim], check=True, capture_output=True)
    assert victim not in farm.containers("worker")

    done = farm.wait_done(job_id)
    assert_complete(farm, job_id, done)
    by_task = {f"{stage}:{frame['t']}": frame[stage] for frame in done["frames"] for stage in ("render", "flow", "filter")
               if frame.get(stage)}
    by_task["finalize"] = done["finalize"]
    # The stage the dead worker held ran again elsewhere, its lost start counted (unless
    # it had just finished on the victim, once).
    rerun = by_task[task]
    assert ((rerun["worker"] != record["worker"] and rerun["attempts"] == 2)
            or (rerun["worker"] == record["worker"] and rerun["attempts"] == 1)), (record, rerun)
    # Bring the farm back to two workers for the next test.
    farm.compose("up", "-d", "--wait", "--scale", "worker=2", "--no-recreate", timeout=600)
    assert len(farm.containers("worker")) == 2


def test_job_completes_when_redis_restarts_mid_job(farm):
    job_id = farm.submit()

    def started():
        current = farm.status(job_id)
        return current if current and current["done"] >= 1 and current["state"] == "running" else None

    wait_until(started, 300, interval=0.1, what="the job to be under way")
    marker = f"pathfarm-test:{job_id}"  # no part of the farm writes it, nor rebuilds it from the store
    farm.compose("exec", "-T", "redis", "redis-cli", "SET", marker, "kept")
    farm.compose("restart", "redis", timeout=120)
    done = farm.wait_done(job_id)
    assert_complete(farm, job_id, done)
    # redis kept its data through the restart (AOF on its volume): the farm's recovery of
    # a Redis that lost everything (the store is the truth) would complete the job too
    kept = farm.compose("exec", "-T", "redis", "redis-cli", "GET", marker).stdout.strip()
    assert kept == "kept", kept


def test_down_removes_containers_volumes_and_network(farm):
    assert farm.containers(all_states=True)
    assert farm.containers("flower"), "flower, started behind its profile, is still up"
    farm.save_logs()
    farm.compose("down", "-v", "--remove-orphans", timeout=300)
    assert farm.containers(all_states=True) == []
    label = f"label=com.docker.compose.project={farm.project}"
    volumes = subprocess.run(["docker", "volume", "ls", "-q", "--filter", label], capture_output=True, text=True,
                             check=True).stdout.split()
    networks = subprocess.run(["docker", "network", "ls", "-q", "--filter", label], capture_output=True, text=True,
                              check=True).stdout.split()
    assert volumes == [] and networks == []
