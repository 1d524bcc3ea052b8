"""The warm-up reaches every kernel a job's flow and filter stages call."""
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
