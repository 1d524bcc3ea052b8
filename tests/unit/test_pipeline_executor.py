"""The in-process executor's scheduling, with the stage calls replaced by a recorder
that writes each stage's output files (pure scheduling logic; the real stages run in
tests/integration)."""
from __future__ import annotations

import threading
import time

import pytest

from services.pipeline import executor as executor_module
from services.pipeline.executor import run_job
from services.pipeline.graph import StageGraph, TaskKey, outputs
from services.pipeline.spec import JobSpec
from services.pipeline.state import load_record
from services.store.layout import JobLayout


class Recorder:
    def __init__(self, layout: JobLayout, failing: dict[str, int] | None = None, seconds: float = 0.01):
        self.layout, self.failing, self.seconds = layout, dict(failing or {}), seconds
        self.lock = threading.Lock()
        self.started: list[str] = []
        self.finished: list[str] = []
        self.calls: dict[str, int] = {}

    def __call__(self, layout, spec, key: TaskKey, attempt: int) -> float:
        name = str(key)
        with self.lock:
            self.started.append(name)
            self.calls[name] = self.calls.get(name, 0) + 1
            graph = StageGraph.for_spec(spec)
            missing = [str(dep) for dep in graph.deps(key) if str(dep) not in self.finished]
        assert not missing, f"{name} started before {missing}"
        time.sleep(self.seconds * (3 if key.stage == "render" else 1))
        if self.failing.get(name, 0) > 0:
            self.failing[name] -= 1
            raise RuntimeError(f"{name} broke")
        for path in outputs(layout, key):
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(b"x")
        with self.lock:
            self.finished.append(name)
        return self.seconds


@pytest.fixture
def job(tmp_path):
    return JobLayout(tmp_path / "job"), JobSpec(frames="0:6", spp=1)


def test_runs_every_stage_once_in_dependency_order_and_streams(job, monkeypatch):
    layout, spec = job
    recorder = Recorder(layout)
    monkeypatch.setattr(executor_module, "execute", recorder)
    events = []
    result = run_job(layout, spec, progress=events.append)
    graph = StageGraph.for_spec(spec)
    assert result.state == "done"
    assert sorted(recorder.calls) == sorted(str(k) for k in graph.tasks)
    assert set(recorder.calls.values()) == {1}
    # the filter of frame 0 ran before the last frame finished rendering
    assert recorder.finished.index("filter:0") < recorder.finished.index("render:5")
    assert recorder.started[:1] == ["render:0"]
    assert events[-1].done == events[-1].total == len(graph)
    assert load_record(layout, TaskKey("render", 3)).runs == 1


def test_a_failing_frame_is_retried_then_fails_alone(job, monkeypatch):
    layout, spec = job
    recorder = Recorder(layout, failing={"render:2": 99})
    monkeypatch.setattr(executor_module, "execute", recorder)
    result = run_job(layout, spec, attempts=3, backoff_s=0.0)
    assert result.state == "failed"
    assert recorder.calls["render:2"] == 3
    record = result.records[TaskKey("render", 2)]
    assert record.state == "failed" and record.attempts == 3
    assert record.error == "RuntimeError: render:2 broke" and len(record.errors) == 3
    # every other render, and whatever does not need frame 2, still ran
    for t in (0, 1, 3, 4, 5):
        assert result.records[TaskKey("render", t)].state == "done"
    assert result.records[TaskKey("filter", 5)].state == "done"
    assert result.records[TaskKey("filter", 1)].state == "pending"
    assert result.records[TaskKey("finalize")].state == "pending"
    assert load_record(layout, TaskKey("render", 2)).state == "failed"


def test_a_transient_failure_recovers_and_rerun_resumes(job, monkeypatch):
    layout, spec = job
    first = Recorder(layout, failing={"flow:1": 1})
    monkeypatch.setattr(executor_module, "execute", first)
    result = run_job(layout, spec, attempts=3, backoff_s=0.0)
    assert result.state == "done"
    assert first.calls["flow:1"] == 2
    assert result.records[TaskKey("flow", 1)].errors == ["RuntimeError: flow:1 broke"]
    # everything is on disk now: a second run has nothing to do
    second = Recorder(layout)
    monkeypatch.setattr(executor_module, "execute", second)
    assert run_job(layout, spec).state == "done"
    assert second.calls == {}
    # losing one output re-runs that stage and only what cannot be skipped... which is only it
    layout.render(4).unlink()
    third = Recorder(layout)
    monkeypatch.setattr(executor_module, "execute", third)
    assert run_job(layout, spec).state == "done"
    assert third.calls == {"render:4": 1}


def test_a_crash_in_one_lane_stops_the_other_before_the_error_is_raised(job, monkeypatch):
    """A bug outside a stage (here the progress callback) ends the job; the other lane
    finishes the stage it is in and starts no other, so nothing runs on afterwards."""
    layout, spec = job
    recorder = Recorder(layout)
    monkeypatch.setattr(executor_module, "execute", recorder)

    def progress(event):
        if str(event.key) == "flow:0" and event.state == "running":
            raise KeyError("a broken progress display")

    with pytest.raises(KeyError, match="a broken progress display"):
        run_job(layout, spec, progress=progress)
    assert not [t for t in threading.enumerate() if t.name.startswith("pathfarm-")]
    started = len(recorder.started)
    time.sleep(0.2)
    assert len(recorder.started) == started and "render:5" not in recorder.started
