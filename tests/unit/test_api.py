"""The API's own logic that needs no farm behind it: who a request belongs to, how
errors name their field, and the streaming upload's limits. Everything here is
refused before Redis would be touched (the farm's tests run the rest for real)."""
from __future__ import annotations

import io
import json
import zipfile

import pytest
from fastapi.testclient import TestClient

from api.deps import COOKIE_NAME, owner_for_token
from api.routes.jobs import SpecInvalid, parse_spec
from services.settings import get_settings


@pytest.fixture
def settings_env(monkeypatch, tmp_path):
    monkeypatch.setenv("PATHFARM_TOKENS", "tok-a:alice,tok-b:bob")
    monkeypatch.setenv("PATHFARM_STORE", str(tmp_path / "store"))
    monkeypatch.setenv("PATHFARM_LIMIT_UPLOAD_BYTES", "4096")
    get_settings.cache_clear()
    yield tmp_path / "store"
    get_settings.cache_clear()


@pytest.fixture
def client(settings_env):
    from api.app import create_app

    with TestClient(create_app(reconcile=False)) as test_client:
        yield test_client


def test_tokens_map_to_owners(settings_env):
    assert owner_for_token("tok-a") == "alice"
    assert owner_for_token("tok-b") == "bob"
    assert owner_for_token("tok-") is None
    assert owner_for_token("") is None and owner_for_token(None) is None


def test_spaces_around_a_tokens_colon_are_not_part_of_it():
    from services.settings import Settings

    assert Settings.parse_tokens(" tok-a : alice , tok-b:bob") == {"tok-a": "alice", "tok-b": "bob"}


def test_no_or_unknown_token_is_401(client):
    for headers in ({}, {"Authorization": "Bearer nope"}, {"Authorization": "Basic tok-a"}):
        response = client.get("/api/v1/jobs", headers=headers)
        assert response.status_code == 401
        assert response.headers["www-authenticate"] == "Bearer"
        assert "token" in response.json()["detail"]


def test_cookie_and_header_name_the_owner(client, settings_env):
    from services.pipeline.jobs import create_job
    from services.pipeline.spec import JobSpec

    bobs = create_job(JobSpec(frames="0:1", spp=1, resolution=(8, 6)), "builtin:diffuse-box", owner="bob").id
    log = f"/api/v1/jobs/{bobs}/logs/finalize"  # read from the store alone: no Redis behind this client
    client.cookies.set(COOKIE_NAME, "tok-b")
    assert "the stage has not run" in client.get(log).json()["detail"]  # bob's job, as bob
    assert client.get(log, headers={"Authorization": "Bearer tok-a"}).json()["detail"] == f"no job {bobs}"
    # the header wins over a cookie
    assert client.get("/api/v1/jobs", headers={"Authorization": "Bearer nope"}).status_code == 401


def test_spec_errors_name_the_field():
    with pytest.raises(SpecInvalid) as caught:
        parse_spec({"spp": 0, "frames": "4:2", "filter": {"method": "median"}})
    fields = dict(caught.value.errors)
    assert set(fields) == {"spec.spp", "spec.frames", "spec.filter.method"}
    assert "greater than or equal to 1" in fields["spec.spp"]
    assert "empty or reversed" in fields["spec.frames"]
    assert not fields["spec.frames"].startswith("Value error")


def test_components_are_pairs_or_objects():
    pairs = parse_spec({"components": [["glass", "ET+D.*L"], {"name": "rest", "expression": "E.*L"}]})
    assert [(c.name, c.expression) for c in pairs.components] == [("glass", "ET+D.*L"), ("rest", "E.*L")]
    with pytest.raises(SpecInvalid) as caught:
        parse_spec({"components": [["glass", "ET+D.*L", "extra"]]})
    field, message = caught.value.errors[0]
    assert field == "spec.components.0" and "[name, expression]" in message and "3 items" in message


def test_json_job_needs_a_builtin_scene(client):
    auth = {"Authorization": "Bearer tok-a"}
    response = client.post("/api/v1/jobs", headers=auth, json={"frames": "0:2"})
    assert response.status_code == 422
    assert response.json()["errors"][0]["field"] == "spec.scene"
    response = client.post("/api/v1/jobs", headers=auth, json={"scene": "builtin:x", "spp": "many"})
    assert response.status_code == 422 and response.json()["errors"][0]["field"] == "spec.spp"


def test_more_frames_than_a_machine_word_counts_is_422_naming_the_frames(client):
    auth = {"Authorization": "Bearer tok-a"}
    for body in ({"scene": "builtin:cornell-glass", "frames": "0:9999999999999999999"},
                 {"scene": "builtin:cornell-glass", "animation": {"frames": 10 ** 20, "tracks": []}}):
        response = client.post("/api/v1/jobs", headers=auth, json=body)
        assert response.status_code == 422, response.text
        assert response.json()["errors"][0]["field"] == "spec.frames" and "over the limit" in response.json()["detail"]


def test_json_nested_deeper_than_the_parser_goes_is_422_naming_the_field(client):
    auth = {"Authorization": "Bearer tok-a"}
    deep = "[" * 100_000
    response = client.post("/api/v1/jobs", headers={**auth, "content-type": "application/json"}, content=deep)
    assert response.status_code == 422
    assert response.json()["errors"][0]["field"] == "body" and "nested too deeply" in response.json()["detail"]
    response = client.post("/api/v1/jobs", headers=auth, files={"bundle": ("b.zip", _zip_of(16))}, data={"spec": deep})
    assert response.status_code == 422
    assert response.json()["errors"][0]["field"] == "spec" and "nested too deeply" in response.json()["detail"]


def test_unknown_jobs_are_404_before_anything_else(client):
    auth = {"Authorization": "Bearer tok-a"}
    for path in ("/api/v1/jobs/not-a-job-id", "/api/v1/jobs/0123456789ab", "/api/v1/jobs/abc/frames/zero/render.exr"):
        assert client.get(path, headers=auth).status_code == 404, path


def _zip_of(size: int) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("scene.xml", b"x" * size)
    return buffer.getvalue()


def test_uploads_are_cut_off_at_the_limit(client, settings_env):
    auth = {"Authorization": "Bearer tok-a"}
    response = client.post("/api/v1/jobs", headers=auth, files={"bundle": ("b.zip", _zip_of(8192))},
                           data={"spec": json.dumps({"spp": 1})})
    assert response.status_code == 413
    assert response.json()["errors"][0]["field"] == "bundle" and "4096" in response.json()["detail"]
    response = client.post("/api/v1/jobs", headers=auth, files={"bundle": ("b.tar", b"tar")})
    assert response.status_code == 422 and ".zip" in response.json()["detail"]
    response = client.post("/api/v1/jobs", headers=auth, files={"bundle": ("b.zip", _zip_of(16))},
                           data={"spec": "{nope"})
    assert response.status_code == 422 and response.json()["errors"][0]["field"] == "spec"
    response = client.post("/api/v1/jobs", headers={**auth, "content-type": "multipart/form-data"}, content=b"--x\r\n")
    assert response.status_code == 422 and "boundary" in response.json()["detail"]
    # nothing of the refused uploads stays behind
    uploads = settings_env / ".uploads"
    assert not uploads.exists() or not any(uploads.iterdir())


def test_the_broker_going_away_under_celery_is_503_and_the_job_is_not_kept(client, settings_env, monkeypatch):
    """kombu's OperationalError, which is no redis.RedisError, answers as Redis's own do."""
    from kombu.exceptions import OperationalError

    from workers import scheduler

    def publish_fails(job):
        raise OperationalError("Error 111 connecting to 127.0.0.1:6379. Connection refused.")

    monkeypatch.setattr(scheduler, "submit", publish_fails)
    response = client.post("/api/v1/jobs", headers={"Authorization": "Bearer tok-a"},
                           json={"scene": "builtin:cornell-glass", "frames": "0:1", "spp": 1, "resolution": [8, 6]})
    assert response.status_code == 503 and response.headers["Retry-After"] == "5"
    assert response.json()["errors"][0]["field"] == "redis" and "Connection refused" in response.json()["detail"]
    assert list(settings_env.iterdir()) == []  # the store root, which the app made, holds no job


def test_the_reconcile_thread_outlives_a_failed_round(monkeypatch):
    import threading

    import api.app as app_module
    from kombu.exceptions import OperationalError

    rounds = []

    def reconcile_all():
        rounds.append(len(rounds))
        if len(rounds) == 3:
            stop.set()
        raise (OperationalError("broker gone") if len(rounds) == 1 else RuntimeError("a bug"))

    monkeypatch.setattr(app_module, "RECONCILE_EVERY_S", 0.01)
    monkeypatch.setattr(app_module.scheduler, "reconcile_all", reconcile_all)
    stop = threading.Event()
    app_module._reconcile_forever(stop)
    assert rounds == [0, 1, 2]
