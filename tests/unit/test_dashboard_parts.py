"""The dashboard's pure parts: how durations and ages read, which cells a job's grid
has, what the report panel takes from report.json, and how worker answers merge."""
from __future__ import annotations

import pytest

from api.dashboard import present
from api.dashboard.workers import SEEN_WINDOW_S, merge, tasks_from_reply


@pytest.mark.parametrize("seconds, text", [
    (None, "—"), (float("nan"), "—"), (0.04, "0.0 s"), (3.25, "3.2 s"), (42.4, "42 s"),
    (245, "4 min 05 s"), (7620, "2 h 07 min"), (-2.4, "0.0 s"),
])
def test_duration_reads_like_a_person_says_it(seconds, text):
    assert present.duration(seconds) == text


@pytest.mark.parametrize("age, text", [(2, "just now"), (30, "30 s ago"), (150, "2 min ago"), (7300, "2 h ago"),
                                       (3 * 86400, "3 d ago")])
def test_ago(age, text):
    assert present.ago(1000.0, 1000.0 + age) == text


def _stage(state: str, queued: bool = False) -> dict:
    return {"state": state, "queued": queued}


def test_grid_has_no_flow_out_of_the_last_frame_and_shows_queued():
    status = {
        "frames": [
            {"t": 5, "render": _stage("done"), "flow": _stage("running"), "filter": _stage("pending", queued=True)},
            {"t": 6, "render": _stage("failed"), "flow": None, "filter": _stage("pending")},
        ],
        "finalize": _stage("pending"),
    }
    rows = dict(present.grid_rows(status))
    assert list(rows) == ["render", "flow", "filter"]
    assert [c.state for c in rows["render"]] == ["done", "failed"]
    assert [c.state for c in rows["flow"]] == ["running", "none"]
    assert [c.state for c in rows["filter"]] == ["queued", "pending"]
    assert [c.task for c in rows["filter"]] == ["filter:5", "filter:6"]
    assert rows["render"][1].glyph == "✕" and rows["filter"][0].glyph == "○"
    assert present.finalize_cell(status).task == "finalize"


def test_a_spatial_only_job_has_no_flow_row():
    status = {"frames": [{"t": 0, "render": _stage("done"), "filter": _stage("done")}], "finalize": _stage("done")}
    assert [stage for stage, _ in present.grid_rows(status)] == ["render", "filter"]


def test_report_components_and_figures():
    report = {
        "components": {"diffuse_direct": {"expression": "EDL", "why": "EDL is possible"},
                       "reflection": {"expression": "ER+D.*L", "why": "ERDL is possible"}},
        "dropped": {"transmission": "no T lobe in the scene"},
        "quality": {"relmse": {"noisy": 0.5, "filtered": 0.012345}, "equal_error_spp": 64},
    }
    modelled, dropped = present.report_components(report)
    assert modelled == [("diffuse_direct", "EDL", "EDL is possible"), ("reflection", "ER+D.*L", "ERDL is possible")]
    assert dropped == [("transmission", "no T lobe in the scene")]
    assert present.report_figures(report) == [
        ("quality · relmse · noisy", "0.5"), ("quality · relmse · filtered", "0.01235"),
        ("quality · equal_error_spp", "64")]
    assert present.report_components(None) == ([], [])
    assert present.report_figures({"render": {}}) == []


def test_log_names_match_the_api():
    assert present.log_name("render", 3) == "render-0003"
    assert present.log_name("finalize", None) == "finalize"


def test_worker_answers_keep_the_stage_tasks_and_forget_workers_after_a_minute():
    reply = [
        {"name": "pathfarm.render", "args": ["abc123abc123", "/store/abc123abc123", 4, "gen1"]},
        {"name": "pathfarm.finalize", "args": ["abc123abc123", "/store/abc123abc123", None, "gen1"]},
        {"name": "celery.backend_cleanup", "args": []},
    ]
    assert tasks_from_reply(reply) == [{"stage": "render", "t": 4, "job": "abc123abc123"},
                                       {"stage": "finalize", "t": None, "job": "abc123abc123"}]
    now = 10_000.0
    remembered = {"old@a": {"seen": now - SEEN_WINDOW_S - 1, "tasks": []},
                  "quiet@b": {"seen": now - 20, "tasks": [{"stage": "flow", "t": 1, "job": "j"}]},
                  "busy@c": {"seen": now - 2, "tasks": []}}
    merged = merge(remembered, {"busy@c": reply[:1]}, now)
    assert set(merged) == {"quiet@b", "busy@c"}
    assert merged["quiet@b"] == remembered["quiet@b"]  # as it was when last seen
    assert merged["busy@c"] == {"seen": now, "tasks": [{"stage": "render", "t": 4, "job": "abc123abc123"}]}
