"""`bench flow` and `bench filter` on small sizes: they run, write their files, and
their numbers mean what the tables say."""
from __future__ import annotations

import json

from typer.testing import CliRunner

from pathfarm.cli import app
from services.quality.bench import filter_verdict, run_filter_benchmark, run_flow_benchmark
from services.quality.tables import cpu_description, write_benchmark


def test_flow_benchmark_writes_times_and_endpoint_errors(tmp_path):
    result = run_flow_benchmark(tmp_path, size=96, repeats=2)
    data = json.loads(result.json_path.read_text())
    assert result.markdown_path.exists() and "ms_per_pair" in result.markdown
    first = data["rows"][0]
    assert first["ms_per_pair"] > 0 and first["cpu_ms"] > 0
    assert first["epe_fwd_px"] < 0.1 and first["epe_bwd_px"] < 0.1
    assert data["met"]["epe"] is True
    assert len(data["rows"]) == 4


def test_flow_benchmark_on_a_scene_measures_how_well_each_component_is_followed(tmp_path):
    result = run_flow_benchmark(tmp_path, size=48, repeats=1, scene="builtin:cornell-glass", scene_size=(48, 32),
                                scene_spp=4)
    data = json.loads(result.json_path.read_text())
    scene_rows = {row["pair"].split(": ")[1]: row for row in data["rows"][4:]}
    assert scene_rows["flow stage, frames 0-1"]["ms_per_pair"] > 0
    assert {"diffuse_direct", "diffuse_indirect", "residual"} <= set(scene_rows)
    for row in (scene_rows[c] for c in ("diffuse_direct", "diffuse_indirect", "residual")):
        assert 0 < row["valid_fraction"] <= 1 and row["warp_error"] >= 0 and row["still_error"] >= 0
    assert "warp_error" in result.markdown and data["scene"]["size"] == [48, 32]


def test_filter_benchmark_compares_against_oidn(tmp_path):
    result = run_filter_benchmark(tmp_path, width=48, height=32, spp=8, repeats=1)
    data = json.loads(result.json_path.read_text())
    rows = {row["method"]: row for row in data["rows"]}
    noisy = rows["noisy input"]["relmse"]
    assert rows["NL-means, 3 frames (filter compute only)"]["relmse"] < noisy / 4
    assert rows["NL-means, spatial only (r=10)"]["relmse"] < noisy
    assert rows["OIDN (colour + albedo + normal)"]["seconds"] > 0
    assert data["components"] == ["diffuse_direct", "diffuse_indirect", "reflection", "transmission",
                                  "emission", "residual"]
    assert set(data["breakdown"]) >= {"read_s", "prefilter_s", "residual_s"}


def test_filter_verdict_judges_the_seconds_and_the_multiple_of_oidns_time():
    assert filter_verdict(3.0, 0.5) == ({"seconds": True, "oidn_ratio": False},
                                        "3.00 s (under 5 s: met), 6.0x OIDN's 0.50 s (under 5x: NOT met)")
    assert filter_verdict(6.0, 1.5)[0] == {"seconds": False, "oidn_ratio": True}
    assert filter_verdict(1.0, 0.0)[0]["oidn_ratio"] is False


def test_bench_commands_are_registered(tmp_path):
    runner = CliRunner()
    for command in ("flow", "filter", "tradeoff"):
        outcome = runner.invoke(app, ["bench", command, "--help"])
        assert outcome.exit_code == 0, outcome.output
    outcome = runner.invoke(app, ["bench", "flow", "--size", "64", "--repeats", "1", "--out", str(tmp_path)])
    assert outcome.exit_code == 0, outcome.output
    assert (tmp_path / "bench-flow.json").exists() and (tmp_path / "bench-flow.md").exists()
    outcome = runner.invoke(app, ["bench", "tradeoff", "--reference-factor", "4", "--out", str(tmp_path)])
    assert outcome.exit_code == 2 and "--reference-factor" in outcome.output, outcome.output
    # bad options are named, not tracebacks, and write nothing
    for size in ("32", "16", "0"):
        outcome = runner.invoke(app, ["bench", "flow", "--size", size, "--repeats", "1", "--out", str(tmp_path / "small")])
        assert outcome.exit_code == 2 and "use a size of at least 33" in outcome.output, outcome.output
    assert not (tmp_path / "small" / "bench-flow.json").exists()
    (tmp_path / "a-file").write_text("x")
    for command in (["flow", "--size", "64", "--repeats", "1"], ["filter", "--width", "8", "--height", "6"],
                    ["tradeoff", "--max-spp", "2", "--width", "8", "--height", "6"]):
        outcome = runner.invoke(app, ["bench", *command, "--out", str(tmp_path / "a-file")])
        assert outcome.exit_code == 2 and "cannot be a folder" in outcome.output, (command, outcome.output)
    outcome = runner.invoke(app, ["bench", "tradeoff", "--max-spp", "1", "--out", str(tmp_path)])
    assert outcome.exit_code == 2 and "--max-spp" in outcome.output


def test_benchmark_json_holds_no_nan(tmp_path):
    """An equal-error spp out of reach is null: JSON has no NaN, and strict readers refuse it."""
    written = write_benchmark(tmp_path, "nan", {"spp": float("nan"), "rows": [{"x": float("inf")}, {"x": 1.5}]},
                              [{"x": float("nan")}], "t")
    text = written.json_path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text)
    assert data["spp"] is None and data["rows"] == [{"x": None}, {"x": 1.5}]


def test_benchmark_files_name_the_machine_and_libraries(tmp_path):
    written = write_benchmark(tmp_path, "machine", {}, [{"x": 1}], "t")
    machine = json.loads(written.json_path.read_text())["machine"]
    assert machine["cores"] >= 1 and machine["cpu"]["llvm_cpu"]
    assert machine["libraries"]["numba"] and machine["libraries"]["opencv-contrib-python-headless"]
    assert f"numba {machine['libraries']['numba']}" in written.markdown


def test_cpu_description_reads_the_first_processor():
    cpuinfo = ("processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 23\nmodel\t\t: 1\n"
               "model name\t: AMD EPYC\nflags\t\t: fpu sse2 avx avx2 fma\n\n"
               "processor\t: 1\ncpu family\t: 99\nflags\t\t: avx512f\n")
    assert cpu_description(cpuinfo, "znver1") == {"model_name": "AMD EPYC", "family": "23", "model": "1",
                                                 "llvm_cpu": "znver1", "vector": "AVX2"}
    assert cpu_description("flags : avx512f avx2\n", "x")["vector"] == "AVX-512"


def test_filter_benchmark_on_a_rendered_scene(tmp_path):
    result = run_filter_benchmark(tmp_path, width=40, height=30, spp=2, repeats=1,
                                  rendered_scene="builtin:cornell-glass")
    data = json.loads(result.json_path.read_text())
    scene_rows = [row for row in data["rows"] if row["method"].startswith("builtin:cornell-glass")]
    assert len(scene_rows) == 2 and all(row["seconds"] > 0 and row["relmse"] is None for row in scene_rows)
    assert "transmission" in data["scene"]["components"] and data["scene"]["breakdown"]["flow_per_pair_s"] > 0
    assert "| — |" in result.markdown
    assert set(data["met"]) == set(data["scene"]["met"]) == {"seconds", "oidn_ratio"}
    # another spp of the scene into the same --out renders a job of its own
    again = run_filter_benchmark(tmp_path, width=40, height=30, spp=1, repeats=1,
                                 rendered_scene="builtin:cornell-glass")
    assert "builtin:cornell-glass (40x30, 1 spp)" in again.markdown
    outcome = CliRunner().invoke(app, ["bench", "filter", "--width", "40", "--height", "30", "--scene",
                                       "builtin:nope", "--out", str(tmp_path / "bad")])
    assert outcome.exit_code == 2 and "unknown built-in scene 'builtin:nope'" in outcome.output
    assert not (tmp_path / "bad" / "bench-filter.json").exists()
