"""finalize: what a job leaves for people to look at once every frame is filtered.

- `preview/contact.png`: the filtered previews in a grid, each labelled with its frame;
- `preview/animation.mp4`: the filtered previews as a video (only where ffmpeg exists);
- `report.json`: what the renderer modelled and why (read back from the render EXRs'
  attributes), wall time per stage, and every error a stage met on the way.

The report is written last, so its presence means the whole job is done.
"""
from __future__ import annotations

import json
import logging
import math
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np

from services.pipeline.graph import StageGraph
from services.pipeline.spec import JobSpec
from services.pipeline.state import errors, rebuild_records, stage_timings
from services.store.atomic import atomic_path, remove_leftover_temporaries, write_bytes_atomic
from services.store.exr import read_exr, read_exr_attributes
from services.store.layout import JobLayout

log = logging.getLogger(__name__)

LABEL_HEIGHT = 16


def _label(tile: np.ndarray, t: int) -> np.ndarray:
    """A band above the tile naming the frame; just the number where "frame N" would
    not fit (tiny renders)."""
    band = np.full((LABEL_HEIGHT, tile.shape[1], 3), 32, np.uint8)
    text = f"frame {t}"
    (width, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    if width + 6 > tile.shape[1]:
        text = str(t)
    cv2.putText(band, text, (3, LABEL_HEIGHT - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (230, 230, 230), 1, cv2.LINE_AA)
    return np.vstack([band, tile])


def contact_sheet(previews: list[tuple[int, Path]], out: Path) -> tuple[int, int]:
    """Tile the previews (frame number, png) in a near-square grid; returns (rows, cols)."""
    tiles = []
    for t, path in previews:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"preview {path} is not a readable PNG")
        tiles.append(_label(image, t))
    height = max(tile.shape[0] for tile in tiles)
    width = max(tile.shape[1] for tile in tiles)
    cols = math.ceil(math.sqrt(len(tiles)))
    rows = math.ceil(len(tiles) / cols)
    sheet = np.zeros((rows * height, cols * width, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * height : r * height + tile.shape[0], c * width : c * width + tile.shape[1]] = tile
    ok, encoded = cv2.imencode(".png", sheet)
    if not ok:
        raise RuntimeError("OpenCV could not encode the contact sheet")
    write_bytes_atomic(out, encoded.tobytes())
    return rows, cols


NO_FFMPEG = "the worker that finished the job has no ffmpeg"


def animation_video(layout: JobLayout, frames: range, fps: float) -> str | None:
    """Encode the filtered previews as H.264; None once written, else why there is
    none (no ffmpeg, or what ffmpeg said when it failed). The video is optional
    (DESIGN.md): a build without libx264 must not fail a job whose frames are done."""
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        return NO_FFMPEG
    pattern = str(layout.preview(frames.start).parent / "%04d.png")
    command = [ffmpeg, "-loglevel", "error", "-y", "-framerate", f"{fps:g}", "-start_number", str(frames.start),
               "-i", pattern, "-frames:v", str(len(frames)),
               # yuv420p (what players expect) needs even sides
               "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", "-c:v", "libx264", "-pix_fmt", "yuv420p", "-f", "mp4"]
    try:
        with atomic_path(layout.animation_mp4) as tmp:
            subprocess.run([*command, str(tmp)], check=True, capture_output=True, timeout=600)
    except subprocess.CalledProcessError as error:
        layout.animation_mp4.unlink(missing_ok=True)  # an earlier run's, of frames since redone
        said = (error.stderr or b"").decode(errors="replace").strip().splitlines()
        log.warning("ffmpeg failed (status %d): %s", error.returncode, "; ".join(said[-3:]))
        return f"ffmpeg failed (status {error.returncode})" + (f": {said[-1][:200]}" if said else "")
    except subprocess.TimeoutExpired:
        layout.animation_mp4.unlink(missing_ok=True)
        return "ffmpeg took longer than 600 s"
    return None


def modelled_components(layout: JobLayout, frames: range) -> dict:
    """What the renderer wrote into the first frame's EXR header (components modelled
    and why), plus per-frame counts of non-finite values it had to replace."""
    layers, attributes = read_exr(layout.render(frames.start))
    decoded = {}
    for name, value in attributes.items():
        try:
            decoded[name] = json.loads(value)
        except ValueError:
            decoded[name] = value
    nonfinite = {t: int(read_exr_attributes(layout.render(t)).get("nonfinite", "0")) for t in frames}
    return {"attributes": decoded, "layers": sorted(layers), "nonfinite_per_frame": nonfinite}


def finalize(layout: JobLayout, spec: JobSpec) -> dict:
    # Every stage is done: a temporary still there is a killed attempt's (a lost
    # worker, a cancel before a retry), which nothing else would ever remove.
    removed = remove_leftover_temporaries(layout.written_folders)
    if removed:
        log.info("removed %d temporaries of stages killed mid-write", removed)
    graph = StageGraph.for_spec(spec)
    frames = spec.frame_range
    previews = [(t, layout.preview(t)) for t in frames]
    rows, cols = contact_sheet(previews, layout.contact_sheet)
    fps = spec.animation.fps if spec.animation else 24.0
    no_video = animation_video(layout, frames, fps)
    # The stages this one reports on: a redelivered finalize would otherwise find its
    # own first run's record and write other bytes.
    records = {key: record for key, record in rebuild_records(layout, graph).items() if key.stage != "finalize"}
    meta = json.loads(layout.meta.read_text()) if layout.meta.exists() else {}
    finished = [r.finished for r in records.values() if r.finished is not None]
    started = [r.started for r in records.values() if r.started is not None]
    render = modelled_components(layout, frames)
    analysis = render["attributes"].get("analysis", {})
    analysis = analysis if isinstance(analysis, dict) else {}
    report = {
        "job": meta.get("id"),
        "spec": spec.model_dump(mode="json"),
        "frames": [frames.start, frames.stop],
        # what the scene required, per component: its light-path expression and why
        "components": {name: {"expression": analysis.get("expressions", {}).get(name),
                              "why": analysis.get("reasons", {}).get(name)}
                       for name in analysis.get("components", [])},
        "dropped": analysis.get("dropped", {}),
        "render": render,
        "timings": stage_timings(records),
        "wall_s": (max(finished) - min(started)) if finished and started else None,
        "errors": errors(records),
        "outputs": {
            "contact_sheet": str(layout.contact_sheet.relative_to(layout.root)),
            "contact_grid": [rows, cols],
            "animation": None if no_video else str(layout.animation_mp4.relative_to(layout.root)),
            "no_animation": no_video,
            "frames": {t: {"render": str(layout.render(t).relative_to(layout.root)),
                           "filtered": str(layout.filtered(t).relative_to(layout.root)),
                           "preview": str(layout.preview(t).relative_to(layout.root))} for t in frames},
        },
    }
    write_bytes_atomic(layout.report, json.dumps(report, indent=2).encode())
    return report
