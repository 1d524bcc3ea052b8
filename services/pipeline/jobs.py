"""Jobs: creating one (spec checked, scene bundle checked and copied in, spec.json and
job.json written), finding, listing and deleting them in the store.

A job is a folder (DESIGN.md's layout); `job.json` says who owns it and when it was
made, `spec.json` is the complete spec it runs with (the animation of a built-in
scene filled in, depth limits applied), `scene/` its own copy of the bundle.
"""
from __future__ import annotations

import hashlib
import json
import re
import shutil
import threading
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from services.pipeline.spec import JobSpec
from services.settings import get_settings
from services.store.atomic import write_bytes_atomic
from services.store.layout import JobLayout

JOB_ID = re.compile(r"^[0-9a-f]{12}$")
BUILTIN_PREFIX = "builtin:"

# Mitsuba scene loading is not something to do from many request threads at once.
_scene_check_lock = threading.Lock()


class JobError(ValueError):
    """A job that cannot be made; `field` names what was wrong (`spec.spp`, `bundle`, ...)."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Job:
    id: str
    layout: JobLayout
    spec: JobSpec
    owner: str
    created: float

    @property
    def cancelled(self) -> bool:
        return self.layout.cancelled_marker.exists()


def new_job_id() -> str:
    return uuid.uuid4().hex[:12]


def store_root() -> Path:
    return Path(get_settings().store)


def _copy_xml_bundle(xml_path: Path, dest: Path) -> Path:
    """Copy the scene file and the files it references (checked to stay inside its
    folder) into `dest`, at the same relative paths; returns the copied scene file."""
    from services.scene.bundle import check_references

    document = check_references(xml_path, xml_path.parent)
    root = document.bundle_root
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copy2(document.xml_path, dest / document.xml_path.name)
    for path in document.files:
        relative = path.relative_to(root)
        (dest / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(path, dest / relative)
    return dest / document.xml_path.name


def _intake_scene(scene: str | Path, dest: Path):
    """Put the scene's bundle into `dest` (a new folder; nothing for a built-in);
    return a SceneSource for it."""
    from services.scene.bundle import (SceneError, SceneSource, check_references, extract_zip, find_scene_xml,
                                       resolve_scene)

    text = str(scene)
    if text.startswith(BUILTIN_PREFIX):
        return resolve_scene(text)
    path = Path(scene)
    suffix = path.suffix.lower()
    if suffix == ".zip":
        xml_path = extract_zip(path, dest)
    elif suffix == ".xml":
        if not path.is_file():
            raise JobError("bundle", f"scene file {path} does not exist")
        xml_path = _copy_xml_bundle(path, dest)
        try:  # the scene file the render stage will find in the copy
            found = find_scene_xml(dest)
        except SceneError:
            found = None
        if found != xml_path:
            raise JobError("bundle", f"{path.name} names an .xml beside it other than by a plain <include> (one "
                                     f"whose name uses a $parameter, or a <string> value), so the bundle's scene "
                                     f"cannot be told from its includes; name it plainly, or move it into a subfolder")
    else:
        raise JobError("bundle", f"scene {text!r} is neither an .xml file, a .zip bundle nor builtin:NAME")
    check_references(xml_path, dest)  # the copy is what workers load: check it too
    return SceneSource(xml_path=xml_path, bundle_root=dest)


def _scene_digest(scene: str | Path) -> str | None:
    """What the scene's files hold, as a digest: a .zip's bytes, or an .xml's and every
    file it references, with their paths in the bundle; None for a built-in or a file
    that is not there (gone since the job was made: the job's copy is what it runs).
    A job resumed from the same folder must be of the same scene, not of an edited one."""
    from services.scene.bundle import check_references

    path = Path(scene)
    if str(scene).startswith(BUILTIN_PREFIX) or not path.is_file():
        return None
    files = [(path.name, path)]
    if path.suffix.lower() != ".zip":
        document = check_references(path, path.parent)
        files = [(str(f.relative_to(document.bundle_root)), f) for f in [document.xml_path, *sorted(document.files)]]
    digest = hashlib.sha256()
    for name, file in files:
        with file.open("rb") as handle:  # in chunks: a bundle may be hundreds of MB
            digest.update(name.encode() + b"\0" + hashlib.file_digest(handle, "sha256").digest())
    return digest.hexdigest()


def _asks_for(existing: JobSpec, requested: JobSpec) -> bool:
    """Whether `requested` is the spec of the job that runs with `existing`: the fields
    a job fills in (a built-in's own animation, the scene's depth) count where given."""
    filled = {"scene", "animation", "max_depth"}
    return existing.model_dump(exclude=filled) == requested.model_dump(exclude=filled) and all(
        getattr(requested, field) is None or getattr(requested, field) == getattr(existing, field)
        for field in ("animation", "max_depth"))


def _complete_spec(spec: JobSpec, source, scene_label: str | None) -> JobSpec:
    """Load the scene once to check what only Mitsuba can tell: that it loads, that
    the animation's targets exist and can move, and the film and depth it would
    render with against the limits. Returns the spec the job runs with."""
    from services.scene.bundle import SceneError
    from services.scene.loader import load_scene

    limits = get_settings().limits
    with _scene_check_lock:
        try:
            # at the size it will render: a crop window may not fit a smaller film
            loaded = load_scene(source, resolution=spec.resolution)
        except SceneError as error:
            if spec.resolution is None:
                raise
            load_scene(source)  # a scene that does not load at all says so as itself
            width, height = spec.resolution
            raise JobError("spec.resolution", f"the scene does not load at {width}x{height}: {error}") from None
    data = spec.model_dump()
    data["scene"] = scene_label
    animation = spec.animation or loaded.default_animation
    if animation is not None:
        try:
            loaded.check_animation(animation)
        except ValueError as error:
            raise JobError("spec.animation", str(error)) from None
        data["animation"] = animation.model_dump()
    if spec.resolution is None and max(loaded.film_size) > limits.resolution:
        width, height = loaded.film_size
        raise JobError("spec.resolution", f"the scene's film is {width}x{height}, over the limit of "
                                          f"{limits.resolution} pixels a side; pass a smaller resolution")
    if spec.max_depth is None:
        depth = int(loaded.integrator_settings.get("max_depth", -1))
        if depth == 0:
            raise JobError("bundle", "the scene's integrator has max_depth 0, which renders nothing, not even its "
                                     "lights; set it to -1 (unbounded) or at least 1, or give max_depth in the spec")
        if depth < 0 or depth > limits.max_depth:
            data["max_depth"] = limits.max_depth  # an unbounded or too deep scene renders at the limit
    try:
        completed = JobSpec.model_validate(data)
    except ValidationError as error:  # frames past the end of the scene's own animation
        raise JobError("spec.frames", "; ".join(e["msg"].removeprefix("Value error, ") for e in error.errors())) from None
    _check_limits(completed)  # the frames of a built-in's own animation count too
    if len(completed.frame_range) > 1:  # the render stage's motion vectors project through the camera
        from services.render.motion import PinholeCamera

        try:
            PinholeCamera.from_sensor(loaded.sensor)
        except ValueError as error:
            raise JobError("bundle", f"{error}; a job of one frame needs no motion") from None
    if completed.animation is not None:
        frames = completed.frame_range  # with the neighbours their motion is rendered from
        try:
            completed.animation.check_cameras(range(max(frames.start - 1, 0),
                                                    min(frames.stop + 1, completed.animation.frames)))
        except ValueError as error:
            raise JobError("spec.animation", str(error)) from None
    return completed


def _check_components(spec: JobSpec) -> None:
    """The component list compiled as the render will compile it, so that a bad one is
    refused with the job instead of failing every render. Here, once, and not in the
    spec's own validation, which every stage task and every job listing repeats."""
    if spec.components is None:
        return
    from services.render.lpe import LPEError, compile_components

    try:
        compile_components([(c.name, c.expression) for c in spec.components])
    except LPEError as error:
        raise JobError("spec.components", str(error)) from None


def _check_limits(spec: JobSpec) -> None:
    try:
        spec.check_limits(get_settings().limits)
    except ValueError as error:
        field = str(error).split()[0]
        raise JobError(f"spec.{field if field in JobSpec.model_fields else 'frames'}", str(error)) from None


def create_job(
    spec: JobSpec,
    scene: str | Path | None = None,
    *,
    root: Path | None = None,
    owner: str = "local",
    job_id: str | None = None,
) -> Job:
    """Make a job folder ready to run: `root` (default: a new folder in the store).

    `scene` is builtin:NAME (else `spec.scene`), an .xml file whose folder is its
    bundle, or a .zip with the scene .xml at its root. Raises JobError naming the field
    (spec.*, bundle) for anything the job could not run with. A `root` that already
    holds the same job is returned as is, so `pathfarm run` resumes."""
    from services.scene.bundle import SceneError

    scene = scene if scene is not None else spec.scene
    if scene is None:
        raise JobError("spec.scene", "no scene: upload a bundle or give scene as builtin:NAME")
    _check_limits(spec)
    _check_components(spec)
    job_id = job_id or new_job_id()
    layout = JobLayout(Path(root) if root is not None else store_root() / job_id)
    scene_label, builtin = _scene_label(scene), str(scene).startswith(BUILTIN_PREFIX)
    if layout.root.exists() and not layout.root.is_dir():
        raise JobError("out", f"{layout.root} is a file, not a folder for the job")
    if layout.meta.exists():
        return _existing_job(layout, spec, scene, scene_label)
    clashing = [path.name for path in layout.job_entries if path.exists()]
    if clashing:  # another job's leftovers, or the user's own: neither is to be mixed in or replaced
        raise JobError("out", f"{layout.root} holds no job but has {', '.join(clashing)} where the job would write "
                              "its own; use a new folder")
    try:
        layout.root.mkdir(parents=True)
        created_root = True
    except FileExistsError:  # the user's folder, or one another call for it made a moment ago
        created_root = False
    except OSError as error:  # a parent that is a file, no permission, a read-only disk
        raise JobError("out", f"cannot make the job's folder {layout.root}: {error.strerror}") from None
    # The bundle is unpacked beside scene/ and renamed into place once the job is
    # sound: a failure then removes only what this call made, never a user's files
    # (the scene itself may live in the folder, or its bundle be that folder's scene/).
    staging = layout.root / f".scene-{uuid.uuid4().hex[:8]}"
    renamed = False
    try:
        # Hashed before it is copied, and only for a folder a later call may resume
        # (the store's jobs are never made twice).
        digest = _scene_digest(scene) if root is not None else None
        source = _intake_scene(scene, staging)
        completed = _complete_spec(spec, source, scene_label if builtin else None)
        write_bytes_atomic(layout.spec, completed.model_dump_json(indent=2).encode())
        if staging.exists():
            staging.rename(layout.scene_dir)
            renamed = True
        meta = {"id": job_id, "owner": owner, "created": time.time(), "scene": scene_label, "scene_digest": digest}
        write_bytes_atomic(layout.meta, json.dumps(meta, indent=2).encode())
    except SceneError as error:
        _discard(layout, created_root, staging, renamed)
        raise JobError("spec.scene" if builtin else "bundle", str(error)) from None
    except BaseException:
        _discard(layout, created_root, staging, renamed)
        raise
    return Job(job_id, layout, completed, owner, meta["created"])


def _existing_job(layout: JobLayout, spec: JobSpec, scene: str | Path, scene_label: str) -> Job:
    """The job a folder already holds, if it is the one asked for (so `pathfarm run`
    resumes); JobError naming what differs otherwise."""
    from services.scene.bundle import SceneError

    existing = load_job(layout.root)
    meta = json.loads(layout.meta.read_text())
    if meta["scene"] != scene_label:
        raise JobError("out", f"{layout.root} already holds job {existing.id} of scene {meta['scene']}, "
                              f"not {scene_label}; use a new folder or delete that one")
    if not _asks_for(existing.spec, spec):
        raise JobError("out", f"{layout.root} already holds job {existing.id} with another spec; "
                              "use a new folder or delete that one")
    try:
        digest = _scene_digest(scene)
    except SceneError as error:
        raise JobError("bundle", str(error)) from None
    if None not in (meta.get("scene_digest"), digest) and meta["scene_digest"] != digest:
        raise JobError("out", f"{layout.root} already holds job {existing.id} of another version of {scene_label} "
                              "(its files have changed since); use a new folder or delete that one")
    return existing


def _scene_label(scene: str | Path) -> str:
    """How a job names its scene: builtin:NAME, or the bundle's file name."""
    return str(scene) if str(scene).startswith(BUILTIN_PREFIX) else Path(str(scene)).name


def _discard(layout: JobLayout, created_root: bool, staging: Path, renamed: bool) -> None:
    """Remove what a failed create_job made: the folder if it made it, else what it
    wrote there (spec.json unless another call's job now owns it)."""
    if created_root:
        shutil.rmtree(layout.root, ignore_errors=True)
        return
    shutil.rmtree(staging, ignore_errors=True)
    if renamed:
        shutil.rmtree(layout.scene_dir, ignore_errors=True)
    if not layout.meta.exists():
        layout.spec.unlink(missing_ok=True)


def load_job(root: Path) -> Job:
    layout = JobLayout(Path(root))
    meta = json.loads(layout.meta.read_text())
    spec = JobSpec.model_validate_json(layout.spec.read_bytes())
    return Job(meta["id"], layout, spec, meta["owner"], meta["created"])


def find_job(job_id: str, store: Path | None = None) -> Job | None:
    """The job with this id in the store, or None (also for ids that are not ids)."""
    if not JOB_ID.match(job_id):
        return None
    root = (store or store_root()) / job_id
    try:
        return load_job(root)
    except (FileNotFoundError, NotADirectoryError):
        return None


def iter_jobs(store: Path | None = None) -> Iterator[Job]:
    """Every complete job in the store, newest first."""
    folder = store or store_root()
    if not folder.is_dir():
        return
    jobs = []
    for child in folder.iterdir():
        if JOB_ID.match(child.name):
            try:
                jobs.append(load_job(child))
            except (FileNotFoundError, NotADirectoryError, ValueError):
                continue  # being created or deleted right now
    yield from sorted(jobs, key=lambda job: job.created, reverse=True)


def mark_cancelled(job: Job) -> None:
    write_bytes_atomic(job.layout.cancelled_marker, f"{time.time()}\n".encode())


def clear_cancelled(job: Job) -> None:
    job.layout.cancelled_marker.unlink(missing_ok=True)


def delete_job(job: Job) -> bool:
    """Remove the job's folder; False if it was gone already (deleted by another
    request meanwhile). Renamed first, so readers never see half of it."""
    doomed = job.layout.root.with_name(f".deleted-{job.layout.root.name}-{uuid.uuid4().hex[:6]}")
    try:
        job.layout.root.rename(doomed)
    except FileNotFoundError:
        return False
    shutil.rmtree(doomed, ignore_errors=True)
    return True
