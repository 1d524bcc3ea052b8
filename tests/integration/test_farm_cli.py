"""`pathfarm run`: the whole pipeline in-process (no Redis configured), resumable, and
with `--filter none`; bad options end with a message, not a traceback."""
from __future__ import annotations

import json
import os
import subprocess

import numpy as np
import pytest

from services.pipeline.graph import StageGraph
from services.pipeline.spec import JobSpec
from services.pipeline.state import load_record
from services.store.exr import read_exr
from services.store.layout import JobLayout

pytestmark = pytest.mark.integration

TINY = ["builtin:cornell-glass", "--frames", "0:3", "--spp", "2", "--width", "32", "--height", "24"]


def _run(pathfarm_cli, *args):
    env = {k: v for k, v in os.environ.items() if not k.startswith("PATHFARM_")}
    return subprocess.run([*pathfarm_cli, "run", *args], env=env, capture_output=True, text=True, timeout=600)


def test_run_in_process_then_resume(pathfarm_cli, tmp_path):
    out = tmp_path / "job"
    result = _run(pathfarm_cli, *TINY, "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    layout = JobLayout(out)
    spec = JobSpec.model_validate_json(layout.spec.read_bytes())
    graph = StageGraph.for_spec(spec)
    assert len(graph) == 3 + 2 + 3 + 1
    for t in range(3):
        layers, _ = read_exr(layout.filtered(t))
        assert np.isfinite(layers["color"]).all() and layers["color"].max() > 0
    report = json.loads(layout.report.read_text())
    assert report["frames"] == [0, 3] and "reflection" in report["components"]
    assert str(layout.report) in result.stdout
    finished = {str(key): load_record(layout, key).finished for key in graph.tasks}

    again = _run(pathfarm_cli, *TINY, "--out", str(out))
    assert again.returncode == 0, again.stdout + again.stderr
    assert {str(key): load_record(layout, key).finished for key in graph.tasks} == finished, "resumed work ran again"

    other = _run(pathfarm_cli, *TINY[:3], "--spp", "4", "--width", "32", "--height", "24", "--out", str(out))
    assert other.returncode == 2 and "another spec" in other.stderr
    other_scene = _run(pathfarm_cli, "builtin:studio", *TINY[1:], "--out", str(out))
    assert other_scene.returncode == 2 and "of scene builtin:cornell-glass, not builtin:studio" in other_scene.stderr


def test_run_without_a_filter_has_no_flow(pathfarm_cli, tmp_path):
    out = tmp_path / "plain"
    result = _run(pathfarm_cli, *TINY, "--filter", "none", "--out", str(out))
    assert result.returncode == 0, result.stdout + result.stderr
    layout = JobLayout(out)
    assert not layout.flow(0).parent.exists()
    noisy, _ = read_exr(layout.render(1))
    plain, _ = read_exr(layout.filtered(1))
    assert np.array_equal(noisy["color"], plain["color"])  # method none passes the render through


@pytest.mark.parametrize("args, words", [
    (["builtin:nope", "--out", "X"], "unknown built-in scene"),
    (["builtin:cornell-glass", "--frames", "4:2", "--out", "X"], "empty or reversed"),
    (["builtin:cornell-glass", "--filter", "median", "--out", "X"], "filter.method: Input should be 'nlmeans' or 'none'"),
])
def test_bad_options_end_with_a_message(pathfarm_cli, tmp_path, args, words):
    args = [str(tmp_path / "x") if a == "X" else a for a in args]
    result = _run(pathfarm_cli, *args)
    assert result.returncode == 2, result.stdout + result.stderr
    assert words in result.stderr and "Traceback" not in result.stderr


def test_an_unreachable_farm_is_an_error_line_and_no_job_folder(pathfarm_cli, tmp_path):
    out = tmp_path / "job"
    env = {**{k: v for k, v in os.environ.items() if not k.startswith("PATHFARM_")},
           "PATHFARM_REDIS_URL": "redis://127.0.0.1:1/0"}
    result = subprocess.run([*pathfarm_cli, "run", *TINY, "--out", str(out)], env=env, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and "does not answer" in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()
