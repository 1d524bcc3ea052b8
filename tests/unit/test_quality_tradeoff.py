"""The verdicts of `bench tradeoff` against issue 4's targets, on made-up results."""
from __future__ import annotations

from services.quality.tradeoff import SppResult, _verdicts, add_equal_error


def result(spp: int, noisy: float, filtered: float, flicker: float, oidn_flicker: float) -> SppResult:
    r = SppResult(spp)
    r.relmse = {"noisy": noisy, "nlmeans": filtered, "nlmeans_spatial": filtered, "oidn": filtered,
                "oidn_aux": filtered}
    r.temporal = {"noisy": 1.0, "nlmeans": flicker, "nlmeans_spatial": flicker, "oidn": oidn_flicker,
                  "oidn_aux": oidn_flicker}
    return r


def test_verdicts_name_the_spp_where_each_target_holds():
    # A noisy curve of exactly 1/spp; the filter is worth 20x, 12x, 4x the samples.
    results = [result(4, 0.25, 0.25 / 20, 0.1, 0.2), result(16, 1 / 16, 1 / 16 / 12, 0.3, 0.2),
               result(64, 1 / 64, 1 / 64 / 4, 0.05, 0.1)]
    add_equal_error(results)
    lines = _verdicts(results, reference_floor=1 / 64 / 4 / 2)
    assert lines[0] == "- 16 spp: filtered relMSE 12.0x below the noisy input (target 8x: met)."
    assert lines[1].startswith("- equal-error ratio: at least 10x at spp [4, 16] of [4, 16, 64] "
                               "(target 10x: met there; best 20.0x at 4 spp); 4: 20.0x*, 16: 12.0x*, 64: 4.0x*")
    assert "about 0.002, is 50% of the filtered relMSE at 64 spp and 12% of the noisy one's" in lines[2]
    assert lines[3] == "- temporal error below both OIDN variants at spp [4, 64] of [4, 16, 64]."


def test_a_target_missed_everywhere_says_so():
    results = [result(8, 1 / 8, 1 / 8 / 3, 0.5, 0.2), result(16, 1 / 16, 1 / 16 / 5, 0.5, 0.2)]
    add_equal_error(results)
    lines = _verdicts(results, reference_floor=1e-4)
    assert "(target 8x: NOT met)" in lines[0]
    assert "at least 10x at spp none of [8, 16] (target 10x: NOT met;" in lines[1]
    assert lines[-1] == "- temporal error below both OIDN variants at spp none of [8, 16]."
