"""Load a scene once and move it from frame to frame in place.

The scene is rewritten before Mitsuba loads it: the film's reconstruction filter is
a box whatever the file says (one sample lands in one pixel, or per-pixel variance
and the filter's statistics are wrong), the sampler independent (`SAMPLER`), the
resolution may be overridden, and the
scene's integrator is replaced by the one the job renders with, after its
`max_depth`, `rr_depth` and `hide_emitters` have been read so that integrator can
honour them.

Per frame, `LoadedScene.set_frame` writes the animated sensor and shape transforms
and mesh vertices through `mi.traverse` and `params.update()`: the same `mi.Scene`,
so Dr.Jit reuses the kernels it compiled for the previous frame.
"""
from __future__ import annotations

import os
import re
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from services.mitsuba_env import mitsuba
from services.scene.animation import AnimationSpec, sensor_matrix, target_matrix
from services.scene.bundle import PLUGIN_TAGS, SceneDocument, SceneError, SceneSource, check_references, resolve_scene

# Mitsuba's `path` integrator defaults, which a scene without these settings gets.
PATH_DEFAULTS = {"max_depth": -1, "rr_depth": 5, "hide_emitters": False}
# The names scenes of Mitsuba 0.6's format give them (Mitsuba upgrades them on load).
OLD_NAMES = {"max_depth": "maxDepth", "rr_depth": "rrDepth", "hide_emitters": "hideEmitters"}
# Integrators whose image is the path tracer's, which pathfarm's replaces: the same
# light transport (media aside, which the bundle check refuses).
PATH_TRACERS = {"path", "volpath", "volpathmis", "prb", "prb_basic", "prbvolpath", "ptracer"}
SENSOR_TARGET = "sensor"
# Every scene renders with the independent sampler: the variance of a pixel's mean is
# its samples' variance over their count only for independent samples, and Mitsuba
# rounds other samplers' counts up (stratified 2 to 4, ldsampler 1 to 4), so the
# variance was divided by a count other than the samples taken.
SAMPLER = "independent"


@dataclass
class _Animatable:
    """How one shape moves: rewrite its mesh vertices, or its `to_world`."""

    shape_id: str
    kind: str  # "mesh" or "transform"
    key: str  # the mi.traverse key written per frame
    pivot: np.ndarray  # centre of the bounding box as loaded
    is_sphere: bool
    normals_key: str | None = None
    loaded: np.ndarray | None = None  # vertices (N, 3) or to_world (4, 4), captured before the first move
    loaded_normals: np.ndarray | None = None


@dataclass
class LoadedScene:
    """A loaded scene and what the render, motion and analysis stages need of it."""

    scene: object  # mi.Scene
    params: object  # mi.SceneParameters
    name: str
    film_size: tuple[int, int]
    integrator_settings: dict
    object_ids: set[str]
    default_animation: AnimationSpec | None
    shape_ids: list[str]
    source: SceneSource | None = None
    frame_update_seconds: list[float] = field(default_factory=list)
    _animatables: dict[str, _Animatable] = field(default_factory=dict, repr=False)
    _fixed_ids: dict[str, str] = field(default_factory=dict, repr=False)
    _sensor_key: str = ""
    _sensor_loaded: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    _moved: set[str] = field(default_factory=set, repr=False)

    @property
    def integrator(self):
        return self.scene.integrator()

    @property
    def sensor(self):
        return self.scene.sensors()[0]

    # --- animation ------------------------------------------------------------

    def check_animation(self, animation: AnimationSpec) -> None:
        """Raise ValueError naming the track when `animation` cannot drive this scene."""
        for track in animation.tracks:
            if track.target in self._fixed_ids:
                raise ValueError(f"animation target {track.target!r} is a {self._fixed_ids[track.target]} shape, which "
                                 f"exposes neither vertex_positions nor to_world; it cannot be animated")
        animation.check_targets(self.object_ids - {SENSOR_TARGET})
        for track in animation.tracks:
            shape = self._animatables.get(track.target)
            if shape is not None and shape.is_sphere:
                for key in track.keys:
                    if isinstance(key.scale, tuple) and len(set(key.scale)) > 1:
                        raise ValueError(f"track {track.target!r} frame {key.frame}: a sphere can only be scaled "
                                         f"uniformly, got scale {list(key.scale)}")

    def object_transform(self, animation: AnimationSpec | None, target: str, t: float) -> np.ndarray:
        """4x4 world-space transform taking a point of `target` as loaded to where it is at
        frame t (identity when unanimated; '' names a shape without id, never animated).
        A point x at frame t is at object_transform(t+1) @ inv(object_transform(t)) @ x
        at frame t+1."""
        if target == SENSOR_TARGET:
            return self.sensor_to_world(animation, t) @ np.linalg.inv(self._sensor_loaded)
        if target == "" or target in self._fixed_ids:
            return np.eye(4)
        shape = self._animatables.get(target)
        if shape is None:
            known = ", ".join(sorted(self.object_ids)) or "none"
            raise ValueError(f"{target!r} is not an object of scene {self.name!r} (ids: {known})")
        return target_matrix(animation, target, t, shape.pivot)

    def sensor_to_world(self, animation: AnimationSpec | None, t: float) -> np.ndarray:
        """4x4 camera-to-world of the (first) sensor at frame t."""
        return sensor_matrix(animation, t, self._sensor_loaded)

    def set_frame(self, animation: AnimationSpec | None, t: float) -> None:
        """Move the loaded scene to frame t of `animation` in place (None: as loaded).
        Appends the wall time of the update to `frame_update_seconds`."""
        import drjit as dr

        started = time.perf_counter()
        if animation is not None:
            self.check_animation(animation)
        animated = {track.target for track in animation.tracks} if animation is not None else set()
        # Evaluate everything first, so a bad frame leaves the scene as it was.
        shapes = {target: self.object_transform(animation, target, t)
                  for target in sorted((animated | self._moved) - {SENSOR_TARGET})}
        camera = None
        if SENSOR_TARGET in animated or SENSOR_TARGET in self._moved:
            camera = self.sensor_to_world(animation, t)
        for target, matrix in shapes.items():
            if target not in self._moved and _is_identity(matrix):
                continue  # already as loaded
            self._place_shape(self._animatables[target], matrix)
            if _is_identity(matrix):
                self._moved.discard(target)
            else:
                self._moved.add(target)
        if camera is not None:
            self.params[self._sensor_key] = _as_transform(self.params[self._sensor_key], camera)
            if np.array_equal(camera, self._sensor_loaded):
                self._moved.discard(SENSOR_TARGET)
            else:
                self._moved.add(SENSOR_TARGET)
        self.params.update()
        dr.sync_thread()
        self.frame_update_seconds.append(time.perf_counter() - started)

    def _place_shape(self, shape: _Animatable, matrix: np.ndarray) -> None:
        mi = mitsuba()
        if shape.loaded is None:
            self._capture(shape)
        if shape.kind == "transform":
            self.params[shape.key] = _as_transform(self.params[shape.key], matrix @ shape.loaded)
            return
        linear, offset = matrix[:3, :3], matrix[:3, 3]
        positions = shape.loaded @ linear.T + offset
        self.params[shape.key] = mi.Float(positions.astype(np.float32).ravel())
        if shape.normals_key is not None:
            # Normals transform by the inverse transpose; a row vector n maps to n inv(L).
            normals = shape.loaded_normals
            if not _is_identity(matrix):
                normals = normals @ np.linalg.inv(linear)
                normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-30)
            self.params[shape.normals_key] = mi.Float(normals.astype(np.float32).ravel())

    def _capture(self, shape: _Animatable) -> None:
        value = self.params[shape.key]
        if shape.kind == "transform":
            shape.loaded = _matrix_of(value)
            return
        shape.loaded = np.array(value, dtype=np.float64).reshape(-1, 3)
        if shape.normals_key is not None:
            normals = np.array(self.params[shape.normals_key], dtype=np.float64)
            if normals.size:
                shape.loaded_normals = normals.reshape(-1, 3)
            else:
                shape.normals_key = None


def _is_identity(matrix: np.ndarray) -> bool:
    return bool(np.array_equal(matrix, np.eye(4)))


def _matrix_of(transform) -> np.ndarray:
    return np.array(transform.matrix, dtype=np.float64).reshape(4, 4)


def _as_transform(current, matrix: np.ndarray):
    """A transform of the parameter's own type, its entries opaque so a new value per
    frame does not become a new literal in (and a recompile of) the kernels."""
    import drjit as dr

    value = type(current)(matrix.astype(np.float32).tolist())
    dr.make_opaque(value)
    return value


# --- rewriting the scene description --------------------------------------------


def _value_element(name: str, value) -> ET.Element:
    if isinstance(value, bool):
        return ET.Element("boolean", name=name, value="true" if value else "false")
    if isinstance(value, int):
        return ET.Element("integer", name=name, value=str(value))
    if isinstance(value, float):
        return ET.Element("float", name=name, value=repr(value))
    if isinstance(value, str):
        return ET.Element("string", name=name, value=value)
    if isinstance(value, dict) and "type" in value:
        return _plugin_element(value, name)
    raise SceneError(f"integrator parameter {name!r}: cannot write a {type(value).__name__} into a scene file "
                     f"(use bool, int, float, str or a nested plugin dict)")


def _plugin_element(description: dict, name: str | None = None) -> ET.Element:
    mi = mitsuba()
    plugin = description.get("type")
    kind = mi.PluginManager.instance().plugin_type(plugin).name if isinstance(plugin, str) else "Unknown"
    tags = {v: k for k, v in PLUGIN_TAGS.items()}
    if kind not in tags:
        raise SceneError(f"plugin type {plugin!r} is not registered with Mitsuba")
    element = ET.Element(tags[kind], type=plugin)
    if name is not None:
        element.set("name", name)
    for key, value in description.items():
        if key != "type":
            element.append(_value_element(key, value))
    return element


def _parameter(element: ET.Element, name: str):
    names = (name, OLD_NAMES.get(name))
    for child in element:
        if child.get("name") in names and child.tag in ("integer", "boolean", "float"):
            return child
    return None


def _read_integrator_settings_xml(document: SceneDocument) -> dict:
    settings = dict(PATH_DEFAULTS)
    integrator = document.root.find("integrator")
    # Wrappers (aov, moment, ...) hold the path tracer inside: read the innermost value.
    chain = []
    while integrator is not None:
        chain.append(integrator)
        integrator = integrator.find("integrator")
    for element in chain:
        for name, default in PATH_DEFAULTS.items():
            child = _parameter(element, name)
            if child is None:
                continue
            raw = child.get("value", "")
            where = f"{document.origin(child)}: <{child.tag} name={name!r} value={raw!r}>"
            if isinstance(default, bool):
                if raw.lower() not in ("true", "false"):
                    raise SceneError(f"{where} is not true or false")
                settings[name] = raw.lower() == "true"
            else:
                try:
                    settings[name] = int(raw)
                except ValueError:
                    raise SceneError(f"{where} is not an integer") from None
    return settings


def _check_replaceable(document: SceneDocument) -> None:
    """The scene's integrator (the innermost of wrappers like aov) renders what the
    path tracer that replaces it does; SceneError otherwise: `direct` rendered full
    global illumination at depth 64."""
    innermost = document.root.find("integrator")
    while innermost is not None and innermost.find("integrator") is not None:
        innermost = innermost.find("integrator")
    kind = innermost.get("type") if innermost is not None else None
    if kind is not None and kind not in PATH_TRACERS:
        hint = " (for direct light alone: path with max_depth 2)" if kind == "direct" else ""
        raise SceneError(f"{document.origin(innermost)}: <integrator type={kind!r}> is not what pathfarm renders: "
                         f"it renders with its own path tracer, which reads the scene's max_depth, rr_depth and "
                         f"hide_emitters; use one of {', '.join(sorted(PATH_TRACERS))}{hint}")


def _set_int(element: ET.Element, name: str, value: int) -> None:
    for child in list(element):
        if child.get("name") == name:
            element.remove(child)
    element.append(ET.Element("integer", name=name, value=str(int(value))))


def _rewrite_document(document: SceneDocument, resolution, integrator) -> tuple[ET.Element, dict[int, str], dict]:
    origins: dict[int, str] = {}
    root = _copy_with_origins(document.root, document, origins)
    sensor = root.find("sensor")
    if sensor is None:
        raise SceneError(f"{document.xml_path.name}: the scene has no <sensor> (a camera to render the animation from)")
    film = sensor.find("film")
    if film is None:
        film = ET.SubElement(sensor, "film", type="hdrfilm")
    for rfilter in film.findall("rfilter"):
        film.remove(rfilter)
    ET.SubElement(film, "rfilter", type="box")
    for sampler in sensor.findall("sampler"):
        sensor.remove(sampler)
    ET.SubElement(sensor, "sampler", type=SAMPLER)
    if resolution is not None:
        _set_int(film, "width", resolution[0])
        _set_int(film, "height", resolution[1])
    settings = _read_integrator_settings_xml(document)
    _check_replaceable(document)  # every render uses pathfarm's path tracer instead
    if integrator is not None:
        for old in root.findall("integrator"):
            root.remove(old)
        root.insert(0, _plugin_element(integrator))
    return root, origins, settings


def _copy_with_origins(element: ET.Element, document: SceneDocument, origins: dict[int, str]) -> ET.Element:
    copied = ET.Element(element.tag, dict(element.attrib))
    origins[id(copied)] = document.origin(element)
    for child in element:
        copied.append(_copy_with_origins(child, document, origins))
    return copied


def _serialize(root: ET.Element, origins: dict[int, str]) -> tuple[str, dict[int, str]]:
    """The XML text Mitsuba loads, and the user's file and line of each of its lines
    (indented, every start tag begins its own line, in document order)."""
    ET.indent(root)
    text = ET.tostring(root, encoding="unicode")
    starts = [number for number, line in enumerate(text.splitlines(), 1) if re.match(r"\s*<[A-Za-z]", line)]
    return text, {line: origins.get(id(element), "") for line, element in zip(starts, root.iter())}


def _trim_mitsuba_error(message: str, where_by_line: dict[int, str], fallback: str) -> str:
    """Mitsuba names positions in the rewritten text and its own C++ source lines; name
    the user's file and line instead and keep the essential sentence."""
    first = message.strip().splitlines()[0] if message.strip() else "Mitsuba could not load the scene"
    first = re.sub(r"\[[\w.]+:\d+\]\s*", "", first)
    match = re.search(r"(?:At|While loading|Error while loading) string \(line (\d+), col \d+\):?\s*", first)
    if match is None:
        return f"{fallback}: {first}"
    where = where_by_line.get(int(match.group(1))) or fallback
    return f"{where}: {first[match.end():]}"


def _load_xml(source: SceneSource, resolution, integrator):
    mi = mitsuba()
    document = check_references(source.xml_path, source.bundle_root)
    rewritten, origins, settings = _rewrite_document(document, resolution, integrator)
    text, where_by_line = _serialize(rewritten, origins)
    try:
        scene = mi.load_string(text, optimize=False)
    except Exception as error:  # Mitsuba raises RuntimeError for every scene fault
        raise SceneError(_trim_mitsuba_error(str(error), where_by_line, document.xml_path.name)) from None
    return scene, settings, None, Path(source.xml_path).stem


def _load_builtin(name: str, resolution, integrator):
    mi = mitsuba()
    from services.scene.builtin import builtin_scene

    description, animation = builtin_scene(name)
    settings = dict(PATH_DEFAULTS)
    own = description.get("integrator") or {}
    settings.update({k: own[k] for k in PATH_DEFAULTS if k in own})
    sensor = description["sensor"]
    film = sensor.setdefault("film", {"type": "hdrfilm"})
    film["rfilter"] = {"type": "box"}
    sensor["sampler"] = {"type": SAMPLER}
    if resolution is not None:
        film["width"], film["height"] = int(resolution[0]), int(resolution[1])
    if integrator is not None:
        description["integrator"] = dict(integrator)
    scene = mi.load_dict(description, optimize=False)
    return scene, settings, animation, name


def load_scene(source, *, resolution: tuple[int, int] | None = None, integrator: dict | None = None) -> LoadedScene:
    """Load SCENE (an .xml path, a .zip, `builtin:NAME`, or a resolved SceneSource).

    `resolution` (width, height) overrides the film; `integrator` (a Mitsuba plugin
    dict, e.g. {"type": "pathfarm_fsm", ...}) replaces the scene's own, whose
    max_depth / rr_depth / hide_emitters are read first into `integrator_settings`.
    Without `integrator` the scene keeps the one it names. Raises SceneError."""
    mi = mitsuba()
    if resolution is not None:
        if len(resolution) != 2 or min(int(r) for r in resolution) < 1:
            raise SceneError(f"resolution must be two positive integers (width, height), got {list(resolution)}")
    if not isinstance(source, SceneSource):
        source = resolve_scene(os.fspath(source))
    if source.is_builtin:
        scene, settings, animation, name = _load_builtin(source.builtin_name, resolution, integrator)
    else:
        scene, settings, animation, name = _load_xml(source, resolution, integrator)
    if not scene.sensors():
        raise SceneError(f"scene {name!r} has no sensor")
    params = mi.traverse(scene)
    loaded = LoadedScene(
        scene=scene, params=params, name=name,
        film_size=tuple(int(v) for v in scene.sensors()[0].film().size()),
        integrator_settings=settings, object_ids={SENSOR_TARGET}, default_animation=animation,
        shape_ids=[shape.id() for shape in scene.shapes()], source=source,
    )
    _index_scene(loaded, mi)
    if animation is not None:
        loaded.check_animation(animation)
    return loaded


def _keys_by_node(params) -> dict[int, dict[str, str]]:
    """id(object) -> {parameter name: traverse key} for every traversed object."""
    found: dict[int, dict[str, str]] = {}
    for key, entry in params.properties.items():
        node = entry[2]
        found.setdefault(id(node), {})[key.rsplit(".", 1)[-1]] = key
    return found


def _index_scene(loaded: LoadedScene, mi) -> None:
    keys = _keys_by_node(loaded.params)
    sensor = loaded.scene.sensors()[0]
    sensor_keys = keys.get(id(sensor), {})
    if "to_world" not in sensor_keys:
        raise SceneError(f"scene {loaded.name!r}: the sensor exposes no to_world parameter to animate")
    loaded._sensor_key = sensor_keys["to_world"]
    loaded._sensor_loaded = _matrix_of(loaded.params[loaded._sensor_key])
    for shape in loaded.scene.shapes():
        shape_id = shape.id()
        if not shape_id:
            continue
        own = keys.get(id(shape), {})
        bbox = shape.bbox()
        pivot = (np.array(bbox.min, dtype=np.float64) + np.array(bbox.max, dtype=np.float64)) / 2
        is_sphere = shape.shape_type() == int(mi.ShapeType.Sphere)
        if "vertex_positions" in own:
            loaded._animatables[shape_id] = _Animatable(shape_id, "mesh", own["vertex_positions"], pivot, is_sphere,
                                                        normals_key=own.get("vertex_normals"))
        elif "to_world" in own:
            loaded._animatables[shape_id] = _Animatable(shape_id, "transform", own["to_world"], pivot, is_sphere)
        else:
            loaded._fixed_ids[shape_id] = repr(shape).split("[", 1)[0]
            continue
        loaded.object_ids.add(shape_id)
    _canonicalize(loaded)


def _canonicalize(loaded: LoadedScene) -> None:
    """Write every animatable transform back once, so "as loaded" is the state a
    restored frame returns to bit for bit. (A sphere recomputes its centre and radius
    from `to_world` when it changes, which differs in the last bit from the values it
    was built with; without this, frame 0 would depend on which frames ran before.)
    Meshes need nothing: writing their vertices and normals back restores them exactly."""
    for shape in loaded._animatables.values():
        if shape.kind == "transform":
            loaded._capture(shape)
            loaded.params[shape.key] = _as_transform(loaded.params[shape.key], shape.loaded)
    loaded.params[loaded._sensor_key] = _as_transform(loaded.params[loaded._sensor_key], loaded._sensor_loaded)
    loaded.params.update()
