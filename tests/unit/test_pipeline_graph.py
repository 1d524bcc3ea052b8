"""The stage graph and the state derived from it (pure logic, no stages run)."""
from __future__ import annotations

import pytest

from services.pipeline.graph import StageGraph, TaskKey, is_done, outputs
from services.pipeline.spec import JobSpec
from services.pipeline.state import TaskRecord, blocked, job_state, rebuild_records, remaining_inputs, save_record
from services.store.layout import JobLayout


def K(text: str) -> TaskKey:
    return TaskKey.parse(text)


def test_dependencies_clamp_at_the_ends_of_the_range():
    graph = StageGraph(range(2, 6), temporal=True)
    assert graph.deps(K("render:2")) == ()
    assert set(graph.deps(K("flow:2"))) == {K("render:2"), K("render:3")}
    assert K("flow:5") not in graph  # no frame 6 to flow to
    assert set(graph.deps(K("filter:2"))) == {K("render:2"), K("render:3"), K("flow:2")}
    assert set(graph.deps(K("filter:4"))) == {K("render:3"), K("render:4"), K("render:5"), K("flow:3"), K("flow:4")}
    assert set(graph.deps(K("filter:5"))) == {K("render:4"), K("render:5"), K("flow:4")}
    assert set(graph.deps(K("finalize"))) == {K(f"filter:{t}") for t in range(2, 6)}
    assert len(graph) == 4 + 3 + 4 + 1


def test_tasks_come_after_their_inputs_and_dependents_mirror_deps():
    graph = StageGraph(range(0, 7), temporal=True)
    position = {key: i for i, key in enumerate(graph.tasks)}
    for key in graph.tasks:
        for dep in graph.deps(key):
            assert position[dep] < position[key]
            assert key in graph.dependents(dep)
    assert graph.roots() == [K(f"render:{t}") for t in range(7)]


def test_spatial_filter_needs_no_flow():
    spec = JobSpec(frames="0:3", filter={"method": "nlmeans", "temporal": False})
    graph = StageGraph.for_spec(spec)
    assert not any(key.stage == "flow" for key in graph.tasks)
    assert graph.deps(K("filter:1")) == (K("render:1"),)
    none = StageGraph.for_spec(JobSpec(frames="0:3", filter={"method": "none"}))
    assert not any(key.stage == "flow" for key in none.tasks)
    single = StageGraph(range(0, 1), temporal=True)
    assert [str(k) for k in single.tasks] == ["render:0", "filter:0", "finalize"]


def test_task_keys_round_trip_and_reject_nonsense():
    for text in ("render:0", "flow:12", "filter:3", "finalize"):
        assert str(K(text)) == text
    assert K("render:3").filename == "render-0003"
    with pytest.raises(ValueError, match="unknown stage"):
        K("paint:1")
    with pytest.raises(ValueError, match="needs a frame"):
        TaskKey("render")
    with pytest.raises(ValueError, match="takes no frame"):
        TaskKey("finalize", 2)


def _touch_outputs(layout: JobLayout, key: TaskKey) -> None:
    for path in outputs(layout, key):
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"x")


def test_state_is_rebuilt_from_files(tmp_path):
    layout = JobLayout(tmp_path)
    graph = StageGraph(range(0, 4), temporal=True)
    for key in (K("render:0"), K("render:1"), K("flow:0")):
        _touch_outputs(layout, key)
    save_record(layout, K("render:1"), TaskRecord(state="done", seconds=1.5, attempts=2, runs=1))
    save_record(layout, K("render:2"), TaskRecord(state="failed", error="boom", errors=["boom"], attempts=3))
    # a directory where an output belongs is not an output
    layout.render(3).mkdir(parents=True)
    # filter writes three files: two of them are not enough
    layout.filtered(0).parent.mkdir(parents=True)
    layout.filtered(0).write_bytes(b"x")
    layout.preview(0).parent.mkdir(parents=True)
    layout.preview(0).write_bytes(b"x")
    records = rebuild_records(layout, graph)
    states = {str(k): r.state for k, r in records.items()}
    assert states["render:0"] == states["render:1"] == states["flow:0"] == "done"
    assert records[K("render:1")].seconds == 1.5
    assert states["render:2"] == "failed" and records[K("render:2")].error == "boom"
    assert states["render:3"] == "pending" and not is_done(layout, K("render:3"))
    assert states["filter:0"] == "pending"
    retried = rebuild_records(layout, graph, keep_failures=False)
    assert retried[K("render:2")].state == "pending"
    remaining = remaining_inputs(graph, records)
    assert remaining[K("filter:0")] == 0  # render 0, 1 and flow 0 are done
    assert remaining[K("flow:1")] == 1 and remaining[K("filter:1")] == 2
    assert K("render:0") not in remaining


def test_job_state_from_task_states():
    graph = StageGraph(range(0, 3), temporal=True)
    records = {key: TaskRecord() for key in graph.tasks}
    assert job_state(graph, records, cancelled=False) == "queued"
    records[K("render:0")].state = "running"
    assert job_state(graph, records, cancelled=False) == "running"
    records[K("render:0")].state = "failed"
    # render 1 and 2 can still run: a failed frame does not stop the others
    assert job_state(graph, records, cancelled=False) == "running"
    assert blocked(graph, records) == {K("flow:0"), K("filter:0"), K("filter:1"), K("finalize")}
    for t in (1, 2):
        records[K(f"render:{t}")].state = "done"
    records[K("flow:1")].state = "done"
    records[K("filter:2")].state = "done"
    assert job_state(graph, records, cancelled=False) == "failed"
    assert job_state(graph, records, cancelled=True) == "cancelled"
    for record in records.values():
        record.state = "done"
    assert job_state(graph, records, cancelled=False) == "done"


def test_the_eta_counts_run_time_only_not_the_wait_before_a_retry():
    from services.pipeline.status import remaining_seconds

    now = 10_000.0
    done = lambda seconds, at: TaskRecord(state="done", started=at, finished=at + seconds, seconds=seconds)
    records = {TaskKey("render", 0): done(2.0, 100.0), TaskKey("render", 1): done(4.0, 102.0),
               TaskKey("flow", 0): done(1.0, 110.0),
               # retried an hour after its failure, running for 1 s now
               TaskKey("render", 2): TaskRecord(state="running", started=now - 1.0, attempts=2),
               TaskKey("flow", 1): TaskRecord(state="queued"), TaskKey("filter", 0): TaskRecord()}
    # render:2 3 s to go (mean 3 less 1), flow:1 1 s, filter:0 the mean of all finished (7 / 3)
    assert remaining_seconds(records, now) == pytest.approx(3.0 - 1.0 + 1.0 + 7.0 / 3.0)
    records[TaskKey("flow", 1)] = TaskRecord(state="running", started=now - 5.0)  # over its mean: none left
    assert remaining_seconds(records, now) == pytest.approx((2.0 + 0.0 + 7.0 / 3.0) / 2)
    assert remaining_seconds({TaskKey("render", 0): TaskRecord(state="running", started=now)}, now) is None


def test_the_eta_shares_the_work_between_as_many_workers_as_ran_at_once():
    """Between one stage's end and the next one's start a single stage runs: dividing
    by the count running now nearly doubled the ETA at every such moment."""
    from services.pipeline.status import remaining_seconds

    now = 1_000.0
    done = lambda at: TaskRecord(state="done", started=at, finished=at + 2.0, seconds=2.0)
    records = {TaskKey("render", 0): done(100.0), TaskKey("render", 1): done(101.0),  # two workers
               TaskKey("render", 2): TaskRecord(state="running", started=now - 1.0),
               TaskKey("render", 3): TaskRecord(state="queued"), TaskKey("render", 4): TaskRecord()}
    assert remaining_seconds(records, now) == pytest.approx((1.0 + 2.0 + 2.0) / 2)
    back_to_back = {TaskKey("render", 0): done(100.0), TaskKey("render", 1): done(102.0),
                    TaskKey("render", 2): TaskRecord()}
    assert remaining_seconds(back_to_back, now) == pytest.approx(2.0)
