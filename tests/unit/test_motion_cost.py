"""The cost of motion vectors against the render they accompany (issue 3's target:
path-space motion under 30% of a 16 spp frame), at a 16-spp-sized frame."""
from __future__ import annotations

import time

import drjit as dr
import pytest

from services.mitsuba_env import mitsuba
from services.render.motion import motion_cost
from services.scene.loader import load_scene

mi = mitsuba()


@pytest.mark.slow
def test_specular_motion_costs_under_a_third_of_a_16_spp_render():
    loaded = load_scene("builtin:cornell-glass", resolution=(320, 240))
    animation, t = loaded.default_animation, 5
    loaded.set_frame(animation, t)
    render_cpu = []
    for seed in range(4):  # the first compiles
        started = time.process_time()
        dr.eval(mi.render(loaded.scene, spp=16, seed=seed))
        dr.sync_thread()
        render_cpu.append(time.process_time() - started)
    render = min(render_cpu[1:])
    primary = motion_cost(loaded, animation, t, 24, ["diffuse_direct", "emission"], {})
    full = motion_cost(loaded, animation, t, 24, ["diffuse_direct", "emission"],
                       {"reflection": "R", "transmission": "T"})
    specular = full["cpu_s"] - primary["cpu_s"]
    print(f"path 16 spp {render:.3f} s CPU; motion: primary-hit {primary['cpu_s']:.3f} s, "
          f"with path-space {full['cpu_s']:.3f} s; specular / render = {specular / render:.2f}")
    assert primary["specular_s"] == 0 and full["specular_s"] > 0
    assert specular < 0.3 * render
    assert primary["cpu_s"] < 0.3 * render
