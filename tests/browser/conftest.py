"""A real farm for the browser: redis-server, one `pathfarm worker` and the API on
uvicorn, started with the integration tests' own helpers (tests/integration/conftest.py),
and Debian's headless Chromium driven by Playwright (its own browser download cannot
work here)."""
from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.integration.conftest import ApiServer, RedisServer, Workers, farm_environment

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking"]
ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts" / "browser"


@dataclass
class DashboardFarm:
    api: ApiServer
    workers: Workers
    store: Path


@pytest.fixture(scope="session")
def dashboard_farm(tmp_path_factory):
    """The API and a worker on a redis and store of their own."""
    folder = tmp_path_factory.mktemp("dashboard-farm")
    if shutil.which("redis-server") is None:
        pytest.fail("redis-server is not installed; run `make setup` (Debian package redis-server)")
    redis_server = RedisServer(folder)
    redis_server.start()
    store = folder / "store"
    store.mkdir()
    env = farm_environment(redis_server.url, store)
    workers = Workers(env, folder)
    api = None
    try:
        workers.start()
        api = ApiServer(env, folder)
        yield DashboardFarm(api, workers, store)
    finally:
        if api is not None:
            api.stop()
        workers.stop_all()
        redis_server.stop()


@pytest.fixture(scope="session")
def chromium():
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is missing; run `make setup` (Debian package chromium)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        yield browser
        browser.close()


@pytest.fixture(scope="session")
def artifacts() -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    return ARTIFACTS
