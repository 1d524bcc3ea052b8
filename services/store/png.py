"""8-bit sRGB previews of linear HDR images."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from services.store.atomic import atomic_path


def to_srgb8(linear_rgb: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear RGB -> 8-bit sRGB, clipped at 1 like Mitsuba's own PNG output, so a
    preview matches what users see from the renderer; +Inf is white (an overflowed
    sample, the brightest thing there), NaN and -Inf black."""
    x = np.nan_to_num(np.asarray(linear_rgb, dtype=np.float32) * exposure, nan=0.0, posinf=1.0, neginf=0.0)
    x = np.clip(x, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255.0).astype(np.uint8)


def write_png(path: Path, linear_rgb: np.ndarray, exposure: float = 1.0) -> None:
    """Write a tonemapped preview atomically (RGB in, PNG on disk)."""
    image = to_srgb8(linear_rgb, exposure)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    ok, data = cv2.imencode(".png", cv2.cvtColor(image[:, :, :3], cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError(f"could not encode {path} as PNG")
    with atomic_path(Path(path)) as tmp:
        tmp.write_bytes(data.tobytes())


def read_png(path: Path) -> np.ndarray:
    """8-bit RGB (H, W, 3)."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"{path} is not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
