"""render(t): the frame file a job writes, read back the way users and later stages
read it (the OpenEXR package, and OpenImageIO's oiiotool)."""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess

import numpy as np
import pytest

from services.pipeline.jobs import create_job
from services.pipeline.spec import JobSpec
from services.render.stage import ALBEDO_FLOOR, PRIMARY_PASS_SPP, render_frame, variance_of_mean
from services.store.exr import read_exr
from services.store.png import read_png

TINY = (40, 30)


def make_job(tmp_path, scene: str, name: str = "job", **spec_fields):
    spec = JobSpec(scene=scene, resolution=TINY, **spec_fields)
    return create_job(spec, scene, root=tmp_path / name)


@pytest.fixture(scope="module")
def glass_frame(tmp_path_factory):
    job = make_job(tmp_path_factory.mktemp("glass"), "builtin:cornell-glass", spp=8, frames="0:2")
    path = render_frame(job.layout, job.spec, 1)
    layers, attributes = read_exr(path)
    return path, layers, attributes


def test_frame_holds_designs_layers(glass_frame):
    _, layers, attributes = glass_frame
    components = attributes["components"].split(",")
    assert components == ["diffuse_direct", "diffuse_indirect", "reflection", "transmission", "emission", "residual"]
    for c in components:
        assert layers[c].shape == (TINY[1], TINY[0], 3)
        assert (layers[c + ".var"] >= 0).all()
    for c in ("diffuse_direct", "diffuse_indirect"):
        for suffix in (".albedo", ".irradiance", ".irradiance.var"):
            assert c + suffix in layers
    for feature, channels in (("albedo", 3), ("normal", 3), ("position", 3), ("depth", 1), ("visibility", 1)):
        assert layers[feature].shape[2] == channels
        assert feature + ".var" in layers
    assert attributes["spp"] == "8" and attributes["frame"] == "1"
    assert attributes["diffuse_components"] == "diffuse_direct,diffuse_indirect"
    assert attributes["emission_components"] == "emission"  # the lamp seen directly (EL)
    analysis = json.loads(attributes["analysis"])
    assert set(analysis["reasons"]) == set(components)


def test_below_16_spp_the_frame_holds_the_primary_albedo_of_16(glass_frame, tmp_path):
    """At 8 spp the frame holds the primary albedo of a 16-spp pass: floored and capped
    as the render's own, and the same where the render's is the same over 3x3 (inside
    a surface of one colour); at 16 spp the render's own is enough and none is written."""
    _, layers, _ = glass_frame
    primary, own = layers["primary_albedo"], layers["diffuse_direct.albedo"]
    assert primary.shape == own.shape and primary.max() <= 1.0
    assert np.all((primary == 0) | (primary >= ALBEDO_FLOOR))
    flat = np.ones(own.shape[:2], bool)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            flat &= np.all(np.roll(own, (dy, dx), (0, 1)) == own, axis=-1)
    flat[[0, -1]], flat[:, [0, -1]] = False, False
    assert flat.sum() > 100
    np.testing.assert_allclose(primary[flat], own[flat], atol=0.02)
    job = make_job(tmp_path, "builtin:cornell-glass", spp=PRIMARY_PASS_SPP, frames="0:1")
    assert "primary_albedo" not in read_exr(render_frame(job.layout, job.spec, 0))[0]


def lamp_scene(tmp_path, leaf: str = "") -> str:
    """A lamp seen directly over a diffuse floor; `leaf`, a surface in front of it."""
    xml = f"""<scene version="3.0.0">
  <sensor type="perspective"><float name="fov" value="40"/>
    <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
    <film type="hdrfilm"><integer name="width" value="32"/><integer name="height" value="24"/></film></sensor>
  <shape type="rectangle"><transform name="to_world"><scale value="0.4"/><translate z="-0.5"/></transform>
    <emitter type="area"><rgb name="radiance" value="8"/></emitter></shape>
  <shape type="rectangle"><transform name="to_world"><scale value="3"/><translate z="-1"/></transform>
    <bsdf type="diffuse"/></shape>
  {leaf}
</scene>"""
    path = tmp_path / "lamp.xml"
    path.write_text(xml)
    return str(path)


def test_the_frame_holds_the_lamp_seen_directly_from_16_rays_a_pixel_or_the_renders_spp(tmp_path):
    """`primary_emission` is the lamp as the `emission` component sees it, from the
    primary pass of 16 rays a pixel, or of the render's spp from 16 on; not where a
    surface may be seen through (a mask, half opaque, in front of the lamp), which the
    pass, stopping at the first surface, cannot."""
    job = make_job(tmp_path, lamp_scene(tmp_path), spp=2, frames="0:1")
    layers, attributes = read_exr(render_frame(job.layout, job.spec, 0))
    assert attributes["emission_components"] == "emission" and attributes["primary_pass_spp"] == "16"
    emission, from_pass = layers["emission"], layers["primary_emission"]
    assert from_pass.max() == np.float32(8)
    lit = emission.min(axis=-1) == 8  # both of the pixel's samples saw the lamp
    inside = lit & np.roll(lit, 1, 0) & np.roll(lit, -1, 0) & np.roll(lit, 1, 1) & np.roll(lit, -1, 1)
    assert inside.sum() > 20 and np.all(from_pass[inside] == 8)
    assert abs(from_pass.sum() - emission.sum()) < 0.1 * emission.sum()
    many = make_job(tmp_path, lamp_scene(tmp_path), name="many-job", spp=32, frames="0:1")
    layers, attributes = read_exr(render_frame(many.layout, many.spec, 0))
    assert attributes["primary_pass_spp"] == "32" and "primary_albedo" not in layers
    assert abs(layers["primary_emission"].sum() - layers["emission"].sum()) < 0.05 * layers["emission"].sum()
    leaf = """<shape type="rectangle"><transform name="to_world"><scale value="2"/></transform>
    <bsdf type="mask"><float name="opacity" value="0.5"/><bsdf type="diffuse"/></bsdf></shape>"""
    (tmp_path / "masked").mkdir()
    masked = make_job(tmp_path, lamp_scene(tmp_path / "masked", leaf), name="masked-job", spp=2, frames="0:1")
    layers, _ = read_exr(render_frame(masked.layout, masked.spec, 0))
    assert layers["emission"].max() > 0 and "primary_emission" not in layers


def test_the_noisy_preview_is_there_once_the_frame_is_rendered(glass_frame):
    path, layers, _ = glass_frame
    preview = read_png(path.parent.parent / "preview" / "0001-noisy.png")
    assert preview.shape == (TINY[1], TINY[0], 3) and preview.max() > 0


def test_components_sum_to_color_and_albedo_times_irradiance_is_the_component(glass_frame):
    _, layers, attributes = glass_frame
    components = attributes["components"].split(",")
    np.testing.assert_allclose(sum(layers[c] for c in components), layers["color"], rtol=1e-5, atol=1e-6)
    for c in attributes["diffuse_components"].split(","):
        product = layers[c + ".albedo"] * layers[c + ".irradiance"]
        np.testing.assert_allclose(product, layers[c], rtol=1e-6, atol=1e-7)
        assert np.isfinite(layers[c + ".irradiance"]).all()
        # The filter multiplies its irradiance back by this albedo: above 1 (a glossy
        # lobe's reflectance at normal incidence, the metal ball's) it would amplify
        # whatever light the filter lent a pixel.
        assert (layers[c + ".albedo"] >= 0).all() and (layers[c + ".albedo"] <= 1).all()


@pytest.mark.parametrize("layer", ["diffuse_direct.albedo", "primary_albedo"])
def test_the_albedo_is_0_where_no_primary_hit_is_diffuse(glass_frame, layer):
    """Where every path of a pixel began on a ball (smooth glass, a metal whose glossy
    lobe is classed R), no diffuse component has light: the albedo the filter
    multiplies their irradiance back by is 0 there, so no light it lends them shows.
    Mitsuba's own diffuse reflectance is 0 on glass but the lobe's value on the metal,
    and a floor of 1 had held both at 1."""
    _, layers, _ = glass_frame
    no_diffuse = np.all((layers["diffuse_direct"] == 0) & (layers["diffuse_indirect"] == 0), axis=-1)
    specular = np.any(layers["reflection"] + layers["transmission"] > 0, axis=-1)
    on_balls = no_diffuse & specular
    assert on_balls.mean() > 0.05
    # but for a ball's edge where a path began on the wall beside it and found no
    # light (the render's), or where the pass's rays found the wall
    assert np.mean(np.all(layers[layer][on_balls] == 0, axis=-1)) > 0.9
    assert np.all(layers["diffuse_direct"][layers["diffuse_direct.albedo"] == 0] == 0)


def test_same_job_and_frame_give_the_same_bytes(tmp_path):
    digests = set()
    for folder in ("a", "b"):
        job = make_job(tmp_path / folder, "builtin:cornell-glass", name="same-job", spp=4, frames="0:2")
        digests.add(hashlib.sha256(render_frame(job.layout, job.spec, 1).read_bytes()).hexdigest())
    assert len(digests) == 1
    other = make_job(tmp_path, "builtin:cornell-glass", name="other-job", spp=4, frames="0:2")
    assert hashlib.sha256(render_frame(other.layout, other.spec, 1).read_bytes()).hexdigest() not in digests


def test_diffuse_scene_writes_no_specular_layers(tmp_path):
    job = make_job(tmp_path, "builtin:diffuse-box", spp=2, frames="0:1")
    layers, attributes = read_exr(render_frame(job.layout, job.spec, 0))
    assert "reflection" not in layers and "transmission" not in layers
    assert "residual" not in layers  # no path of this scene can end there
    analysis = json.loads(attributes["analysis"])
    assert "transmission" in analysis["dropped"] and "transmissive" in analysis["dropped"]["transmission"]
    assert attributes["components"] == "diffuse_direct,diffuse_indirect,emission"


def test_a_scene_that_does_not_move_gives_its_mirrors_and_glass_zero_motion(tmp_path):
    job = make_job(tmp_path, "builtin:cornell-glass", spp=2, frames="0:2", animation={"frames": 2, "tracks": []})
    layers, _ = read_exr(render_frame(job.layout, job.spec, 0))
    for component in ("reflection", "transmission"):
        assert np.abs(layers[f"{component}.motion"]).max() < 1e-4  # zero, to the reprojection's rounding
        assert layers[f"{component}.motion_valid"].mean() > 0.2  # the balls and whatever else they show


def test_no_named_components_render_everything_as_the_residual(tmp_path):
    """`components: []` is a decomposition of its own, not `null`'s default one."""
    job = make_job(tmp_path, "builtin:diffuse-box", spp=2, frames="0:1", components=[])
    layers, attributes = read_exr(render_frame(job.layout, job.spec, 0))
    assert attributes["components"] == "residual"
    np.testing.assert_allclose(layers["residual"], layers["color"], rtol=1e-5, atol=1e-6)


def test_one_sample_per_pixel_still_has_a_finite_variance(tmp_path):
    job = make_job(tmp_path, "builtin:studio", spp=1, frames="0:1")
    layers, _ = read_exr(render_frame(job.layout, job.spec, 0))
    for name, layer in layers.items():
        assert np.isfinite(layer).all(), name
    assert layers["diffuse_direct.var"].max() > 0


def test_variance_of_the_mean_from_sample_moments():
    rng = np.random.default_rng(1)
    samples = rng.normal(2.0, 3.0, size=(64, 4, 4, 3)).astype(np.float32)
    mean, second = samples.mean(0), (samples * samples).mean(0)
    expected = samples.var(0, ddof=1) / 64
    np.testing.assert_allclose(variance_of_mean(mean, second, 64), expected, rtol=1e-3)


def test_openimageio_reads_the_frame(glass_frame):
    assert shutil.which("oiiotool"), "oiiotool is missing: run `make setup` (Debian package openimageio-tools)"
    path, _, _ = glass_frame
    info = subprocess.run(["oiiotool", "--info", "-v", str(path)], capture_output=True, text=True, check=True).stdout
    assert f"{TINY[0]} x   {TINY[1]}" in info or f"{TINY[0]} x {TINY[1]}" in info
    for channel in ("color.R", "diffuse_direct.irradiance.G", "transmission.var.B", "normal.X", "depth.Z", "visibility.Y"):
        assert channel in info, channel
    stats = subprocess.run(["oiiotool", str(path), "--ch", "color.R,color.G,color.B", "--printstats"],
                           capture_output=True, text=True, check=True).stdout
    assert "NanCount: 0 0 0" in stats and "InfCount: 0 0 0" in stats
    assert "FiniteCount: 1200 1200 1200" in stats


def test_motion_layers_follow_the_job_frames(glass_frame, tmp_path):
    _, layers, attributes = glass_frame  # frame 1 of frames 0:2: no frame 2 to move to
    for c in ("diffuse_direct", "diffuse_indirect", "emission", "reflection", "transmission"):
        assert layers[c + ".motion"].shape[2] == 2 and layers[c + ".motion_prev"].shape[2] == 2
        assert layers[c + ".motion_valid"].max() == 0.0
    assert layers["diffuse_direct.motion_prev_valid"].mean() > 0.9
    assert "residual.motion" not in layers  # the flow stage estimates it from images
    single = make_job(tmp_path, "builtin:cornell-glass", spp=2, frames="0:1")
    single_layers, _ = read_exr(render_frame(single.layout, single.spec, 0))
    assert not any("motion" in name for name in single_layers)


def test_jobs_of_one_scene_with_other_animations_do_not_share_a_prepared_scene():
    from services.render.stage import prepare_scene
    from services.scene.animation import AnimationSpec

    still = JobSpec(scene="builtin:diffuse-box", resolution=TINY, frames="0:1",
                    animation=AnimationSpec(frames=1, tracks=[]))
    moving_animation = AnimationSpec.model_validate({"frames": 4, "tracks": [
        {"target": "sensor", "keys": [{"frame": 0, "translate": [0, 0, 0]}, {"frame": 3, "translate": [0.2, 0, 0]}]}]})
    moving = JobSpec(scene="builtin:diffuse-box", resolution=TINY, frames="0:4", animation=moving_animation)
    first, second = prepare_scene("builtin:diffuse-box", still), prepare_scene("builtin:diffuse-box", moving)
    assert first is not second
    assert not first.analysis.needs_motion and second.analysis.needs_motion
    assert second.animation == moving_animation
