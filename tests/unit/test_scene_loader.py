"""load_scene: the rewrite (box filter, resolution, integrator swap, settings read),
the in-place per-frame update (same scene, same kernels), and the built-in scenes."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.mitsuba_env import mitsuba
from services.scene.animation import AnimationSpec
from services.scene.builtin import builtin_names, builtin_scene
from services.scene.bundle import SceneError
from services.scene.loader import PATH_DEFAULTS, load_scene

DATA = Path(__file__).resolve().parents[1] / "data" / "scenes" / "cornell-xml"


def render(loaded, spp=4, seed=0) -> np.ndarray:
    mi = mitsuba()
    return np.array(mi.render(loaded.scene, spp=spp, seed=seed), dtype=np.float64)


def rfilter_name(loaded) -> str:
    return repr(loaded.sensor.film().rfilter()).split("[", 1)[0]


# --- the rewrite --------------------------------------------------------------------


def test_xml_scene_is_rewritten_box_filter_resolution_and_settings():
    loaded = load_scene(DATA / "scene.xml")
    assert rfilter_name(loaded) == "BoxFilter"  # the file says gaussian
    assert loaded.film_size == (64, 48)  # width from $res
    assert loaded.integrator_settings == {"max_depth": 6, "rr_depth": 3, "hide_emitters": False}
    assert loaded.name == "scene" and loaded.default_animation is None
    assert loaded.shape_ids == [shape.id() for shape in loaded.scene.shapes()]
    assert set(loaded.shape_ids) == {"floor", "ceiling", "back_wall", "left_wall", "right_wall", "light", "block", "glass_ball"}
    assert loaded.object_ids == set(loaded.shape_ids) | {"sensor"}
    assert repr(loaded.integrator).startswith("PathIntegrator")


def test_integrator_is_replaced_after_its_settings_are_read():
    loaded = load_scene(DATA / "scene.xml", resolution=(20, 10),
                        integrator={"type": "direct", "emitter_samples": 3, "bsdf_samples": 0})
    assert loaded.film_size == (20, 10)
    assert repr(loaded.integrator).startswith("DirectIntegrator")
    assert "emitter_samples = 3" in repr(loaded.integrator)
    assert loaded.integrator_settings["max_depth"] == 6  # the scene's own, for the job's integrator to honour
    with pytest.raises(SceneError, match="integrator parameter 'weights': cannot write a list"):
        load_scene(DATA / "scene.xml", integrator={"type": "path", "weights": [1, 2]})
    with pytest.raises(SceneError, match="plugin type 'nonesuch' is not registered"):
        load_scene(DATA / "scene.xml", integrator={"type": "nonesuch"})


def write_scene(folder: Path, integrator: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "scene.xml"
    path.write_text(f"""<scene version="3.0.0">
    {integrator}
    <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/><integer name="height" value="6"/>
        <rfilter type="tent"/></film><sampler type="stratified"><integer name="sample_count" value="2"/></sampler></sensor>
    <shape type="sphere" id="ball"/>
</scene>""")
    return path


def test_integrator_settings_defaults_and_wrappers(tmp_path):
    assert load_scene(write_scene(tmp_path / "none", "")).integrator_settings == PATH_DEFAULTS
    assert PATH_DEFAULTS == {"max_depth": -1, "rr_depth": 5, "hide_emitters": False}
    wrapped = ('<integrator type="aov"><string name="aovs" value="dd.y:depth"/>'
               '<integrator type="path"><integer name="max_depth" value="4"/><boolean name="hide_emitters" value="true"/>'
               '</integrator></integrator>')
    loaded = load_scene(write_scene(tmp_path / "aov", wrapped), integrator={"type": "path"})
    assert loaded.integrator_settings == {"max_depth": 4, "rr_depth": 5, "hide_emitters": True}
    assert rfilter_name(loaded) == "BoxFilter"
    # stratified would take 4 samples for 2, and its samples are not independent
    assert repr(loaded.sensor.sampler()).startswith("IndependentSampler")
    bad = '<integrator type="path"><integer name="max_depth" value="$depth"/></integrator><default name="depth" value="deep"/>'
    with pytest.raises(SceneError, match=r"scene.xml line 2: <integer name='max_depth' value='deep'> is not an integer"):
        load_scene(write_scene(tmp_path / "bad", bad))


def test_integrators_other_than_path_tracers_are_refused_and_old_names_read(tmp_path):
    """pathfarm renders every scene with its own path tracer: a scene's `direct` is no
    setting of it (it rendered full global illumination at depth 64)."""
    with pytest.raises(SceneError, match=r"scene.xml line 2: <integrator type='direct'> is not what pathfarm renders"
                                         r".*max_depth 2"):
        load_scene(write_scene(tmp_path / "direct", '<integrator type="direct"/>'))
    wrapped = '<integrator type="aov"><string name="aovs" value="dd.y:depth"/><integrator type="depth"/></integrator>'
    with pytest.raises(SceneError, match="'depth'"):
        load_scene(write_scene(tmp_path / "depth", wrapped))
    volpath = '<integrator type="volpath"><integer name="max_depth" value="3"/></integrator>'
    assert load_scene(write_scene(tmp_path / "volpath", volpath)).integrator_settings["max_depth"] == 3
    # Mitsuba 0.6's names, which Mitsuba itself upgrades on load
    old = '<integrator type="path"><integer name="maxDepth" value="2"/><boolean name="hideEmitters" value="true"/></integrator>'
    path = write_scene(tmp_path / "old", old)
    path.write_text(path.read_text().replace('version="3.0.0"', 'version="0.6.0"'))
    settings = load_scene(path).integrator_settings
    assert settings["max_depth"] == 2 and settings["hide_emitters"] is True


def test_a_participating_medium_is_refused_by_name(tmp_path):
    medium = '<medium type="homogeneous" id="smoke"><rgb name="albedo" value="0.8"/></medium>'
    with pytest.raises(SceneError, match=r"scene.xml line \d+: <medium> \(a participating medium\) is not supported"):
        load_scene(write_scene(tmp_path / "smoke", medium))


def test_bad_resolution_is_refused():
    with pytest.raises(SceneError, match="resolution must be two positive integers"):
        load_scene("builtin:diffuse-box", resolution=(0, 10))


# --- in-place per-frame update ---------------------------------------------------


def test_moving_an_object_in_place_matches_a_scene_built_there():
    """set_frame moves the block; the render equals that of a scene loaded with the
    block already at its frame-t place (same samples), and differs from frame 0."""
    mi = mitsuba()
    loaded = load_scene("builtin:diffuse-box", resolution=(32, 24))
    animation = loaded.default_animation
    scene_before = loaded.scene
    frame0 = render(loaded)
    loaded.set_frame(animation, 7)
    assert loaded.scene is scene_before and mi.traverse(loaded.scene) is not None
    moved = render(loaded)

    description, _ = builtin_scene("diffuse-box")
    loaded_to_world = np.array(description["block"]["to_world"].matrix, dtype=np.float64)
    description["block"]["to_world"] = mi.ScalarTransform4f(loaded.object_transform(animation, "block", 7) @ loaded_to_world)
    description["sensor"]["film"].update(width=32, height=24)
    reference = np.array(mi.render(mi.load_dict(description), spp=4, seed=0), dtype=np.float64)

    change = np.abs(moved - frame0).mean()
    mismatch = np.abs(moved - reference).mean()
    assert change > 0.01, "moving the block must change the image"
    assert mismatch < 0.02 * change, (mismatch, change)


def jit_kernel_hashes(history) -> list[str]:
    dr = __import__("drjit")
    return [entry["hash"] for entry in history if entry["type"] == dr.KernelType.JIT]


def test_frames_reuse_the_same_kernels():
    """After a warm-up frame, every further frame (update + render) launches exactly the
    kernels of the frame before: nothing per-frame is baked into the code as a literal,
    so Dr.Jit compiles nothing new. A baked value would change a hash (see the control)."""
    mi = mitsuba()
    import drjit as dr

    loaded = load_scene("builtin:cornell-glass", resolution=(16, 12))
    animation = loaded.default_animation
    history_was = dr.flag(dr.JitFlag.KernelHistory)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        hashes = []
        for t in (0, 1, 2.5, 3):
            dr.kernel_history()  # clears it
            loaded.set_frame(animation, t)
            dr.eval(mi.render(loaded.scene, spp=2, seed=0))
            hashes.append(jit_kernel_hashes(dr.kernel_history()))
        assert hashes[1] and hashes[1] == hashes[2] == hashes[3]

        # Control: a value written as a literal each frame does change the kernel.
        x = dr.arange(mi.Float, 8)
        control = []
        for value in (0.25, 0.5):
            dr.kernel_history()
            dr.eval(x * value)
            control.append(jit_kernel_hashes(dr.kernel_history()))
        assert control[0] != control[1]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, history_was)
    assert len(loaded.frame_update_seconds) == 4 and all(s >= 0 for s in loaded.frame_update_seconds)


def test_set_frame_restores_what_an_animation_no_longer_moves():
    loaded = load_scene("builtin:diffuse-box", resolution=(8, 6))
    start = np.array(loaded.params["block.vertex_positions"])
    loaded.set_frame(loaded.default_animation, 7)
    assert not np.array_equal(np.array(loaded.params["block.vertex_positions"]), start)
    loaded.set_frame(AnimationSpec(frames=8), 3)  # nothing animated: back as loaded
    np.testing.assert_array_equal(np.array(loaded.params["block.vertex_positions"]), start)


def test_fixed_shapes_cannot_be_animated_but_are_reported(tmp_path):
    loaded = load_scene(write_scene(tmp_path, ""))
    assert loaded.object_ids == {"ball", "sensor"}


# --- built-in scenes ----------------------------------------------------------------


@pytest.mark.parametrize("name", builtin_names())
def test_builtin_scene_loads_renders_and_animates(name):
    loaded = load_scene(f"builtin:{name}", resolution=(32, 24), integrator={"type": "path", "max_depth": 6})
    assert loaded.film_size == (32, 24) and rfilter_name(loaded) == "BoxFilter"
    assert loaded.integrator_settings == {"max_depth": 8, "rr_depth": 5, "hide_emitters": False}
    animation = loaded.default_animation
    assert animation is not None and animation.frames > 1 and animation.tracks
    loaded.check_animation(animation)
    images = []
    for t in (0, animation.frames - 1):
        loaded.set_frame(animation, t)
        images.append(render(loaded, spp=4, seed=1))
    for image in images:
        assert image.shape == (24, 32, 3)
        assert np.isfinite(image).all()
        assert image.mean() > 0.05 and (image.max(axis=2) > 0.01).mean() > 0.5
    assert np.abs(images[0] - images[1]).mean() > 0.01, "the last frame must differ from the first"


def test_builtins_exercise_every_default_component():
    """What the built-ins contain, read from the loaded scenes: between them a
    checkerboard-textured diffuse floor, plastic, a near-mirror conductor (alpha < 0.1),
    glass, a visible area light, a moving camera and moved and rotated objects."""
    seen_bsdfs, rotated, moved_objects, camera_moves = set(), set(), set(), False
    for name in ("cornell-glass", "studio"):
        loaded = load_scene(f"builtin:{name}", resolution=(8, 6))
        for shape in loaded.scene.shapes():
            text = repr(shape.bsdf())
            seen_bsdfs.add(text.split("[", 1)[0])
            if "Checkerboard" in text:
                seen_bsdfs.add("Checkerboard")
        for track in loaded.default_animation.tracks:
            if track.target == "sensor":
                camera_moves = True
            elif any(key.rotate for key in track.keys):
                rotated.add(track.target)
            else:
                moved_objects.add(track.target)
        params = loaded.params
        alphas = [params[k] for k in params.keys() if k.endswith(".alpha")]
        assert all(float(np.array(a).ravel()[0]) < 0.1 for a in alphas)
        # The light is in view: with max_depth 1 the path tracer returns only emission
        # seen directly, which must be bright somewhere in the frame.
        direct = load_scene(f"builtin:{name}", resolution=(64, 48), integrator={"type": "path", "max_depth": 1})
        emission = render(direct, spp=2)
        assert emission.max() > 5 and (emission.max(axis=2) > 1).mean() < 0.2
    assert {"SmoothDiffuse", "SmoothPlastic", "RoughConductor", "SmoothDielectric", "Checkerboard"} <= seen_bsdfs
    assert camera_moves and rotated and moved_objects
