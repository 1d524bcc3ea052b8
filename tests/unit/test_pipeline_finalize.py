"""finalize on hand-made stage outputs: the contact sheet's grid, the video (real
ffmpeg), and a report that says what was modelled and why, with timings and errors."""
from __future__ import annotations

import json
import shutil
import subprocess

import cv2
import numpy as np
import pytest

from services.pipeline.finalize import LABEL_HEIGHT, finalize
from services.pipeline.graph import StageGraph, TaskKey, outputs
from services.pipeline.spec import JobSpec
from services.pipeline.state import TaskRecord, save_record
from services.store.atomic import atomic_path
from services.store.exr import write_exr
from services.store.layout import JobLayout

ANALYSIS = {"components": ["diffuse_direct", "residual"], "dropped": {"transmission": "no T lobe in the scene"},
            "reasons": {"diffuse_direct": "a path such as EDL is possible", "residual": "ERL is possible"},
            "expressions": {"diffuse_direct": "EDL", "residual": ""}}


@pytest.fixture
def finished_stages(tmp_path):
    layout = JobLayout(tmp_path / "job")
    spec = JobSpec(frames="2:7", spp=1)
    graph = StageGraph.for_spec(spec)
    for key in graph.tasks:
        if key.stage == "finalize":
            continue
        for path in outputs(layout, key):
            path.parent.mkdir(parents=True, exist_ok=True)
        if key.stage == "render":
            image = np.full((12, 10, 3), 0.1 * key.t, np.float32)
            image[0, 0, 0] = np.nan if key.t == 3 else image[0, 0, 0]
            write_exr(layout.render(key.t), {"color": image},
                      {"components": "diffuse_direct,residual", "analysis": json.dumps(ANALYSIS)})
        elif key.stage == "filter":
            for path in (layout.preview(key.t), layout.noisy_preview(key.t)):
                cv2.imwrite(str(path), np.full((12, 10, 3), 40 * key.t, np.uint8))
            layout.filtered(key.t).write_bytes(b"exr")
        else:
            layout.flow(key.t).write_bytes(b"exr")
        errors = ["RuntimeError: flaky"] if key == TaskKey("filter", 4) else []
        save_record(layout, key, TaskRecord(state="done", seconds=0.5 + 0.1 * (key.t or 0), started=100.0 + (key.t or 0),
                                            finished=101.0 + (key.t or 0), attempts=1 + len(errors), runs=1, errors=errors))
    return layout, spec


def test_contact_sheet_video_and_report(finished_stages):
    layout, spec = finished_stages
    report = finalize(layout, spec)
    sheet = cv2.imread(str(layout.contact_sheet))
    assert sheet.shape == (2 * (12 + LABEL_HEIGHT), 3 * 10, 3)  # 5 frames: a 2 x 3 grid
    # tile 4 (frame 6) sits in row 1, column 1 under its label; tile 5's slot stays black
    assert tuple(sheet[12 + LABEL_HEIGHT + LABEL_HEIGHT + 5, 15]) == (240, 240, 240)
    assert sheet[-1, -1].tolist() == [0, 0, 0]
    assert report["outputs"]["contact_grid"] == [2, 3]
    assert report["components"] == {"diffuse_direct": {"expression": "EDL", "why": "a path such as EDL is possible"},
                                    "residual": {"expression": "", "why": "ERL is possible"}}
    assert report["dropped"] == {"transmission": "no T lobe in the scene"}
    assert report["render"]["nonfinite_per_frame"][3] == 1 and report["render"]["nonfinite_per_frame"][2] == 0
    assert report["timings"]["render"]["count"] == 5
    assert report["timings"]["render"]["max_s"] == pytest.approx(0.5 + 0.1 * 6)
    assert report["errors"] == [{"task": "filter:4", "stage": "filter", "frame": 4, "error": "RuntimeError: flaky",
                                 "final": False}]
    assert report["wall_s"] == pytest.approx((101.0 + 6) - (100.0 + 2))  # first start to last finish
    assert json.loads(layout.report.read_text())["frames"] == [2, 7]
    # redelivered: the first run's own record is no input of the report, so the same bytes
    first = layout.report.read_bytes()
    save_record(layout, TaskKey("finalize"), TaskRecord(state="done", seconds=0.2, started=120.0, finished=120.2,
                                                        attempts=1, runs=1))
    finalize(layout, spec)
    assert layout.report.read_bytes() == first


def test_video_has_every_frame(finished_stages):
    assert shutil.which("ffmpeg") and shutil.which("ffprobe"), "ffmpeg is missing: run `make setup` (Debian package ffmpeg)"
    layout, spec = finished_stages
    finalize(layout, spec)
    probe = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                            "stream=nb_read_frames,width,height", "-of", "json", str(layout.animation_mp4)],
                           capture_output=True, text=True, check=True)
    stream = json.loads(probe.stdout)["streams"][0]
    assert int(stream["nb_read_frames"]) == 5
    assert (stream["width"], stream["height"]) == (10, 12)


def test_a_failing_ffmpeg_leaves_the_job_done_and_says_why(finished_stages, tmp_path, monkeypatch):
    """The video is optional: an ffmpeg without libx264 (or any that fails) must not
    fail a job whose frames are filtered; the report says what ffmpeg said."""
    layout, spec = finished_stages
    layout.animation_mp4.parent.mkdir(parents=True, exist_ok=True)
    layout.animation_mp4.write_bytes(b"an earlier run's video")
    tools = tmp_path / "tools"
    tools.mkdir()
    (tools / "ffmpeg").write_text("#!/bin/sh\necho 'Unknown encoder libx264' >&2\nexit 1\n")
    (tools / "ffmpeg").chmod(0o755)
    monkeypatch.setenv("PATH", f"{tools}:/usr/bin:/bin")
    report = finalize(layout, spec)
    assert report["outputs"]["animation"] is None
    assert report["outputs"]["no_animation"] == "ffmpeg failed (status 1): Unknown encoder libx264"
    assert not layout.animation_mp4.exists(), "a video of frames since redone is not left beside the report"
    assert layout.report.exists() and layout.contact_sheet.exists()


def test_without_ffmpeg_the_report_says_so(finished_stages, monkeypatch, tmp_path):
    layout, spec = finished_stages
    monkeypatch.setenv("PATH", str(tmp_path / "nothing"))
    report = finalize(layout, spec)
    assert report["outputs"]["animation"] is None
    assert report["outputs"]["no_animation"] == "the worker that finished the job has no ffmpeg"


def test_finalize_removes_what_killed_writers_left(finished_stages):
    """A stage SIGKILLed mid-write (a cancel, a lost worker) leaves atomic_path's
    temporary, the size of the output; once every stage is done none is anyone's."""
    layout, spec = finished_stages
    # entered and never left, as a writer killed inside atomic_path leaves its temporary
    left = [atomic_path(path).__enter__() for path in (layout.render(3), layout.filtered(4),
                                                       layout.task_record("flow-0002"))]
    users = [layout.render(0).parent / ".keep", layout.preview(0).parent / "notes.0003.exr",
             layout.root / ".env.defaults", layout.render(0).parent / ".0003.exr.k2v9_x1a.exr"]
    for path in users:
        path.write_text("the user's")
    finalize(layout, spec)
    assert [p for p in left if p.exists()] == []
    assert all(p.exists() for p in users)
