"""Bad input and access over HTTP against the real API: tokens and owners, bad specs,
hostile bundles, oversize uploads. Every refusal is a 4xx whose message names the
problem, and nothing of a refused job is left in the store."""
from __future__ import annotations

import io
import json
import zipfile

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.integration

SCENE_XML = """<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="4"/></integrator>
  <sensor type="perspective">
    <float name="fov" value="45"/>
    <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="24"/></film>
  </sensor>
  <bsdf type="diffuse" id="checker">
    <texture type="bitmap" name="reflectance"><string name="filename" value="{texture}"/></texture>
  </bsdf>
  <shape type="sphere" id="ball"><ref id="checker"/></shape>
  <emitter type="constant"/>
</scene>
"""


def _png() -> bytes:
    tile = (np.indices((16, 16)).sum(axis=0) % 2 * 255).astype(np.uint8)
    return cv2.imencode(".png", np.stack([tile] * 3, axis=-1))[1].tobytes()


def _zip(entries: dict[str, bytes], links: dict[str, str] | None = None) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
        for name, target in (links or {}).items():
            info = zipfile.ZipInfo(name)
            info.external_attr = (0o120777 << 16)
            archive.writestr(info, target)
    return buffer.getvalue()


def _upload(client, filename: str, data: bytes, spec: dict | None = None):
    files = {"bundle": (filename, data, "application/octet-stream")}
    return client.post("/jobs", files=files, data={"spec": json.dumps(spec or {"frames": "0:1", "spp": 1})})


def _refused(response, code: int, field: str, words: str):
    assert response.status_code == code, response.text
    body = response.json()
    assert any(error["field"] == field for error in body["errors"]), body
    assert words.lower() in body["detail"].lower(), body
    return body


def _uploads_left(store) -> list:
    uploads = store / ".uploads"
    return list(uploads.iterdir()) if uploads.exists() else []


def _jobs_on_disk(store) -> set[str]:
    return {p.name for p in store.iterdir() if not p.name.startswith(".")}


def test_tokens_and_owners(farm, alice, bob, anonymous, api_server):
    job_id = farm.submit(frames="0:1")
    assert anonymous.get("/jobs").status_code == 401
    assert anonymous.get(f"/jobs/{job_id}").status_code == 401
    assert anonymous.post("/jobs", json={"scene": "builtin:cornell-glass"}).status_code == 401
    forged = anonymous.get("/jobs", headers={"Authorization": "Bearer not-a-token"})
    assert forged.status_code == 401 and forged.headers["www-authenticate"] == "Bearer"
    # the dashboard's cookie works like the header
    anonymous.cookies.set("pathfarm_token", "alice-token")
    assert anonymous.get(f"/jobs/{job_id}").status_code == 200
    anonymous.cookies.clear()

    assert job_id in [job["id"] for job in alice.get("/jobs").json()["jobs"]]
    assert job_id not in [job["id"] for job in bob.get("/jobs").json()["jobs"]]
    for method, path in (("GET", ""), ("GET", "/events"), ("GET", "/report"), ("GET", "/frames/0/render.exr"),
                         ("GET", "/logs/render-0000"), ("POST", "/cancel"), ("POST", "/retry"), ("DELETE", "")):
        response = bob.request(method, f"/jobs/{job_id}{path}")
        assert response.status_code == 404, (method, path, response.text)
    assert alice.get("/jobs/0123456789ab").status_code == 404
    bad_frame = alice.get(f"/jobs/{job_id}/frames/zero/render.exr")
    assert bad_frame.status_code == 422 and bad_frame.json()["errors"][0]["field"] == "t"
    assert alice.get(f"/jobs/{job_id}/frames/0/secret.txt").status_code == 422
    assert alice.get("/jobs/..%2F..%2Fetc").status_code == 404
    farm.wait(job_id, "done")
    assert alice.get(f"/jobs/{job_id}/logs/render-0000").text.count("=== render:0 attempt 1") == 1
    assert alice.post(f"/jobs/{job_id}/cancel").status_code == 409
    assert alice.post(f"/jobs/{job_id}/retry").status_code == 409
    assert alice.delete(f"/jobs/{job_id}").status_code == 204
    assert not farm.layout(job_id).root.exists()
    assert alice.get(f"/jobs/{job_id}").status_code == 404


@pytest.mark.parametrize("spec, field, words", [
    ({"spp": -2}, "spec.spp", "greater than or equal to 1"),
    ({"frames": "5:2"}, "spec.frames", "empty or reversed"),
    ({"frames": "3:3"}, "spec.frames", "empty or reversed"),
    ({"frames": "one:two"}, "spec.frames", "start:stop"),
    ({"frames": "10:25"}, "spec.frames", "run past"),
    ({"frames": "0:20"}, "spec.frames", "over the limit"),
    ({"resolution": [100000, 24]}, "spec.resolution", "over the limit"),
    ({"resolution": [0, 24]}, "spec.resolution", "positive"),
    ({"spp": 100000}, "spec.spp", "over the limit"),
    ({"max_depth": 1000}, "spec.max_depth", "over the limit"),
    ({"priority": 12}, "spec.priority", "less than or equal to 9"),
    ({"colour": "red"}, "spec.colour", "extra"),
    ({"frames": None}, "spec.frames", "24 frames is over the limit"),  # the built-in's own animation
    ({"components": [{"name": "x", "expression": "((("}]}, "spec.components", "empty alternative"),
    ({"components": [{"name": "a", "expression": "EDL"}, {"name": "a", "expression": "ERL"}]}, "spec.components",
     "used twice"),
    ({"components": [{"name": "motion", "expression": "EDL"}]}, "spec.components", "reserved"),
    ({"scene": "builtin:no-such-scene"}, "spec.scene", "unknown built-in scene"),
    ({"scene": "scene.xml"}, "spec.scene", "builtin:NAME"),
    ({"animation": {"frames": 2, "tracks": [{"target": "teapot", "keys": [{"frame": 0}]}]}},
     "spec.animation", "'teapot' is not an object"),
    ({"animation": {"frames": 4, "tracks": [{"target": "glass_ball", "keys": [{"frame": 2}, {"frame": 1}]}]}},
     "spec.animation.tracks.0", "must increase"),
])
def test_bad_specs_are_422_naming_the_field(alice, store, spec, field, words):
    before = _jobs_on_disk(store)
    body = {"scene": "builtin:cornell-glass", "frames": "0:2", "spp": 1, "resolution": [32, 24], **spec}
    _refused(alice.post("/jobs", json=body), 422, field, words)
    assert _jobs_on_disk(store) == before


def test_non_finite_numbers_and_broken_bodies(alice):
    raw = ('{"scene": "builtin:cornell-glass", "frames": "0:2", "animation": {"frames": 2, "tracks": ['
           '{"target": "glass_ball", "keys": [{"frame": 0, "translate": [NaN, 0, 0]}]}]}}')
    response = alice.post("/jobs", content=raw, headers={"content-type": "application/json"})
    _refused(response, 422, "spec.animation.tracks.0.keys.0.translate", "finite")
    huge = raw.replace("NaN", "1e999")
    _refused(alice.post("/jobs", content=huge, headers={"content-type": "application/json"}), 422,
             "spec.animation.tracks.0.keys.0.translate", "finite")
    _refused(alice.post("/jobs", content="{not json", headers={"content-type": "application/json"}), 422, "body", "JSON")
    _refused(alice.post("/jobs", content="[1, 2]", headers={"content-type": "application/json"}), 422, "spec", "object")
    assert alice.post("/jobs", content="hello", headers={"content-type": "text/plain"}).status_code == 415


@pytest.mark.parametrize("name, make, words", [
    ("malformed.xml", lambda: b"<scene version='3.0.0'><shape type='sphere'></scene>", "not well-formed"),
    ("plugin.xml", lambda: SCENE_XML.replace('type="diffuse"', 'type="velvet-ish"').format(texture="t.png").encode(),
     "unknown bsdf plugin"),
    ("absolute.xml", lambda: SCENE_XML.format(texture="/etc/passwd.png").encode(), "absolute"),
    ("dotdot.xml", lambda: SCENE_XML.format(texture="../secret.png").encode(), "'..'"),
    ("missing.xml", lambda: SCENE_XML.format(texture="textures/none.png").encode(), "not found"),
    ("link.zip", lambda: _zip({"scene.xml": SCENE_XML.format(texture="t.png").encode()}, {"t.png": "/etc/passwd"}),
     "symbolic link"),
    ("escape.zip", lambda: _zip({"scene.xml": SCENE_XML.format(texture="t.png").encode(), "../t.png": _png()}), "'..'"),
    ("two.zip", lambda: _zip({"a.xml": b"<scene/>", "b.xml": b"<scene/>"}), "included by no other"),
    ("none.zip", lambda: _zip({"textures/t.png": _png()}), "scene's .xml at its root; found none"),
    ("notazip.zip", lambda: b"PK\x03\x04 this is no zip", "not a readable zip"),
    ("scene.txt", lambda: b"<scene/>", ".zip"),
])
def test_hostile_or_broken_bundles_are_422(alice, store, name, make, words):
    before = _jobs_on_disk(store)
    _refused(_upload(alice, name, make()), 422, "bundle", words)
    assert _jobs_on_disk(store) == before
    assert _uploads_left(store) == []


def test_a_good_bundle_is_accepted_copied_and_deletable(farm, alice, store):
    data = _zip({"scene.xml": SCENE_XML.format(texture="textures/checker.png").encode(), "textures/checker.png": _png()})
    response = _upload(alice, "good.zip", data, {"frames": "0:1", "spp": 1})
    assert response.status_code == 201, response.text
    job_id = response.json()["id"]
    layout = farm.layout(job_id)
    assert (layout.scene_dir / "scene.xml").is_file() and (layout.scene_dir / "textures" / "checker.png").is_file()
    spec = json.loads(layout.spec.read_text())
    assert spec["scene"] is None and spec["frames"] == "0:1"
    bare = _upload(alice, "bare.xml", SCENE_XML.replace(
        '<texture type="bitmap" name="reflectance"><string name="filename" value="{texture}"/></texture>', "").encode())
    assert bare.status_code == 201, bare.text
    for created in (job_id, bare.json()["id"]):
        assert alice.delete(f"/jobs/{created}").status_code == 204
        assert not farm.layout(created).root.exists()


def test_uploads_over_the_limit_are_413_and_leave_nothing(alice, store):
    before = _jobs_on_disk(store)
    big = _zip({"scene.xml": SCENE_XML.format(texture="t.png").encode(),
                "t.png": np.random.default_rng(0).bytes(3 * 1024 * 1024)})
    _refused(_upload(alice, "big.zip", big), 413, "bundle", "limit")

    def chunks():  # no Content-Length: the limit must hold while streaming
        boundary = b"xyzzy"
        yield b"--" + boundary + b'\r\nContent-Disposition: form-data; name="bundle"; filename="big.zip"\r\n\r\n'
        for _ in range(40):
            yield b"\0" * (128 * 1024)
        yield b"\r\n--" + boundary + b"--\r\n"

    streamed = alice.post("/jobs", content=chunks(), headers={"content-type": "multipart/form-data; boundary=xyzzy"})
    _refused(streamed, 413, "bundle", "limit")
    assert _jobs_on_disk(store) == before
    assert _uploads_left(store) == []
    _refused(alice.post("/jobs", files={"other": ("x.txt", b"x")}), 422, "other", "unknown form field 'other'")
    _refused(alice.post("/jobs", files={"spec": (None, "{}")}), 422, "bundle", "file field named bundle")


def test_a_misspelt_field_or_a_body_cut_short_is_422_not_a_job_with_defaults(alice, store):
    before = _jobs_on_disk(store)
    data = _zip({"scene.xml": SCENE_XML.format(texture="t.png").encode(), "t.png": _png()})
    misspelt = alice.post("/jobs", files={"bundle": ("good.zip", data)}, data={"spce": json.dumps({"spp": 7})})
    _refused(misspelt, 422, "spce", "unknown form field 'spce'")
    boundary = b"xyzzy"
    cut = (b"--" + boundary + b'\r\nContent-Disposition: form-data; name="bundle"; filename="good.zip"\r\n\r\n' + data
           + b"\r\n--" + boundary + b'\r\nContent-Disposition: form-data; name="spec"\r\n\r\n{"spp": 7}')
    response = alice.post("/jobs", content=cut, headers={"content-type": "multipart/form-data; boundary=xyzzy"})
    _refused(response, 422, "body", "closing boundary")
    assert _jobs_on_disk(store) == before
    assert _uploads_left(store) == []


def test_unknown_routes_and_methods_have_the_error_body(alice):
    _refused(alice.get("/nope"), 404, "", "not found")
    _refused(alice.request("PATCH", "/jobs"), 405, "", "method not allowed")
