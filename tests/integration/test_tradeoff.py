"""The speed/accuracy harness end to end on a real (tiny) render of the builtin
animation with moving glass and metal: reference, every method, plots, tables."""
from __future__ import annotations

import json
import math

from services.quality.tradeoff import METHODS, TradeoffConfig, jobs_folder, run_tradeoff
from services.render.stage import frame_seed
from services.store.exr import read_exr
from services.store.layout import JobLayout
from services.store.png import read_png


def test_tradeoff_on_a_tiny_cornell_glass(tmp_path):
    config = TradeoffConfig(scene="builtin:cornell-glass", spps=(1, 2, 4), reference_factor=16, frames=3,
                            width=24, height=18)
    messages = []
    result = run_tradeoff(tmp_path, config, messages.append)
    data = json.loads(result.json_path.read_text())
    assert data["config"]["reference_spp"] == 64 >= 16 * max(config.spps)
    # Two reference passes (its halves), then each spp renders 3 frames and filters 3.
    assert len(messages) == 2 + 3 * 2 * 3
    assert 0 < data["reference_relmse"] < min(r["relmse"]["noisy"] for r in data["results"])
    results = data["results"]
    assert [r["spp"] for r in results] == [1, 2, 4]
    for r in results:
        for method in METHODS:
            assert math.isfinite(r["relmse"][method]) and r["relmse"][method] >= 0
            assert math.isfinite(r["temporal"][method])
        assert r["render_s"] > 0 and r["flow_s"] > 0 and r["filter_s"] > 0 and r["oidn_aux_s"] > 0
    # At 1-2 spp this scene is mostly caustic fireflies; judged by the pooled variance
    # (filter/variance.py) they are removed, not shared out, so the filter helps at
    # every spp, in space and in time.
    for r in results:
        assert r["relmse"]["nlmeans"] < r["relmse"]["noisy"], r["spp"]
        assert r["temporal"]["nlmeans"] < r["temporal"]["noisy"], r["spp"]
    assert results[0]["relmse"]["noisy"] > results[-1]["relmse"]["noisy"]
    # Each component's share of the colour's error, against the reference's components.
    for r in results:
        assert set(r["components"]) == {"diffuse_direct", "diffuse_indirect", "reflection", "transmission",
                                        "emission", "residual"}
        for shares in r["components"].values():
            assert set(shares) == {"noisy", "nlmeans"} and all(math.isfinite(v) and v >= 0 for v in shares.values())
        assert r["components"]["diffuse_indirect"]["nlmeans"] < r["components"]["diffuse_indirect"]["noisy"]
    by_component = result.markdown[result.markdown.index("Where the error is, by component"):]
    assert "| spp | diffuse_direct |" in by_component
    assert "| spp |" in result.markdown and "equal-error" in result.markdown
    for name in data["plots"]:
        image = read_png(tmp_path / name)
        assert image.shape[0] > 100 and image.shape[1] > 100
    # The job folders are real jobs: the filtered frames and previews exist.
    jobs = jobs_folder(tmp_path, config)
    assert (jobs / "spp-00004" / "filtered" / "0002.exr").exists()
    assert (jobs / "spp-00004" / "preview" / "0000.png").exists()
    # Run again in the same folder with a smaller max spp: its reference, 32 spp in two
    # passes of 16, is rendered beside the first's two passes of 32, not refused as
    # another spec of the same job; and another size gets folders of its own.
    smaller = TradeoffConfig(scene="builtin:cornell-glass", spps=(1, 2), reference_factor=16, frames=3,
                             width=24, height=18)
    rerun = json.loads(run_tradeoff(tmp_path, smaller).json_path.read_text())
    assert rerun["config"]["reference_spp"] == 32
    assert sorted(str(p.relative_to(jobs)) for p in jobs.glob("reference-*/reference-*")) == [
        "reference-16spp/reference-000", "reference-16spp/reference-001",
        "reference-32spp/reference-000", "reference-32spp/reference-001"]
    # each pass's seeds are those of its job id, as they were before the passes had folders by spp
    pass_attributes = read_exr(JobLayout(jobs / "reference-32spp" / "reference-001").render(2))[1]
    assert pass_attributes["seed"] == str(frame_seed("reference-001", 2))
    resized = TradeoffConfig(scene="builtin:cornell-glass", spps=(1, 2), reference_factor=16, frames=2,
                             width=16, height=12)
    run_tradeoff(tmp_path, resized)
    assert (jobs_folder(tmp_path, resized) / "spp-00002" / "filtered" / "0001.exr").exists()
