"""The one EXR writer and reader every stage uses."""
from __future__ import annotations

import os
import stat

import numpy as np
import pytest

import OpenEXR

from services.settings import get_settings
from services.store.exr import channel_letters, read_exr, read_exr_attributes, write_exr


def test_round_trip_with_design_channel_names(tmp_path):
    rng = np.random.default_rng(0)
    layers = {
        "color": rng.random((3, 5, 3), dtype=np.float32),
        "diffuse_direct.irradiance.var": rng.random((3, 5, 3), dtype=np.float32),
        "reflection.motion": rng.random((3, 5, 2), dtype=np.float32),
        "normal": rng.random((3, 5, 3), dtype=np.float32),
        "depth": rng.random((3, 5, 1), dtype=np.float32),
        "visibility.var": rng.random((3, 5, 1), dtype=np.float32),
    }
    path = tmp_path / "frame.exr"
    assert write_exr(path, layers, {"components": "diffuse_direct,reflection"}) == 0
    back, attributes = read_exr(path)
    assert set(back) == set(layers)
    for name, layer in layers.items():
        np.testing.assert_array_equal(back[name], layer)
    assert attributes == {"components": "diffuse_direct,reflection", "nonfinite": "0"}
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_non_finite_values_are_replaced_and_counted(tmp_path):
    color = np.ones((2, 2, 3), np.float32)
    color[0, 0, 0], color[1, 1, 2] = np.nan, np.inf
    path = tmp_path / "frame.exr"
    assert write_exr(path, {"color": color}) == 2
    back, attributes = read_exr(path)
    assert np.isfinite(back["color"]).all() and back["color"][0, 0, 0] == 0
    # an overflowed sample stays the brightest thing there, clamped, not black
    assert back["color"][1, 1, 2] == np.finfo(np.float32).max
    assert attributes["nonfinite"] == "2"
    assert read_exr_attributes(path) == attributes  # the header alone
    # a variance that is not known is the largest, not 0 (which says "exact")
    variance = np.zeros((2, 2, 3), np.float32)
    variance[0, 1, 1], variance[1, 0, 0] = np.nan, np.inf
    write_exr(path, {"color": np.ones((2, 2, 3), np.float32), "color.var": variance})
    back, _ = read_exr(path)
    assert back["color.var"][0, 1, 1] == back["color.var"][1, 0, 0] == np.finfo(np.float32).max
    assert back["color.var"][0, 0, 0] == 0
    from services.store.png import to_srgb8

    assert to_srgb8(np.float32([[[np.inf, np.nan, -np.inf]]])).tolist() == [[[255, 0, 0]]]


def test_channel_letters_follow_the_layer_name():
    assert channel_letters("color", 3) == "RGB"
    assert channel_letters("transmission.motion_prev", 2) == "XY"
    assert channel_letters("position.var", 3) == "XYZ"
    assert channel_letters("depth.var", 1) == "Z"
    assert channel_letters("emission.motion_valid", 1) == "Y"
    with pytest.raises(ValueError, match="expected 3"):
        channel_letters("normal", 2)


def test_layers_of_different_sizes_are_refused(tmp_path):
    with pytest.raises(ValueError, match="differ in size"):
        write_exr(tmp_path / "x.exr", {"color": np.zeros((2, 2, 3)), "depth": np.zeros((3, 2, 1))})


@pytest.mark.parametrize("name,expected", [("zip", OpenEXR.ZIP_COMPRESSION), ("rle", OpenEXR.RLE_COMPRESSION),
                                           ("piz", OpenEXR.PIZ_COMPRESSION), ("none", OpenEXR.NO_COMPRESSION)])
def test_the_compression_setting_is_what_files_are_written_with(tmp_path, monkeypatch, name, expected):
    monkeypatch.setenv("PATHFARM_EXR_COMPRESSION", name)
    get_settings.cache_clear()
    try:
        color = np.random.default_rng(1).random((4, 6, 3), dtype=np.float32)
        write_exr(tmp_path / "frame.exr", {"color": color})
    finally:
        get_settings.cache_clear()
    with OpenEXR.File(str(tmp_path / "frame.exr")) as exr:
        assert exr.header()["compression"] == expected
    back, _ = read_exr(tmp_path / "frame.exr")
    np.testing.assert_array_equal(back["color"], color)  # lossless, whichever


def test_an_unknown_compression_is_named(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="'b44'"):
        write_exr(tmp_path / "frame.exr", {"color": np.zeros((2, 2, 3), np.float32)}, compression="b44")
    assert not (tmp_path / "frame.exr").exists()
    monkeypatch.setenv("PATHFARM_EXR_COMPRESSION", "b44")
    with pytest.raises(ValueError, match="exr_compression"):
        from services.settings import Settings
        Settings()


@pytest.mark.parametrize("setting,expected", [("0", None), ("3", 3)])
def test_openexr_works_with_the_threads_the_setting_gives(tmp_path, monkeypatch, setting, expected):
    from services.store import exr

    monkeypatch.setenv("PATHFARM_EXR_THREADS", setting)
    get_settings.cache_clear()
    exr._use_threads.cache_clear()
    try:
        color = np.random.default_rng(2).random((64, 48, 3), dtype=np.float32)
        write_exr(tmp_path / "frame.exr", {"color": color})
        assert OpenEXR.global_thread_count() == (expected or len(os.sched_getaffinity(0)))
        back, _ = read_exr(tmp_path / "frame.exr")
        np.testing.assert_array_equal(back["color"], color)
    finally:
        get_settings.cache_clear()
        exr._use_threads.cache_clear()
