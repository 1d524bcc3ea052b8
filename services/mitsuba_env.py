"""Import Mitsuba the one way this project does it.

Dr.Jit 1.5 aborts inside Debian's LLVM 14/15 ("Cannot select ... fminimum"), so the
LLVM backend must be pointed at libLLVM 19 before the first `import mitsuba`. The
variant is cuda_ad_rgb where a GPU answers, else llvm_ad_rgb, unless settings say.
"""
from __future__ import annotations

import os
import shutil
from functools import lru_cache

from services.settings import get_settings


def _gpu_present() -> bool:
    return shutil.which("nvidia-smi") is not None or os.path.exists("/dev/nvidiactl")


@lru_cache
def mitsuba():
    """Return the `mitsuba` module with its variant set (idempotent)."""
    settings = get_settings()
    if "DRJIT_LIBLLVM_PATH" not in os.environ and settings.libllvm_path.exists():
        os.environ["DRJIT_LIBLLVM_PATH"] = str(settings.libllvm_path)
    import mitsuba as mi

    variant = settings.variant or ("cuda_ad_rgb" if _gpu_present() else "llvm_ad_rgb")
    try:
        mi.set_variant(variant)
    except Exception:
        if settings.variant:  # the user asked for it: say so rather than fall back
            raise
        mi.set_variant("llvm_ad_rgb")
    return mi
