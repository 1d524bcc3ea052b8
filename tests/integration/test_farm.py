"""A job over HTTP through the real farm: redis-server, two `pathfarm worker`
processes, uvicorn; tiny renders of builtin:cornell-glass (32x24, 2 spp)."""
from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from services.store.exr import read_exr

pytestmark = pytest.mark.integration
EXAMPLE = Path(__file__).parents[1] / "data" / "scenes" / "cornell-xml"


def _finite_layers(path) -> dict:
    layers, attributes = read_exr(path)
    assert layers, f"{path} has no layers"
    for name, array in layers.items():
        assert np.isfinite(array).all(), f"{path}: layer {name} holds non-finite values"
    return layers


def test_job_over_http_reaches_done_with_every_output_present_and_finite(farm, alice):
    job_id = farm.submit(frames="0:4")
    first = farm.status(job_id)
    assert first["state"] in ("queued", "running") and first["total"] == 4 + 3 + 4 + 1
    final = farm.wait(job_id, "done", timeout=180)
    assert final["done"] == final["total"] == 12 and final["progress"] == 1.0
    assert final["errors"] == []
    for frame in final["frames"]:
        stages = ["render", "filter"] + (["flow"] if frame["t"] < 3 else [])
        for stage in stages:
            assert frame[stage]["state"] == "done" and frame[stage]["attempts"] == 1, (frame["t"], stage, frame[stage])
        assert (frame["flow"] is None) == (frame["t"] == 3)
    assert final["finalize"]["state"] == "done"
    assert set(final["timings"]) == {"render", "flow", "filter", "finalize"}
    assert final["timings"]["render"]["count"] == 4

    records = farm.records(job_id)
    assert {name: record["runs"] for name, record in records.items()} == dict.fromkeys(records, 1)
    assert len({record["pid"] for record in records.values()}) >= 2, "both workers should have taken stages"

    layout = farm.layout(job_id)
    for t in range(4):
        for name, path in (("render.exr", layout.render(t)), ("filtered.exr", layout.filtered(t)),
                           ("preview.png", layout.preview(t)), ("noisy.png", layout.noisy_preview(t))):
            response = alice.get(f"/jobs/{job_id}/frames/{t}/{name}")
            assert response.status_code == 200, (t, name, response.text)
            assert response.content == path.read_bytes()
        render_layers = _finite_layers(layout.render(t))
        assert render_layers["color"].shape == (24, 32, 3)
        filtered = _finite_layers(layout.filtered(t))
        assert filtered["color"].shape == (24, 32, 3)
        assert filtered["color"].max() > 0, "a lit Cornell box is not black"
        if t < 3:
            assert alice.get(f"/jobs/{job_id}/frames/{t}/flow.exr").content == layout.flow(t).read_bytes()
            _finite_layers(layout.flow(t))
    assert alice.get(f"/jobs/{job_id}/frames/3/flow.exr").status_code == 404
    assert alice.get(f"/jobs/{job_id}/frames/4/render.exr").status_code == 404

    report = alice.get(f"/jobs/{job_id}/report")
    assert report.status_code == 200
    body = report.json()
    assert body == json.loads(layout.report.read_text())
    assert body["frames"] == [0, 4] and body["errors"] == []
    assert set(body["timings"]) == {"render", "flow", "filter"}
    assert "components" in body["render"]["attributes"]
    assert layout.contact_sheet.stat().st_size > 0
    assert layout.animation_mp4.stat().st_size > 0

    metrics = alice.get("/metrics").text
    assert 'pathfarm_tasks_total{outcome="done",stage="render"}' in metrics
    done_renders = float(metrics.split('pathfarm_tasks_total{outcome="done",stage="render"}')[1].split()[0])
    assert done_renders >= 4
    assert 'pathfarm_stage_duration_seconds_count{stage="filter"}' in metrics
    assert 'pathfarm_jobs{state="done"}' in metrics
    health = alice.get("/healthz").json()
    assert health == {"status": "ok", "redis": "ok", "store": "ok"}


def test_submit_cli_follows_the_event_stream_to_the_result(api_server, two_workers, pathfarm_cli, tokens):
    result = subprocess.run(
        [*pathfarm_cli, "submit", "builtin:cornell-glass", "--frames", "0:3", "--spp", "2", "--width", "32", "--height", "24",
         "--api", api_server.url, "--token", tokens["alice"], "--wait"], env=api_server.env, capture_output=True, text=True, timeout=180)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "report:" in result.stdout
    frame_lines = [line for line in result.stdout.splitlines() if line.startswith("frame ")]
    assert len(frame_lines) == 3 and all("filtered.exr" in line for line in frame_lines)


def test_submit_cli_says_so_when_the_job_it_follows_is_cancelled(api_server, two_workers, pathfarm_cli, tokens, alice):
    follower = subprocess.Popen(
        [*pathfarm_cli, "submit", "builtin:cornell-glass", "--frames", "0:8", "--spp", "32", "--width", "64", "--height",
         "48", "--api", api_server.url, "--token", tokens["alice"], "--wait"], env=api_server.env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        created = follower.stdout.readline()  # "job ID queued: URL"
        job_id = created.split()[1]
        assert alice.post(f"/jobs/{job_id}/cancel").status_code == 200, created
        stdout, stderr = follower.communicate(timeout=60)
    finally:
        follower.kill()
    assert follower.returncode == 1, stdout + stderr
    assert f"job {job_id} cancelled" in stderr
    assert "report:" not in stdout


def test_submit_cli_sends_an_xml_whose_include_lies_beside_it(api_server, two_workers, pathfarm_cli, tokens,
                                                             tmp_path):
    """`submit` zips the .xml with the files it names at their places: the include lands
    at the zip's root beside the scene, which the farm tells apart as the one no other
    .xml includes."""
    bundle = tmp_path / "beside"
    shutil.copytree(EXAMPLE, bundle)
    (bundle / "parts" / "materials.xml").rename(bundle / "materials.xml")
    scene = bundle / "scene.xml"
    scene.write_text(scene.read_text().replace("parts/materials.xml", "materials.xml"))
    result = subprocess.run(
        [*pathfarm_cli, "submit", str(scene), "--frames", "0:1", "--spp", "1", "--width", "16", "--height", "12",
         "--api", api_server.url, "--token", tokens["alice"], "--wait"], env=api_server.env, capture_output=True,
        text=True, timeout=180)
    assert result.returncode == 0, result.stdout + result.stderr
    assert sum(line.startswith("frame ") for line in result.stdout.splitlines()) == 1


def test_sse_stream_reports_changes_and_ends(farm, alice):
    # Stages of a few hundred ms each, so the stream (polled every 0.25 s) sees the job
    # part-way: a tiny job could finish between two polls.
    job_id = farm.submit(frames="0:3", spp=32, resolution=[64, 48])
    states, last = [], None
    with alice.stream("GET", f"/jobs/{job_id}/events", timeout=120) as stream:
        assert stream.status_code == 200
        assert stream.headers["content-type"].startswith("text/event-stream")
        event = None
        for line in stream.iter_lines():
            if line.startswith("event:"):
                event = line.split(":", 1)[1].strip()
            elif line.startswith("data:"):
                last = json.loads(line[5:])
                states.append((event, last["state"], last["done"]))
                if event == "end":
                    break
    assert states[-1][0] == "end" and last["state"] == "done"
    done_counts = [done for event, _, done in states if event == "status"]
    assert done_counts == sorted(done_counts) and len(set(done_counts)) >= 3, states


def test_an_urgent_job_overtakes_the_queue(farm):
    slow = {"spp": 32, "resolution": [64, 48]}
    routine = farm.submit(frames="0:8", priority=0, **slow)
    urgent = farm.submit(frames="0:2", priority=9, **slow)
    farm.wait(urgent, "done", timeout=180)
    farm.wait(routine, "done", timeout=180)
    starts = lambda job_id: sorted(r["started"] for n, r in farm.records(job_id).items() if n.startswith("render:"))
    routine_starts, urgent_starts = starts(routine), starts(urgent)
    # when the urgent job came, at most a few routine renders had started; the rest waited for it
    assert max(urgent_starts) < routine_starts[4], (urgent_starts, routine_starts)
