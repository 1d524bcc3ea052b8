"""The warm-up reaches every kernel a job's flow and filter stages call, and drops
cached kernels that other sources compiled."""
from types import SimpleNamespace

from services.pipeline import warmup
from services.pipeline.warmup import compile_kernels

ENTRY_KERNELS = {
    "services.filter.kernel.joint_nlmeans_kernel", "services.filter.window._warp_into",
    "services.filter.variance._pool_rows", "services.filter.variance._pool_columns",
    "services.filter.nlmeans.pack_into", "services.flow.warp._warp", "services.flow.estimate._round_trip",
}


def test_warm_up_calls_every_stage_kernel_and_says_where_each_came_from():
    cache = compile_kernels()
    assert ENTRY_KERNELS <= set(cache.compiled) | set(cache.loaded)
    assert not set(cache.compiled) & set(cache.loaded)


def test_cached_kernels_go_when_any_source_changed(tmp_path, monkeypatch):
    """numba judges a cache by the kernel's own file only; a kernel inlining another
    module's function kept its old code. Here on a stand-in tree and cache folder, so
    that the project's own cache is left as it is."""
    sources, cache = tmp_path / "services", tmp_path / "cache"
    sources.mkdir()
    cache.mkdir()
    (sources / "warp.py").write_text("def taps(x): return x + 1\n")
    kernel = SimpleNamespace(_cache=SimpleNamespace(_cache_path=str(cache)))
    monkeypatch.setattr(warmup, "SERVICES", sources)
    monkeypatch.setattr(warmup, "_project_kernels", lambda: {"services.filter.window._warp_into": kernel})

    def cached_files():
        for name in ("window._warp_into-101.py311.nbi", "window._warp_into-101.py311.1.nbc"):
            (cache / name).write_bytes(b"compiled")

    cached_files()
    assert warmup.clear_stale_kernels() == 2  # no stamp yet: compiled from who knows what
    cached_files()
    assert warmup.clear_stale_kernels() == 0  # the same sources
    (sources / "warp.py").write_text("def taps(x): return x + 100\n")
    assert warmup.clear_stale_kernels() == 2
    assert not list(cache.glob("*.nb?")) and (cache / warmup.SOURCES_STAMP).is_file()
