"""`pathfarm render` as a user runs it: a real process, real files, and bad input
answered with one clear line instead of a traceback."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from services.store.exr import read_exr

PATHFARM = str(Path(sys.executable).with_name("pathfarm"))
EXAMPLE = Path(__file__).parents[1] / "data" / "scenes" / "cornell-xml"
SMALL = ["--spp", "2", "--width", "32", "--height", "24"]


def pathfarm(*args, cwd=None):
    return subprocess.run([PATHFARM, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=600)


def assert_clean_error(result, *needles):
    assert result.returncode == 2, result.stdout + result.stderr
    assert "Traceback" not in result.stderr
    for needle in needles:
        assert needle in result.stderr, result.stderr


def test_render_builtin_frames(tmp_path):
    out = tmp_path / "job"
    result = pathfarm("render", "builtin:studio", "--frames", "0:3", *SMALL, "--out", out)
    assert result.returncode == 0, result.stderr
    for t in range(3):
        layers, attributes = read_exr(out / "render" / f"{t:04d}.exr")
        assert layers["color"].shape == (24, 32, 3)
        assert all(np.isfinite(layer).all() for layer in layers.values())
    assert not (out / "render" / "0003.exr").exists()


def test_render_user_xml_bundle(tmp_path):
    out = tmp_path / "job"
    result = pathfarm("render", EXAMPLE / "scene.xml", *SMALL, "--out", out)
    assert result.returncode == 0, result.stderr
    layers, _ = read_exr(out / "render" / "0000.exr")
    assert layers["color"].mean() > 0
    assert (out / "scene" / "scene.xml").exists()  # the job keeps its own copy of the bundle


def test_malformed_xml_names_file_and_line(tmp_path):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    (bundle / "broken.xml").write_text('<scene version="3.0.0">\n  <shape type="sphere">\n</scene>\n')
    assert_clean_error(pathfarm("render", bundle / "broken.xml", "--out", tmp_path / "job"), "broken.xml", "line")


def test_missing_asset_is_named(tmp_path):
    bundle = tmp_path / "bundle"
    shutil.copytree(EXAMPLE, bundle)
    meshes = sorted((bundle / "meshes").iterdir())
    meshes[0].unlink()
    assert_clean_error(pathfarm("render", bundle / "scene.xml", "--out", tmp_path / "job"), meshes[0].name)


def test_bad_animation_specs_are_named(tmp_path):
    cases = {
        "non-increasing": ({"frames": 4, "tracks": [{"target": "sensor", "keys": [
            {"frame": 2, "translate": [0, 0, 0]}, {"frame": 1, "translate": [1, 0, 0]}]}]}, "must increase"),
        "unknown-target": ({"frames": 4, "tracks": [{"target": "teapot", "keys": [
            {"frame": 0, "translate": [0, 0, 0]}]}]}, "teapot"),
        "not-finite": ('{"frames": 4, "tracks": [{"target": "glass_ball", "keys": [{"frame": 0, "translate": [NaN, 0, 0]}]}]}',
                       "finite"),
        "empty-track": ({"frames": 4, "tracks": [{"target": "glass_ball", "keys": []}]}, "keys"),
        "not-json": ("{frames: 4", "is not JSON"),
        "nested-too-deeply": ("[" * 100_000, "nested too deeply"),
    }
    for name, (spec, needle) in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(spec if isinstance(spec, str) else json.dumps(spec))
        result = pathfarm("render", "builtin:cornell-glass", "--animation", path, *SMALL, "--out", tmp_path / name)
        assert_clean_error(result, needle)
        assert not (tmp_path / name / "render").exists()


def test_unknown_scene_and_options(tmp_path):
    assert_clean_error(pathfarm("render", "builtin:teapot", "--out", tmp_path / "a"), "builtin:teapot")
    assert_clean_error(pathfarm("render", tmp_path / "nothing.xml", "--out", tmp_path / "b"), "nothing.xml")
    assert_clean_error(pathfarm("render", "builtin:studio", "--width", "32", "--out", tmp_path / "c"), "--height")
    assert_clean_error(pathfarm("render", "builtin:studio", "--frames", "5:2", "--out", tmp_path / "d"), "frames")
    (tmp_path / "a-file").write_text("")
    assert_clean_error(pathfarm("render", "builtin:studio", "--out", tmp_path / "a-file" / "job"), "a-file/job")
    assert_clean_error(pathfarm("bench", "render", "--scene", "builtin:teapot", "--out", tmp_path / "e"),
                       "unknown built-in scene 'teapot'")
