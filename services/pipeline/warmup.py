"""Compiling the stages' numba kernels ahead of the first job.

numba compiles a kernel the first time it is called and keeps it in its cache
(`cache=True`, under NUMBA_CACHE_DIR where that is set). A worker with an empty
cache spends about a minute of its first filter stage compiling; the image build
runs this once (deploy/Dockerfile) so that no job pays for it.

numba tells a cached kernel stale by its own file's timestamp alone: a kernel that
inlines another module's function (the filter's warp, `window._warp_into`, inlines
the taps of `flow/warp.py`) kept that function's old code after an edit or a pull
that changed only the other module, while Python-level callers of it ran the new.
So the warm-up drops every cached kernel of the project when any of its sources
changed since the last warm-up (`clear_stale_kernels`).
"""
from __future__ import annotations

import hashlib
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from numba.core.registry import CPUDispatcher


@dataclass
class KernelCache:
    """What the warm-up found: kernels compiled now, and kernels read from the cache."""

    compiled: list[str]
    loaded: list[str]


def run_stages_on_tiny_job(root: Path) -> None:
    """Flow and filter (temporal, then spatial only) on a 16x16 synthetic job of three
    frames: every kernel they call is called once, with the types a real job uses."""
    from services.filter.stage import filter_frame, filter_inputs, read_filter_inputs
    from services.flow.stage import flow_pair
    from services.pipeline.spec import FilterSpec, JobSpec
    from services.quality.synthetic import SyntheticScene
    from services.store.exr import write_exr
    from services.store.layout import JobLayout

    layout = JobLayout(root)
    root.mkdir(parents=True, exist_ok=True)
    scene = SyntheticScene(16, 16)
    for t in range(3):
        write_exr(layout.render(t), *scene.noisy(t, 4))
    spec = JobSpec(frames="0:3", spp=4)
    for t in range(2):
        flow_pair(layout, t)
    filter_frame(layout, spec, 1)
    spatial = spec.model_copy(update={"filter": FilterSpec(temporal=False)})
    filter_inputs(read_filter_inputs(layout, spatial, 1), spatial)


def _project_kernels() -> dict[str, CPUDispatcher]:
    """Every numba kernel of the project's loaded modules, by its own module's name."""
    return {f"{value.py_func.__module__}.{value.py_func.__qualname__}": value
            for module_name, module in list(sys.modules.items()) if module_name.startswith("services.")
            for value in vars(module).values() if isinstance(value, CPUDispatcher)}


SERVICES = Path(__file__).resolve().parents[1]
SOURCES_STAMP = "pathfarm-sources.sha256"


def _sources_digest() -> str:
    digest = hashlib.sha256()
    for path in sorted(SERVICES.rglob("*.py")):
        digest.update(path.relative_to(SERVICES).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def clear_stale_kernels() -> int:
    """Remove numba's cached kernels of the project where its sources are not the
    ones they were compiled from (by a stamp the last call left beside them); returns
    how many cache files went. Before any kernel runs: numba reads its cache at a
    kernel's first call."""
    import services.filter.stage  # noqa: F401  every kernel's module, so that _project_kernels sees them
    import services.flow.stage  # noqa: F401

    folders = {Path(kernel._cache._cache_path) for kernel in _project_kernels().values()}
    stamp = min(folders, key=lambda folder: str(folder)) / SOURCES_STAMP if folders else None
    digest = _sources_digest()
    if stamp is None or (stamp.is_file() and stamp.read_text() == digest):
        return 0
    removed = 0
    for folder in folders:
        for cached in [*folder.glob("*.nbi"), *folder.glob("*.nbc")]:
            cached.unlink(missing_ok=True)
            removed += 1
    stamp.parent.mkdir(parents=True, exist_ok=True)
    stamp.write_text(digest)
    return removed


def compile_kernels() -> KernelCache:
    """Run the stages once on a tiny job in a temporary folder, after dropping cached
    kernels that other sources compiled; report which of the project's kernels were
    compiled and which came from numba's cache."""
    clear_stale_kernels()
    with tempfile.TemporaryDirectory(prefix="pathfarm-warm-up-") as folder:
        run_stages_on_tiny_job(Path(folder))
    compiled, loaded = [], []
    for name, kernel in sorted(_project_kernels().items()):
        if kernel.stats.cache_misses:
            compiled.append(name)
        elif kernel.stats.cache_hits:
            loaded.append(name)
    return KernelCache(compiled, loaded)
