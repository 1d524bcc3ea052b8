"""The CPU that numba compiles the flow and filter kernels for.

LLVM tunes Intel's AVX-512 CPUs (Skylake-SP to Sapphire Rapids) with
`prefer-256-bit`: loops are vectorised 8 floats wide, not 16, to spare the clock
drops of early AVX-512 parts. The filter's loops are long runs of float32 arithmetic
that gain from 16 lanes: on 2 cores of an AVX-512 Xeon the joint NL-means kernel of
one dense 1280x720 component took 0.71 s at 16 lanes against 0.88 s at 8, with the
same result, bit for bit (each pixel is its own lane; no sum runs across lanes).

So where the host has AVX-512 and the user has not chosen numba's target
(NUMBA_CPU_NAME, NUMBA_CPU_FEATURES), numba is given the host's own features less
`prefer-256-bit`. It must happen before numba reads its configuration, that is
before `import numba`, which is why the `services` package does it on import.
numba keys its on-disk cache by the features, so kernels compiled before this are
compiled once more, not reused wrongly.
"""
from __future__ import annotations

import os
import sys


def full_width_features(host_features: dict[str, bool]) -> str | None:
    """numba's feature string for a host with these LLVM features, preferring 512-bit
    vectors; None where the host has no AVX-512 (nothing to change)."""
    if not host_features.get("avx512f"):
        return None
    flags = [("+" if enabled else "-") + name for name, enabled in sorted(host_features.items())
             if name != "prefer-256-bit"]
    return ",".join([*flags, "-prefer-256-bit"])


def use_full_vector_width() -> None:
    if "NUMBA_CPU_NAME" in os.environ or "NUMBA_CPU_FEATURES" in os.environ:
        return  # the user's choice
    import llvmlite.binding as llvm

    try:
        host_features = dict(llvm.get_host_cpu_features())
    except RuntimeError:  # LLVM could not tell (some platforms): numba's own default stands
        return
    features = full_width_features(host_features)
    if features is None:
        return
    os.environ["NUMBA_CPU_FEATURES"] = features
    if "numba.core.config" in sys.modules:  # numba imported already: set its configuration too,
        sys.modules["numba.core.config"].CPU_FEATURES = features  # read when it first compiles
