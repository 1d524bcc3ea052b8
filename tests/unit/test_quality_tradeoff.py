"""The verdicts of `bench tradeoff` against issue 4's targets, on made-up results."""
from __future__ import annotations

import math

import pytest

from services.quality.tradeoff import SppResult, TradeoffConfig, _verdicts, add_equal_error, noisy_slope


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
    add_equal_error(results, reference_error=0.0)
    lines = _verdicts(results, reference_error=0.0)
    assert lines[0] == "- 16 spp: filtered relMSE 12.0x below the noisy input (target 8x: met)."
    assert lines[1].startswith("- equal-error ratio: at least 10x at spp [4, 16] of [4, 16, 64] "
                               "(target 10x: met there; best 20.0x at 4 spp); 4: 20.0x*, 16: 12.0x*, 64: 4.0x*")
    assert lines[3] == "- temporal error below both OIDN variants at spp [4, 64] of [4, 16, 64]."


def test_equal_error_against_the_noise_free_image():
    # The truth: noisy 1/spp, the filter worth 12x the samples at every spp; measured
    # against a reference whose own relMSE is 1/1024, every relMSE holds that as well.
    own = 1 / 1024
    results = [result(spp, 1 / spp + own, 1 / spp / 12 + own, 0.1, 0.2) for spp in (4, 16, 64)]
    results.append(result(256, 1 / 256 + own, own / 2, 0.1, 0.2))  # within the reference's noise
    add_equal_error(results, reference_error=own)
    assert [r.equal_error_spp["nlmeans"] / r.spp for r in results[:3]] == pytest.approx([12, 12, 12], rel=1e-6)
    assert math.isnan(results[3].equal_error_spp["nlmeans"])
    # as measured, the reference's noise makes the filter look worse the more spp
    measured = [r.measured_equal_error_spp["nlmeans"] / r.spp for r in results[:3]]
    assert measured[0] > measured[1] > measured[2] and measured[2] < 10
    lines = _verdicts(results, reference_error=own)
    assert "at least 10x at spp [4, 16, 64] of [4, 16, 64, 256]" in lines[1]
    assert "64: 12.0x*, 256: unresolved" in lines[1]
    assert "the reference's own relMSE, 0.00098 (from the difference of its even and odd passes)" in lines[2]
    assert "As measured, with it left in: 4: " in lines[2]


def test_a_target_missed_everywhere_says_so():
    results = [result(8, 1 / 8, 1 / 8 / 3, 0.5, 0.2), result(16, 1 / 16, 1 / 16 / 5, 0.5, 0.2)]
    add_equal_error(results, reference_error=1e-4)
    lines = _verdicts(results, reference_error=1e-4)
    assert "(target 8x: NOT met)" in lines[0]
    assert "at least 10x at spp none of [8, 16] (target 10x: NOT met;" in lines[1]
    assert lines[-1] == "- temporal error below both OIDN variants at spp none of [8, 16]."


def test_the_reference_has_two_halves_at_least():
    tiny = TradeoffConfig(spps=(1, 2, 4), reference_factor=16)
    assert (tiny.reference_spp, tiny.reference_pass_spp, tiny.reference_passes) == (64, 32, 2)
    default = TradeoffConfig()
    assert (default.reference_spp, default.reference_pass_spp, default.reference_passes) == (4096, 256, 16)
    odd = TradeoffConfig(spps=(1, 2), reference_factor=17)
    assert (odd.reference_pass_spp, odd.reference_passes) == (17, 2)
    with pytest.raises(ValueError, match="at two spp or more"):
        TradeoffConfig(spps=(1,))


def test_a_filtered_error_within_the_reference_noise_everywhere_is_named_so():
    """The noisy curve falls as 1/spp; the filter's error is the reference's own noise
    and no more, at every spp: that, and not the noisy curve, is why no ratio is read."""
    own = 1e-3
    results = [result(spp, 1 / spp + own, 0.9 * own, 0.1, 0.2) for spp in (4, 8, 16)]
    add_equal_error(results, reference_error=own)
    lines = _verdicts(results, reference_error=own)
    assert lines[1].startswith("- equal-error ratio: undefined, the filtered error is within the reference's own noise")


def test_a_black_frame_scores_without_dividing_by_zero():
    results = [result(spp, 0.0, 0.0, 0.0, 0.0) for spp in (1, 2, 4, 8, 16)]
    add_equal_error(results, reference_error=0.0)
    assert all(math.isnan(r.equal_error_spp["nlmeans"]) for r in results)
    lines = _verdicts(results, reference_error=0.0)
    assert lines[0] == "- 16 spp: filtered relMSE nanx below the noisy input (target 8x: NOT met)."
    assert "the noisy input's relMSE does not fall with spp here" in lines[1]


def test_one_unresolved_noisy_point_leaves_the_others_to_fit():
    results = [result(spp, 1 / spp, 1 / spp / 12, 0.1, 0.2) for spp in (4, 16, 64)]
    results[2].relmse["noisy"] = math.nan
    add_equal_error(results, reference_error=0.0)
    assert [r.equal_error_spp["nlmeans"] / r.spp for r in results[:2]] == pytest.approx([12, 12], rel=1e-6)


def test_a_largest_spp_over_the_limit_is_refused_before_anything_renders():
    with pytest.raises(ValueError, match="spp 131072 is over the limit of 65536"):
        TradeoffConfig(spps=tuple(2 ** k for k in range(18)))
    with pytest.raises(ValueError, match="at least 1 spp each"):
        TradeoffConfig(pass_spp=0)


def test_the_noisy_curve_s_slope_is_reported():
    """The equal-error spp assume plain path tracing's error falls as 1/spp; the
    verdict gives the slope the noisy input measured, which says whether it did."""
    results = [result(spp, 2 / spp ** 0.8, 1 / spp / 20, 0.1, 0.2) for spp in (4, 16, 64)]
    add_equal_error(results, reference_error=0.0)
    slope = noisy_slope(results)
    assert slope == pytest.approx(-0.8)
    assert _verdicts(results, reference_error=0.0, slope=slope)[1].endswith(
        "; the noisy input's relMSE falls as spp^-0.80 (a Monte Carlo mean's: spp^-1).")
    assert math.isnan(noisy_slope(results[:1]))
