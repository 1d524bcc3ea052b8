"""Multi-layer OpenEXR frames: `layer.channel` names readable by OpenImageIO, Nuke and
Blender (DESIGN.md, "Frame file").

In memory a frame is a dict of layer name -> float32 array (H, W, C). The channel
letters follow from the layer name, so every stage writes the same names.
"""
from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path

import numpy as np
import OpenEXR

from services.settings import get_settings
from services.store.atomic import atomic_path

_XYZ_LAYERS = {"normal", "position"}
_COMPRESSIONS = {"zip": OpenEXR.ZIP_COMPRESSION, "zips": OpenEXR.ZIPS_COMPRESSION, "piz": OpenEXR.PIZ_COMPRESSION,
                 "rle": OpenEXR.RLE_COMPRESSION, "none": OpenEXR.NO_COMPRESSION}


@lru_cache
def _use_threads() -> None:
    """OpenEXR compresses and decompresses a file's blocks of scanlines in parallel on
    its global thread pool, which is empty (the caller's thread only) until set. Set
    at the first read or write, so a process that only forks (the Celery worker's
    parent, whose children run the stages) never starts one: its threads would not
    survive into a forked child."""
    threads = get_settings().exr_threads or len(os.sched_getaffinity(0))
    OpenEXR.set_global_thread_count(threads)


def channel_letters(layer: str, channels: int) -> str:
    """The channel suffixes of a layer: RGB for colour, XY for motion, XYZ for
    normal/position, Z for depth, Y for single masks. `.var` keeps its base's letters."""
    base = layer[: -len(".var")] if layer.endswith(".var") else layer
    leaf = base.rsplit(".", 1)[-1]
    if leaf in ("motion", "motion_prev", "flow_fwd", "flow_bwd"):
        letters = "XY"
    elif leaf in _XYZ_LAYERS:
        letters = "XYZ"
    elif leaf == "depth":
        letters = "Z"
    elif channels == 1:
        letters = "Y"
    else:
        letters = "RGB"
    if len(letters) != channels:
        raise ValueError(f"layer {layer!r} has {channels} channels, expected {len(letters)} ({letters})")
    return letters


FLOAT32_MAX = np.float32(np.finfo(np.float32).max)  # a float32, so numba kernels take it as one


def is_variance_layer(name: str) -> bool:
    return name.endswith(".var")


def sanitize(array: np.ndarray, variance: bool = False, largest: float = FLOAT32_MAX) -> tuple[np.ndarray, int]:
    """NaN/Inf replaced, and how many there were; an EXR never holds them. In a value,
    NaN is 0 and ±Inf ±`largest`: an overflowed sample is the brightest thing there,
    clamped (DESIGN.md), where 0 would hide it as black. In a variance (`variance`),
    NaN and ±Inf are `largest`: nothing is known of that pixel, where 0 would say it
    is exact, and the filter would keep a firefly as it is."""
    bad = ~np.isfinite(array)
    count = int(bad.sum())
    if count:
        if variance:
            array = np.where(bad, np.float32(largest), array).astype(np.float32)
        else:
            array = np.nan_to_num(array, nan=0.0, posinf=largest, neginf=-largest).astype(np.float32)
    return array, count


def write_exr(path: Path, layers: dict[str, np.ndarray], attributes: dict[str, str] | None = None,
              compression: str | None = None) -> int:
    """Write `layers` atomically as FLOAT channels, compressed as `compression` says
    (default: the `exr_compression` setting); returns the count of non-finite values
    replaced (also stored in the header as `pathfarm.nonfinite`)."""
    _use_threads()
    compression = compression or get_settings().exr_compression
    if compression not in _COMPRESSIONS:
        raise ValueError(f"EXR compression {compression!r} is not one of {', '.join(_COMPRESSIONS)}")
    if not layers:
        raise ValueError("an EXR frame needs at least one layer")
    shapes = {a.shape[:2] for a in layers.values()}
    if len(shapes) != 1:
        raise ValueError(f"layers differ in size: {sorted(shapes)}")
    channels: dict[str, np.ndarray] = {}
    nonfinite = 0
    for name, array in layers.items():
        array = np.asarray(array, dtype=np.float32)
        if array.ndim == 2:
            array = array[:, :, None]
        array, bad = sanitize(array, variance=is_variance_layer(name))
        nonfinite += bad
        for i, letter in enumerate(channel_letters(name, array.shape[2])):
            channels[f"{name}.{letter}"] = np.ascontiguousarray(array[:, :, i])
    header = {
        "compression": _COMPRESSIONS[compression],
        "type": OpenEXR.scanlineimage,
        "pathfarm.nonfinite": str(nonfinite),
    }
    for key, value in (attributes or {}).items():
        header[key if key.startswith("pathfarm.") else f"pathfarm.{key}"] = str(value)
    with atomic_path(Path(path)) as tmp, OpenEXR.File(header, channels) as exr:
        exr.write(str(tmp))
    return nonfinite


def _pathfarm_attributes(header: dict) -> dict[str, str]:
    return {k[len("pathfarm."):]: str(v) for k, v in header.items() if k.startswith("pathfarm.")}


def read_exr_attributes(path: Path) -> dict[str, str]:
    """The pathfarm.* attributes of an EXR without their prefix, its pixels unread (a
    1280x720 render's are 250 MB and 0.65 s to decode)."""
    with OpenEXR.File(str(path), header_only=True) as exr:
        return _pathfarm_attributes(dict(exr.header()))


def read_exr(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Return (layers, pathfarm.* attributes without their prefix)."""
    _use_threads()
    layers, planes = {}, {}
    # Unseparated, the binding hands a layer's R, G and B channels over already
    # interleaved, (H, W, 3), which stacking planes in numpy took 0.2 s a render for;
    # the other letters (XY, XYZ, Z, Y) come as planes and are stacked here.
    with OpenEXR.File(str(path)) as exr:
        # The header first: OpenEXR 3.5's binding empties it once pixels are touched.
        header = dict(exr.header())
        for name, channel in exr.channels().items():
            pixels = np.asarray(channel.pixels, dtype=np.float32)
            if pixels.ndim == 3:
                channel_letters(name, pixels.shape[2])  # an RGB layer by its name too
                layers[name] = pixels
            else:
                layer, _, letter = name.rpartition(".")
                planes.setdefault(layer or name, {})[letter] = pixels
    for layer, by_letter in planes.items():
        letters = channel_letters(layer, len(by_letter))
        layers[layer] = np.stack([by_letter[c] for c in letters], axis=-1)
    return layers, _pathfarm_attributes(header)
