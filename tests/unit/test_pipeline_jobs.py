"""Making a job folder: a job that cannot be made leaves the user's files as they were
(the scene itself may live in the folder), and a folder is resumed only by the job it
holds: the same spec, animation and scene files."""
from __future__ import annotations

import re
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest

from services.pipeline.graph import TaskKey
from services.pipeline.jobs import JobError, create_job, delete_job
from services.pipeline.spec import JobSpec
from services.pipeline.state import TaskRecord, save_record
from services.render.stage import scene_argument
from services.scene.animation import AnimationSpec
from services.store.exr import write_exr

DATA = Path(__file__).resolve().parents[1] / "data" / "scenes" / "cornell-xml"
TINY = {"frames": "0:1", "spp": 1, "resolution": (8, 8)}


def _animation(x: float) -> AnimationSpec:
    return AnimationSpec.model_validate({"frames": 2, "tracks": [
        {"target": "floor", "keys": [{"frame": 0}, {"frame": 1, "translate": [x, 0, 0]}]}]})


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_a_bundle_in_the_folders_scene_subfolder_is_refused_and_kept(tmp_path):
    project = tmp_path / "project"
    shutil.copytree(DATA, project / "scene")
    before = _files(project)
    with pytest.raises(JobError) as error:
        create_job(JobSpec(**TINY), project / "scene" / "scene.xml", root=project)
    assert error.value.field == "out" and "has scene where the job would write" in str(error.value)
    assert _files(project) == before
    (tmp_path / "leftovers" / "render").mkdir(parents=True)  # another job's, its job.json gone
    with pytest.raises(JobError, match="has render where"):
        create_job(JobSpec(**TINY), "builtin:diffuse-box", root=tmp_path / "leftovers")


def test_a_job_that_cannot_be_made_leaves_the_folders_files(tmp_path):
    project = tmp_path / "project"
    shutil.copytree(DATA, project / "assets")
    (project / "notes.txt").write_text("mine")
    before = _files(project)
    bad = AnimationSpec.model_validate({"frames": 2, "tracks": [{"target": "nosuch", "keys": [{"frame": 0}]}]})
    with pytest.raises(JobError) as error:
        create_job(JobSpec(animation=bad, **TINY), project / "assets" / "scene.xml", root=project)
    assert error.value.field == "spec.animation" and "'nosuch'" in str(error.value) and "'sensor'" in str(error.value)
    assert _files(project) == before and sorted(p.name for p in project.iterdir()) == ["assets", "notes.txt"]

    bundle = tmp_path / "bundle.zip"
    with zipfile.ZipFile(bundle, "w") as archive:
        for path in DATA.rglob("*"):
            if path.is_file():
                archive.write(path, path.relative_to(DATA))
    job = create_job(JobSpec(**TINY), bundle, root=project)  # a folder with files of its own is fine
    assert (job.layout.scene_dir / "scene.xml").is_file() and (project / "notes.txt").read_text() == "mine"
    assert not list(project.glob(".scene-*"))


def test_a_folder_is_resumed_only_by_the_job_it_holds(tmp_path):
    scene = tmp_path / "src"
    shutil.copytree(DATA, scene)
    out = tmp_path / "job"
    first = create_job(JobSpec(animation=_animation(0.3), **TINY), scene / "scene.xml", root=out)
    assert create_job(JobSpec(animation=_animation(0.3), **TINY), scene / "scene.xml", root=out).id == first.id
    with pytest.raises(JobError, match="another spec"):
        create_job(JobSpec(animation=_animation(0.6), **TINY), scene / "scene.xml", root=out)
    (scene / "scene.xml").write_text((scene / "scene.xml").read_text().replace("<scene", "<!-- edited -->\n<scene", 1))
    with pytest.raises(JobError, match="another version of scene.xml"):
        create_job(JobSpec(animation=_animation(0.3), **TINY), scene / "scene.xml", root=out)
    assert out.joinpath("spec.json").is_file() and (out / "scene" / "scene.xml").is_file()


def test_an_out_that_is_a_file_is_refused(tmp_path):
    out = tmp_path / "afile"
    out.write_text("not a folder")
    with pytest.raises(JobError, match="is a file"):
        create_job(JobSpec(**TINY), "builtin:diffuse-box", root=out)
    assert out.read_text() == "not a folder"


def test_a_job_deleted_twice_is_gone_the_second_time(tmp_path):
    job = create_job(JobSpec(**TINY), "builtin:diffuse-box", root=tmp_path / "job")
    assert delete_job(job) and not job.layout.root.exists()
    assert not delete_job(job)


def test_writing_into_a_deleted_job_fails_and_makes_no_folder(tmp_path):
    job = create_job(JobSpec(**TINY), "builtin:diffuse-box", root=tmp_path / "job")
    assert delete_job(job)
    with pytest.raises(FileNotFoundError):
        write_exr(job.layout.filtered(0), {"color": np.zeros((2, 2, 3), np.float32)})
    with pytest.raises(FileNotFoundError):
        save_record(job.layout, TaskKey("filter", 0), TaskRecord())
    assert not job.layout.root.exists()


def test_a_builtins_own_animation_counts_against_the_frame_limit(tmp_path, monkeypatch):
    monkeypatch.setenv("PATHFARM_LIMIT_FRAMES", "10")
    from services.settings import get_settings
    get_settings.cache_clear()
    try:
        with pytest.raises(JobError) as error:
            create_job(JobSpec(spp=1, resolution=(8, 8)), "builtin:cornell-glass", root=tmp_path / "job")
        assert error.value.field == "spec.frames" and "over the limit of 10" in str(error.value)
        assert not (tmp_path / "job").exists()
    finally:
        get_settings.cache_clear()


def test_an_upper_case_suffix_is_the_jobs_scene_and_includes_beside_it_are_its_includes(tmp_path):
    upper = tmp_path / "upper"
    shutil.copytree(DATA, upper)
    (upper / "scene.xml").rename(upper / "Scene.XML")
    job = create_job(JobSpec(**TINY), upper / "Scene.XML", root=tmp_path / "upper-job")
    assert scene_argument(job.layout, job.spec) == str(job.layout.scene_dir / "Scene.XML")

    beside = tmp_path / "beside"  # the scene is the root .xml that no other includes
    shutil.copytree(DATA, beside)
    (beside / "parts" / "materials.xml").rename(beside / "materials.xml")
    (beside / "scene.xml").write_text((beside / "scene.xml").read_text().replace("parts/materials.xml", "materials.xml"))
    job = create_job(JobSpec(**TINY), beside / "scene.xml", root=tmp_path / "beside-job")
    assert scene_argument(job.layout, job.spec) == str(job.layout.scene_dir / "scene.xml")
    assert (job.layout.scene_dir / "materials.xml").is_file()

    # named by a parameter, the include cannot tell the copy's scene from its include
    text = (beside / "scene.xml").read_text().replace('filename="materials.xml"', 'filename="$parts.xml"')
    (beside / "scene.xml").write_text(text.replace("<scene version=\"3.0.0\">",
                                                   "<scene version=\"3.0.0\"><default name=\"parts\" value=\"materials\"/>"))
    with pytest.raises(JobError, match="other than by a plain <include>"):
        create_job(JobSpec(**TINY), beside / "scene.xml", root=tmp_path / "parameter-job")
    assert not (tmp_path / "parameter-job").exists()


def test_a_job_whose_scene_is_gone_since_resumes_from_its_copy(tmp_path):
    bundle = tmp_path / "bundle.zip"
    with zipfile.ZipFile(bundle, "w") as archive:
        for path in DATA.rglob("*"):
            if path.is_file():
                archive.write(path, path.relative_to(DATA))
    first = create_job(JobSpec(**TINY), bundle, root=tmp_path / "job")
    bundle.unlink()
    assert create_job(JobSpec(**TINY), bundle, root=tmp_path / "job").id == first.id


def test_a_camera_degenerate_at_a_jobs_frame_is_refused_with_the_job(tmp_path):
    swapped = AnimationSpec.model_validate({"frames": 3, "tracks": [{"target": "sensor", "keys": [
        {"frame": 0, "look_at": {"origin": [0, 0, 4], "target": [0, 0, 0]}},
        {"frame": 2, "look_at": {"origin": [0, 0, 0], "target": [0, 0, 4]}}]}]})
    with pytest.raises(JobError) as error:  # frame 1 is the neighbour frame 0's motion is rendered from
        create_job(JobSpec(animation=swapped, frames="0:1", spp=1, resolution=(8, 8)), DATA / "scene.xml",
                   root=tmp_path / "job")
    assert error.value.field == "spec.animation" and "at frame 1" in str(error.value)
    assert not (tmp_path / "job").exists()


def test_a_job_interrupted_at_its_last_step_leaves_only_the_users_files(tmp_path, monkeypatch):
    import services.pipeline.jobs as jobs

    project = tmp_path / "project"
    project.mkdir()
    (project / "notes.txt").write_text("mine")
    real_write = jobs.write_bytes_atomic

    def interrupted(path, data):
        if path.name == "job.json":
            raise KeyboardInterrupt
        real_write(path, data)

    monkeypatch.setattr(jobs, "write_bytes_atomic", interrupted)
    with pytest.raises(KeyboardInterrupt):
        create_job(JobSpec(**TINY), DATA / "scene.xml", root=project)
    assert sorted(p.name for p in project.iterdir()) == ["notes.txt"]


def test_a_scene_of_max_depth_zero_is_refused_unless_the_spec_gives_a_depth(tmp_path):
    """Depth 0 renders nothing (Mitsuba's `path` neither), and the scene's analysis has
    no path to classify: refused at intake rather than failing every frame."""
    bundle = tmp_path / "flat"
    shutil.copytree(DATA, bundle)
    scene = bundle / "scene.xml"
    scene.write_text(re.sub(r'name="max_depth" value="\d+"', 'name="max_depth" value="0"', scene.read_text()))
    with pytest.raises(JobError, match="max_depth 0, which renders nothing") as error:
        create_job(JobSpec(**TINY), scene, root=tmp_path / "job")
    assert error.value.field == "bundle" and not (tmp_path / "job").exists()
    assert create_job(JobSpec(**TINY, max_depth=2), scene, root=tmp_path / "deep").spec.max_depth == 2


def test_an_orthographic_camera_is_refused_for_an_animation_and_taken_for_one_frame(tmp_path):
    """Motion vectors project through a perspective camera: without one every frame
    of an animation failed, after the job had been made."""
    bundle = tmp_path / "ortho"
    shutil.copytree(DATA, bundle)
    scene = bundle / "scene.xml"
    scene.write_text(re.sub(r'<sensor type="perspective"', '<sensor type="orthographic"', scene.read_text()))
    scene.write_text(re.sub(r'\s*<float name="fov"[^>]*/>', '', scene.read_text()))
    with pytest.raises(JobError, match="perspective or thinlens sensor.*a job of one frame needs no motion"):
        create_job(JobSpec(frames="0:2", spp=1, resolution=(8, 8)), scene, root=tmp_path / "animated")
    assert not (tmp_path / "animated").exists()
    assert create_job(JobSpec(**TINY), scene, root=tmp_path / "still").spec.frames == "0:1"


def test_a_file_used_twice_and_one_used_through_a_link_go_with_the_job_by_their_names(tmp_path):
    """A mesh used by two shapes is one file of the bundle (`pathfarm submit` zipped it
    twice, and the zip was refused: 'appears twice'), and a link inside the bundle
    goes by its own name (the copy held its target's, so the copy's scene named a file
    it did not have)."""
    scene = tmp_path / "scene"
    shutil.copytree(DATA, scene)
    (scene / "meshes" / "current.obj").symlink_to("block.obj")
    text = (scene / "scene.xml").read_text()
    again = ('<shape type="obj" id="block_again"><string name="filename" value="meshes/block.obj"/></shape>'
             '<shape type="obj" id="block_linked"><string name="filename" value="meshes/current.obj"/></shape>')
    (scene / "scene.xml").write_text(text.replace("</scene>", again + "</scene>"))
    from services.scene.bundle import check_references

    names = [p.relative_to(scene.resolve()).as_posix() for p in check_references(scene / "scene.xml").files]
    assert sorted(names) == ["meshes/block.obj", "meshes/current.obj", "parts/materials.xml"]
    job = create_job(JobSpec(**TINY), scene / "scene.xml", root=tmp_path / "job")
    copied = job.layout.scene_dir / "meshes" / "current.obj"
    assert copied.is_file() and not copied.is_symlink()
    assert copied.read_bytes() == (DATA / "meshes" / "block.obj").read_bytes()


def test_a_resolution_the_scenes_crop_window_does_not_fit_is_refused_naming_it(tmp_path):
    """Checked at the size it renders at: the job was made, and then every render failed."""
    scene = tmp_path / "scene"
    shutil.copytree(DATA, scene)
    text = (scene / "scene.xml").read_text().replace(
        '<rfilter type="gaussian"/>', '<integer name="crop_offset_x" value="32"/><integer name="crop_width" value="32"/>'
                                      '<rfilter type="gaussian"/>')
    (scene / "scene.xml").write_text(text)
    create_job(JobSpec(frames="0:1", spp=1), scene / "scene.xml", root=tmp_path / "at-its-own-size")
    with pytest.raises(JobError) as error:
        create_job(JobSpec(frames="0:1", spp=1, resolution=(32, 24)), scene / "scene.xml", root=tmp_path / "smaller")
    assert error.value.field == "spec.resolution" and "does not load at 32x24" in str(error.value)
    assert "crop" in str(error.value)
    assert not (tmp_path / "smaller").exists()
