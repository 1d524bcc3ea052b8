"""Intel Open Image Denoise through `pyoidn`, the peer the harness compares against,
on the same noisy frames: colour alone, or with the albedo and normal features."""
from __future__ import annotations

import numpy as np


def oidn_denoise(color: np.ndarray, albedo: np.ndarray | None = None, normal: np.ndarray | None = None) -> np.ndarray:
    """OIDN's RT filter in HDR mode. Auxiliary images are passed as rendered (noisy
    at low spp) with `clean_aux` left False, which tells OIDN they may be noisy; it
    does not prefilter them (its documentation's best quality prefilters each with a
    filter of its own first, which this peer does not)."""
    import pyoidn

    color = np.ascontiguousarray(np.maximum(np.nan_to_num(color, nan=0.0, posinf=0.0, neginf=0.0), 0), np.float32)
    kwargs = {}
    if albedo is not None:
        kwargs["albedo"] = np.ascontiguousarray(np.clip(albedo, 0, 1), np.float32)
    if normal is not None:
        kwargs["normal"] = np.ascontiguousarray(np.clip(normal, -1, 1), np.float32)
    return pyoidn.denoise(color, hdr=True, **kwargs)
