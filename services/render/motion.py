"""Motion vectors of the rendered components (seed-notes §2, DESIGN.md's `<c>.motion`).

Raster convention: x right, y down, in pixels of the film's crop window; a point seen
at pixel p in frame t is seen at p + motion in frame t+1 (`motion`) or t-1
(`motion_prev`). Every layer is averaged over a few jittered samples per pixel, like
any other layer: the motion is the mean over the samples whose motion is valid, and
`motion_valid` is the fraction of the pixel's samples that are valid (1: all).

Primary-hit motion (diffuse components, emission). The primary hit x of each sample
at frame t moves with its object, x' = M_s(t+1) M_s(t)^-1 x, M_s being the transform
the animation applies to shape s as loaded (`LoadedScene.object_transform`; the
loader moves meshes by rewriting their vertices with it, so rigid and affine motion
is exact), and is projected through the camera of frame t+1 (`PinholeCamera`, the
sensor's own projection). A sample that sees no surface sees the environment: its
direction is projected from the new camera. The shape of each hit comes from the
Dr.Jit instance id its `ShapePtr` holds, mapped to the order of `scene.shapes()` by a
small table, and selects the shape's delta transform by a gather: no per-pixel Python.
Occlusion at t+1 is not tested here (the filter's weights handle disocclusion). A
null lobe (a thin dielectric's pass-through, a mask) is not followed: the surface
that has it is the primary hit, and a chain continues there only by the surface's
other lobes (a transmission chain meeting a thin dielectric ends without motion).

Path-space motion (reflection R, transmission T). At frame t each sample follows the
lobe of its kind (always reflect for R, always refract for T, about the shading
normal) from the eye through the specular vertices x_1 ... x_{k-1} to the first
non-specular vertex x_k: a vertex whose BSDF has a D lobe (services/render/lobes.py,
the integrator's classification), except the first, which only needs a lobe of the
kind (a coated surface reflects first). A chain that escapes, meets a surface without
a lobe of its kind, is totally internally reflected or is longer than
`MAX_SPECULAR_VERTICES` has no motion (valid 0).

At the neighbour frame the walk looks for the chain through the same shapes that
connects the new camera to x_k' (x_k moved with its object; the specular surfaces
are where the scene at t+1 puts them). A specular chain is a function of the image
position u of its first vertex: tracing from the camera through u, obeying the law of
reflection (half-vector = shading normal) or Snell's law at each specular vertex,
gives the last segment. The manifold walk solves

    C(u) = P (q(u) - x_k') = 0,

q(u) being where the last segment crosses the plane through x_k' normal to the
chain's last segment at t (transported), P the projection onto that plane: two
equations, two unknowns, defined and smooth even where the segment meets another
surface first. Newton steps u <- u - s J^-1 C(u) with J = dC/du from forward
differences of the re-traced chain (steps of JACOBIAN_STEP_PX), then Broyden's
rank-one updates while the steps stay short. This is manifold exploration (Jakob &
Marschner 2012) in the parameterisation by the first vertex: every iterate is a path
that satisfies all specular constraints exactly, so Newton moves along the specular
manifold only, and the constraint Jacobian of Mitsuba 0.5's `SpecularManifold` (the
block-tridiagonal system on the vertices' positions and normal derivatives) is what
the chain rule through the re-trace computes; chains of any length (a glass ball:
two refractions) and curved surfaces (spheres, meshes with interpolated normals) are
one case. The damping s backtracks (`_newton_iteration`) where a step breaks the
chain or does not reduce |C|, as Jakob's walk shrinks its step on failure.

The walk starts from the chain of frame t transported: its first vertex moved with its
object and projected through the new camera. The walk to t-1 starts, where the walk
to t+1 converged, from the mirrored solution (motion smooth in time moves back as far
as it moves on) with that walk's Jacobian. One chain per block of LEADER_BLOCK^2
pixels and chain signature walks; the block's other chains through the same shapes
start from its solution, shifted by their offset, and mostly verify it in one step.

Validity: a chain's motion is valid only if it converged (Newton step below its
tolerance at an accepted iterate whose chain, and both difference neighbours, met the
same shapes) and its last segment's first hit is on the end shape within
VISIBLE_FOOTPRINTS pixel footprints of x_k'. No solution (the object left the
mirror), a changed chain, an occluded end vertex, or a walk out of its budget give
valid 0, not a wrong vector.

Cost: the chains are Dr.Jit symbolic loops (`scene.ray_intersect` is traced once: it
dispatches over every shape of the scene) and the whole walk is one symbolic loop per
phase, each lane iterating as long as it needs: a few kernels per frame, all pixels
at once, on the render's variant.

Scene state: the walk re-traces the scene at t+1 and t-1, so `motion_layers` sets the
scene to those frames and, before it returns, back to frame t. Primary-hit motion
alone needs no scene update besides frame t itself.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from functools import cached_property

import drjit as dr
import numpy as np

from services.mitsuba_env import mitsuba
from services.render.lobes import classify_bsdf
from services.settings import get_settings

mi = mitsuba()

MAX_SPECULAR_VERTICES = 6
NEWTON_ITERATIONS = 8
BROYDEN_STEP_PX = 1.0
JOINED_STEP_PX = 0.25
# Chains of a block of LEADER_BLOCK x LEADER_BLOCK pixels start from one walk's solution.
LEADER_BLOCK = 2
JOINED_EVALUATIONS = 3
MIN_SCALE = 1.0 / 64
VISIBLE_FOOTPRINTS = 2.0
MIN_PLANE_COSINE = 0.05
JACOBIAN_STEP_PX = 0.05
CONVERGED_PX = 0.05
KINDS = ("R", "T")
# The walk needs positions and shading normals, not texture coordinates or their partials.
RETRACE_FLAGS = mi.RayFlags.Minimal | mi.RayFlags.ShadingFrame


def _opaque(value: float) -> mi.Float:
    """A scalar the kernel reads from memory, so a new frame's camera or transform
    reuses the compiled kernel instead of baking in a new literal."""
    return dr.opaque(mi.Float, float(value))


# ---------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class PinholeCamera:
    """The sensor's projection at one frame: world -> film position (the position
    sample `Sensor.sample_ray` takes: [0,1]^2 over the crop window, x right, y down)
    and film position -> ray through the pinhole.

    `world_to_sample` is the sensor's camera_to_sample (Mitsuba's
    `perspective_projection` of its film and x_fov) after world_to_camera; the
    principal point offset shifts the sample as the perspective sensor does. A thin
    lens projects like its pinhole, through the centre of the lens."""

    world_to_sample: np.ndarray  # 4x4 float64
    origin: np.ndarray  # (3,) the pinhole in world space
    principal_offset: np.ndarray  # (2,)
    crop_size: np.ndarray  # (2,) width, height in pixels
    near_clip: float

    @classmethod
    def from_sensor(cls, sensor, to_world: np.ndarray | None = None) -> "PinholeCamera":
        params = mi.traverse(sensor)
        if "x_fov" not in params:
            raise ValueError(
                "motion vectors need a perspective or thinlens sensor; the scene's sensor has no "
                f"field of view (its parameters: {', '.join(params.keys())})"
            )
        film = sensor.film()
        camera_to_sample = mi.perspective_projection(
            film.size(), film.crop_size(), film.crop_offset(), float(params["x_fov"][0]), sensor.near_clip(),
            sensor.far_clip()
        )
        camera_to_sample = np.array(camera_to_sample.matrix, dtype=np.float64).reshape(4, 4)
        if to_world is None:
            to_world = np.array(sensor.world_transform().matrix, dtype=np.float64).reshape(4, 4)
        to_world = np.asarray(to_world, dtype=np.float64)
        # As the sensor shifts its samples: the offset is a fraction of the film, the
        # sample one of the crop window. A thin lens has no offset to shift by.
        offset = (np.array([float(params[f"principal_point_offset_{axis}"][0])
                            if f"principal_point_offset_{axis}" in params else 0.0 for axis in "xy"])
                  * np.array(film.size(), np.float64) / np.array(film.crop_size(), np.float64))
        return cls(
            world_to_sample=camera_to_sample @ np.linalg.inv(to_world),
            origin=to_world[:3, 3].copy(),
            principal_offset=offset,
            crop_size=np.array(film.crop_size(), dtype=np.float64),
            near_clip=float(sensor.near_clip()),
        )

    @cached_property
    def _kernel_constants(self):
        """The matrices and offsets as opaque Dr.Jit scalars, made once per camera."""
        return (
            [[_opaque(v) for v in row] for row in self.world_to_sample],
            [[_opaque(v) for v in row] for row in np.linalg.inv(self.world_to_sample)],
            [_opaque(v) for v in self.principal_offset],
            mi.Point3f(*[_opaque(v) for v in self.origin]),
        )

    @property
    def pinhole(self) -> mi.Point3f:
        return self._kernel_constants[3]

    def project(self, points: mi.Point3f) -> tuple[mi.Point2f, mi.Bool]:
        """Film position of world points, and whether they lie in front of the camera."""
        m, _, offset, _ = self._kernel_constants
        h = [m[r][0] * points.x + m[r][1] * points.y + m[r][2] * points.z + m[r][3] for r in range(4)]
        in_front = h[3] > self.near_clip
        w = dr.select(in_front, h[3], 1.0)
        return mi.Point2f(h[0] / w - offset[0], h[1] / w - offset[1]), in_front

    def ray(self, sample: mi.Point2f) -> mi.Ray3f:
        """The ray through film position `sample` (the pinhole's primary ray)."""
        _, m, offset, origin = self._kernel_constants
        s = (sample.x + offset[0], sample.y + offset[1])
        h = [m[r][0] * s[0] + m[r][1] * s[1] + m[r][3] for r in range(4)]  # on the near plane (z = 0)
        near_point = mi.Point3f(h[0] / h[3], h[1] / h[3], h[2] / h[3])
        return mi.Ray3f(origin, dr.normalize(near_point - origin))

    def to_pixels(self, sample: mi.Point2f) -> mi.Point2f:
        return mi.Point2f(sample.x * float(self.crop_size[0]), sample.y * float(self.crop_size[1]))


# ---------------------------------------------------------------------------- shapes


@dataclass(frozen=True)
class ShapeTable:
    """Per-shape lookups for vectorised gathers. A shape's slot is 1 + its index in
    `scene.shapes()`; slot 0 stands for "no shape" (a miss).

    slot_of_registry_id[rid]  the slot of the shape whose Dr.Jit instance id is rid
    lobe_of_kind[2 slot + i]  1 if the shape's BSDF has a lobe of KINDS[i] (R, T)
    diffuse                   1 if it has a D lobe (a non-specular vertex)
    eta                       relative index of refraction (interior / exterior) of
                              its T lobe, 1 where it has none
    """

    slot_of_registry_id: mi.UInt32
    lobe_of_kind: mi.Bool
    diffuse: mi.Bool
    eta: mi.Float

    @classmethod
    def build(cls, scene, threshold: float | None = None) -> "ShapeTable":
        threshold = get_settings().glossy_threshold if threshold is None else threshold
        shapes = list(scene.shapes())
        rids = [int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(s))[0]) for s in shapes]
        lut = np.zeros(max(rids, default=0) + 1, dtype=np.uint32)
        lobe_of_kind, diffuse, eta = [0, 0], [0], [1.0]
        for slot, (shape, rid) in enumerate(zip(shapes, rids), start=1):
            lut[rid] = slot
            bsdf = shape.bsdf()
            symbols = classify_bsdf(bsdf, threshold) if bsdf is not None else ()
            lobe_of_kind += [kind in symbols for kind in KINDS]
            diffuse.append("D" in symbols)
            params = mi.traverse(bsdf) if bsdf is not None else {}
            eta.append(float(np.asarray(params["eta"]).ravel()[0]) if "T" in symbols and "eta" in params else 1.0)
        return cls(
            slot_of_registry_id=mi.UInt32(lut),
            lobe_of_kind=mi.Bool(np.array(lobe_of_kind, dtype=bool)),
            diffuse=mi.Bool(np.array(diffuse, dtype=bool)),
            eta=mi.Float(np.array(eta, dtype=np.float32)),
        )

    def slot(self, si: mi.SurfaceInteraction3f, active=True) -> mi.UInt32:
        rid = dr.reinterpret_array(mi.UInt32, si.shape)
        return dr.select(si.is_valid(), dr.gather(mi.UInt32, self.slot_of_registry_id, rid, si.is_valid() & active), 0)

    def has_kind(self, kind: str, slot: mi.UInt32, active=True) -> mi.Bool:
        return dr.gather(mi.Bool, self.lobe_of_kind, slot * 2 + KINDS.index(kind), active)


class ShapeMotion:
    """Each shape's delta transform from frame t to a neighbour, as one flat table
    gathered by slot: the 12 floats of the affine map x' = A x + b. Slot 0 (no
    shape) is the identity."""

    STRIDE = 12

    def __init__(self, deltas: np.ndarray):
        deltas = np.asarray(deltas, dtype=np.float64).reshape(-1, 4, 4)
        for delta in deltas:
            if not np.allclose(delta[3], [0, 0, 0, 1]):
                raise ValueError(f"object transforms must be affine; got a projective last row {delta[3]}")
        rows = np.concatenate([np.eye(4)[None, :3], deltas[:, :3]]).reshape(-1)
        self.table = mi.Float(rows.astype(np.float32))

    def _affine(self, slot, active):
        return [dr.gather(mi.Float, self.table, slot * self.STRIDE + k, active) for k in range(self.STRIDE)]

    def move_points(self, slot: mi.UInt32, p: mi.Point3f, active=True) -> mi.Point3f:
        a = self._affine(slot, active)
        return mi.Point3f(*[a[4 * r] * p.x + a[4 * r + 1] * p.y + a[4 * r + 2] * p.z + a[4 * r + 3] for r in range(3)])

    def move_directions(self, slot: mi.UInt32, v: mi.Vector3f, active=True) -> mi.Vector3f:
        a = self._affine(slot, active)
        return dr.normalize(mi.Vector3f(*[a[4 * r] * v.x + a[4 * r + 1] * v.y + a[4 * r + 2] * v.z for r in range(3)]))


def shape_deltas(loaded, animation, t_from: int, t_to: int) -> np.ndarray:
    """(S, 4, 4): M_s(t_to) M_s(t_from)^-1 for every shape, in `scene.shapes()` order."""
    deltas = []
    for shape_id in loaded.shape_ids:
        m_from = np.asarray(loaded.object_transform(animation, shape_id, t_from), dtype=np.float64)
        m_to = np.asarray(loaded.object_transform(animation, shape_id, t_to), dtype=np.float64)
        deltas.append(m_to @ np.linalg.inv(m_from))
    return np.array(deltas).reshape(-1, 4, 4)


# ---------------------------------------------------------------------------- frame t


@dataclass
class PrimarySamples:
    """The jittered primary samples of frame t and what they hit (scene at t)."""

    width: int
    height: int
    spp: int
    sample: mi.Point2f  # film position of each lane
    pixel: mi.UInt32  # pixel index (row-major) of each lane
    ray: mi.Ray3f
    si: mi.SurfaceInteraction3f
    slot: mi.UInt32

    @classmethod
    def trace(cls, scene, shapes: ShapeTable, spp: int, seed: int) -> "PrimarySamples":
        if spp < 1:
            raise ValueError(f"motion vectors need at least one sample per pixel; got spp={spp}")
        sensor = scene.sensors()[0]
        width, height = (int(v) for v in sensor.film().crop_size())
        lanes = width * height * spp
        sampler = mi.load_dict({"type": "independent"})
        sampler.seed(seed, lanes)
        pixel = dr.arange(mi.UInt32, lanes) // spp
        jitter = sampler.next_2d()
        sample = mi.Point2f((mi.Float(pixel % width) + jitter.x) / width,
                            (mi.Float(pixel // width) + jitter.y) / height)
        ray, _ = sensor.sample_ray(0.0, 0.5, sample, sampler.next_2d())
        si = scene.ray_intersect(ray, RETRACE_FLAGS, False)
        slot = shapes.slot(si)
        dr.eval(sample, ray, si, slot)
        return cls(width, height, spp, sample, pixel, ray, si, slot)

    def per_pixel(self, value: mi.Point2f, valid: mi.Bool,
                  lane: mi.UInt32 | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Mean of `value` over each pixel's valid samples, (H,W,2), and the valid
        fraction, (H,W,1). `lane` names the samples the values belong to when they
        are a subset (the others are invalid)."""
        weight = dr.select(valid, 1.0, 0.0)
        channels = [value.x * weight, value.y * weight, weight]
        if lane is not None:
            full = [dr.zeros(mi.Float, dr.width(self.pixel)) for _ in channels]
            for target, channel in zip(full, channels):
                dr.scatter(target, channel, lane, valid)  # a sample can have chains of both kinds
            channels = full
        # A pixel's samples are adjacent lanes: a block sum, no atomics.
        sums = [dr.block_sum(channel, self.spp) for channel in channels]
        dr.eval(sums)
        sx, sy, count = (np.asarray(v.numpy(), dtype=np.float64) for v in sums)
        mean = np.where(count[:, None] > 0, np.stack([sx, sy], -1) / np.maximum(count, 1)[:, None], 0.0)
        shape = (self.height, self.width)
        return mean.reshape(*shape, 2).astype(np.float32), (count / self.spp).reshape(*shape, 1).astype(np.float32)


def primary_motion(samples: PrimarySamples, motion: ShapeMotion,
                   camera: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """Motion of each sample's primary hit to the neighbour frame (camera `camera`)."""
    hit = samples.si.is_valid()
    moved = motion.move_points(samples.slot, samples.si.p, hit)
    # A miss sees the environment at infinity: the direction, seen from the new pinhole.
    far = camera.pinhole + samples.ray.d
    projected, in_front = camera.project(dr.select(hit, moved, far))
    return samples.per_pixel(camera.to_pixels(projected - samples.sample), in_front)


# ---------------------------------------------------------------------------- specular chains


def _scatter(reflection: mi.Bool, d: mi.Vector3f, n: mi.Vector3f, eta: mi.Float) -> tuple[mi.Vector3f, mi.Bool]:
    """Direction after a specular vertex: the mirror reflection about the shading
    normal where `reflection`, else Snell refraction with relative index eta (1:
    straight through). False where refraction is totally internally reflected."""
    n = mi.Vector3f(n)
    cos_d = dr.dot(d, n)
    reflected = d - 2 * cos_d * n
    entering = cos_d < 0
    ratio = dr.select(entering, dr.rcp(eta), eta)  # eta_incident / eta_transmitted
    facing = dr.select(entering, n, -n)
    cos_i = dr.abs(cos_d)
    k = 1 - dr.square(ratio) * (1 - dr.square(cos_i))
    refracted = ratio * d + (ratio * cos_i - dr.safe_sqrt(k)) * facing
    return dr.select(reflection, reflected, refracted), reflection | (k >= 0)


@dataclass
class SpecularChains:
    """The specular chains of frame t, one lane per (sample, kind) that has one.

    lane            index of the primary sample
    reflection      True for an R chain, False for a T chain
    count           number of specular vertices, k-1 >= 1
    shapes[d]       slot of the d-th specular vertex's shape (0 beyond count)
    end_slot, end_point               the first non-specular vertex x_k
    end_direction                     the direction of the chain's last segment, into x_k
    first_slot, first_point           the first specular vertex x_1
    """

    lane: mi.UInt32
    reflection: mi.Bool
    count: mi.UInt32
    shapes: list
    end_slot: mi.UInt32
    end_point: mi.Point3f
    end_direction: mi.Vector3f
    first_slot: mi.UInt32
    first_point: mi.Point3f

    @property
    def size(self) -> int:
        return dr.width(self.lane)

    def representatives(self, width: int, height: int, spp: int) -> mi.UInt32:
        """For each chain, the chain of the same kind and through the same shapes seen
        by the first sample of the first pixel of its block of LEADER_BLOCK^2 pixels
        (itself where there is none): the chains of a block that are the same chain
        walk once, and the others start from that solution (`specular_motion`)."""
        index = dr.arange(mi.UInt32, self.size)
        samples = width * height * spp
        by_sample = dr.full(mi.UInt32, self.size, 2 * samples)  # chain of (kind, sample); size: none
        kind = dr.select(self.reflection, 0, samples)
        dr.scatter(by_sample, index, kind + self.lane)
        pixel = self.lane // spp
        x, y = pixel % width, pixel // width
        corner = (y - y % LEADER_BLOCK) * width + (x - x % LEADER_BLOCK)
        other = dr.gather(mi.UInt32, by_sample, kind + corner * spp)
        same = other < self.size
        take = lambda v: dr.gather(type(v), v, other, same)  # noqa: E731
        same &= (take(self.count) == self.count) & (take(self.end_slot) == self.end_slot)
        for shape in self.shapes:
            same &= take(shape) == shape
        return dr.select(same, other, index)

    def subset(self, index: mi.UInt32) -> "SpecularChains":
        take = lambda v: dr.gather(type(v), v, index)  # noqa: E731
        return SpecularChains(
            take(self.lane), take(self.reflection), take(self.count), [take(c) for c in self.shapes],
            take(self.end_slot), take(self.end_point), take(self.end_direction), take(self.first_slot),
            take(self.first_point),
        )

    @classmethod
    def record(cls, scene, shapes: ShapeTable, samples: PrimarySamples, kinds) -> "SpecularChains":
        kinds = sorted(set(kinds))
        for kind in kinds:
            if kind not in KINDS:
                raise ValueError(f"specular kind must be one of {KINDS}; got {kind!r}")
        # Only the samples whose primary hit has a lobe of the kind start a chain of it.
        hit = samples.si.is_valid()
        starts = {kind: dr.compress(hit & shapes.has_kind(kind, samples.slot)).numpy() for kind in kinds}
        lane = mi.UInt32(np.concatenate([starts[k] for k in kinds]).astype(np.uint32))
        reflection = mi.Bool(np.concatenate([np.full(starts[k].size, k == "R") for k in kinds]))
        size = dr.width(lane)
        if size == 0:
            none = lambda kind: dr.zeros(kind, 0)  # noqa: E731
            return cls(lane, reflection, none(mi.UInt32), [], none(mi.UInt32), none(mi.Point3f), none(mi.Vector3f),
                       none(mi.UInt32), none(mi.Point3f))
        kind_lobe = dr.select(reflection, 0, 1)  # has_kind(): R, else T
        index = dr.arange(mi.UInt32, size)
        visited = dr.zeros(mi.UInt32, size * MAX_SPECULAR_VERTICES)  # slot of each specular vertex

        def body(si, d, depth, alive, finished, count, end_slot, end_point, end_direction):
            slot = shapes.slot(si, alive)
            dr.scatter(visited, slot, index * MAX_SPECULAR_VERTICES + depth, alive)
            d, refracted = _scatter(reflection, d, si.sh_frame.n, dr.gather(mi.Float, shapes.eta, slot, alive))
            alive &= refracted
            si = scene.ray_intersect(si.spawn_ray(d), RETRACE_FLAGS, False, alive)
            slot = shapes.slot(si, alive)
            hit = alive & si.is_valid()
            non_specular = hit & dr.gather(mi.Bool, shapes.diffuse, slot, hit)
            end_slot = dr.select(non_specular, slot, end_slot)
            end_point = dr.select(non_specular, si.p, end_point)
            end_direction = dr.select(non_specular, d, end_direction)
            count = dr.select(non_specular, depth + 1, count)
            specular_next = dr.gather(mi.Bool, shapes.lobe_of_kind, slot * 2 + kind_lobe, hit)
            alive = hit & ~non_specular & specular_next & (depth + 1 < MAX_SPECULAR_VERTICES)
            return si, d, depth + 1, alive, finished | non_specular, count, end_slot, end_point, end_direction

        si = dr.gather(mi.SurfaceInteraction3f, samples.si, lane)
        first_slot, first_point = dr.gather(mi.UInt32, samples.slot, lane), mi.Point3f(si.p)
        state = (si, dr.gather(mi.Vector3f, samples.ray.d, lane), dr.zeros(mi.UInt32, size), dr.ones(mi.Bool, size),
                 dr.zeros(mi.Bool, size), dr.zeros(mi.UInt32, size), dr.zeros(mi.UInt32, size),
                 dr.zeros(mi.Point3f, size), dr.zeros(mi.Vector3f, size))
        _, _, _, _, finished, count, end_slot, end_point, end_direction = dr.while_loop(
            state, lambda *state: state[3], body, label="record specular chains")
        dr.eval(finished, count, end_slot, end_point, end_direction, visited)  # one kernel for all outputs
        depth_used = int(dr.max(dr.select(finished, count, 0))[0])
        chain = [dr.gather(mi.UInt32, visited, index * MAX_SPECULAR_VERTICES + k) for k in range(depth_used)]
        recorded = cls(lane, reflection, count, chain, end_slot, end_point, end_direction, first_slot, first_point)
        return recorded.subset(dr.compress(finished))


def _retrace(scene, shapes: ShapeTable, camera: PinholeCamera, chains: SpecularChains, sample: mi.Point2f,
             target: mi.Point3f, plane_normal: mi.Vector3f, active: mi.Bool):
    """Trace each chain's kind from the camera through `sample` along the chain's
    specular vertices. Returns where the last segment crosses the plane through
    `target` normal to `plane_normal`, whether the specular vertices met the same
    shapes in the same order (the chain is intact), and the first surface point the
    last segment hits if that is on the end shape (else NaN).

    The segments are a Dr.Jit symbolic loop: `scene.ray_intersect` is traced once
    (tracing it is costly: it dispatches over every shape of the scene), not once
    per vertex. Lanes outside `active` trace nothing."""
    count, size = chains.count, chains.size
    ray = camera.ray(sample)

    def expected_shape(depth):
        expected = chains.shapes[0]
        for index in range(1, len(chains.shapes)):
            expected = dr.select(depth == index, chains.shapes[index], expected)
        return expected

    def body(origin, d, depth, intact, active, crossing, end_hit):
        si = scene.ray_intersect(mi.Ray3f(origin, d), RETRACE_FLAGS, False, active)
        # The last segment: its crossing of the target plane, and what it hits.
        at_end = active & (count == depth)
        along = dr.dot(target - origin, plane_normal) / dr.dot(d, plane_normal)
        crossing = dr.select(at_end, origin + along * d, crossing)
        intact &= ~at_end | (dr.dot(d, plane_normal) > MIN_PLANE_COSINE)
        on_end = si.is_valid() & (shapes.slot(si, at_end & intact) == chains.end_slot)
        end_hit = dr.select(at_end & on_end, si.p, end_hit)
        # A specular vertex: the expected shape, then the law of its kind.
        walking = active & intact & (depth < count)
        slot = shapes.slot(si, walking)
        intact &= ~walking | (si.is_valid() & (slot == expected_shape(depth)))
        walking &= intact
        eta = dr.gather(mi.Float, shapes.eta, slot, walking)
        d_next, refracted = _scatter(chains.reflection, d, si.sh_frame.n, eta)
        intact &= ~walking | refracted
        walking &= refracted
        origin = dr.select(walking, si.spawn_ray(d_next).o, origin)
        return origin, dr.select(walking, d_next, d), depth + 1, intact, walking, crossing, end_hit

    state = (mi.Point3f(ray.o), mi.Vector3f(ray.d), dr.zeros(mi.UInt32, size), dr.ones(mi.Bool, size),
             mi.Bool(active), dr.zeros(mi.Point3f, size), dr.full(mi.Point3f, dr.nan, size))
    state = dr.while_loop(state, lambda *state: state[4], body, labels=(
        "origin", "direction", "depth", "intact", "active", "crossing", "end_hit"), label="specular chain")
    return state[5], state[3], state[6]


def _solve_2x2(j00, j01, j10, j11, c: mi.Point2f) -> tuple[mi.Point2f, mi.Bool]:
    """J^-1 c by Cramer's rule, and whether J is invertible."""
    det = j00 * j11 - j01 * j10
    ok = (det != 0) & dr.isfinite(det)
    inv_det = dr.select(ok, dr.rcp(det), 0)
    return mi.Point2f((j11 * c.x - j01 * c.y) * inv_det, (j00 * c.y - j10 * c.x) * inv_det), ok


@dataclass
class _WalkProblem:
    """What the walk of a set of chains solves, one entry per chain: the moved end
    vertex x_k' (`target`) and the plane through it that the constraint lives in,
    normal to the chain's last segment (transported), so the segment crosses it
    near perpendicularly and C is defined and smooth even where the segment meets
    another surface first; and the film position the chain had at t."""

    chains: SpecularChains
    target: mi.Point3f
    plane_normal: mi.Vector3f
    tangent_u: mi.Vector3f
    tangent_v: mi.Vector3f
    sample_t: mi.Point2f

    @classmethod
    def build(cls, chains: SpecularChains, motion: ShapeMotion, sample_t: mi.Point2f) -> "_WalkProblem":
        plane_normal = motion.move_directions(chains.end_slot, chains.end_direction)
        tangent_u, tangent_v = mi.coordinate_system(plane_normal)
        problem = cls(chains, motion.move_points(chains.end_slot, chains.end_point), plane_normal, tangent_u,
                      tangent_v, sample_t)
        dr.eval(problem.target, problem.plane_normal, problem.tangent_u, problem.tangent_v)
        return problem

    def subset(self, index: mi.UInt32) -> "_WalkProblem":
        take = lambda v: dr.gather(type(v), v, index)  # noqa: E731
        return _WalkProblem(self.chains.subset(index), take(self.target), take(self.plane_normal),
                            take(self.tangent_u), take(self.tangent_v), take(self.sample_t))

    def constraint(self, scene, shapes, camera, at: mi.Point2f, active: mi.Bool):
        """C(at) = P'(crossing - x_k'), whether the chain is intact, its end-shape hit."""
        crossing, intact, end_hit = _retrace(scene, shapes, camera, self.chains, at, self.target, self.plane_normal,
                                             active)
        offset = crossing - self.target
        return mi.Point2f(dr.dot(offset, self.tangent_u), dr.dot(offset, self.tangent_v)), intact, end_hit


@dataclass
class _WalkState:
    """The walk of one chain per lane. `anchor` is the last accepted iterate (its
    chain intact) with its constraint `c` and |C|, the Jacobian estimate
    `jacobian` = dC/du there (row-major; `has_jacobian`: good for Broyden's update
    at the next step) and the Newton step J^-1 C; `scale` is the fraction of that
    step the next `candidate` takes. `fresh`: not evaluated yet; `budget`: the
    evaluations it may take; `tolerance`: the Newton step in pixels at which it
    converges; `result`, `valid`: the converged film position and whether there is
    one."""

    candidate: mi.Point2f
    anchor: mi.Point2f
    c: mi.Point2f
    c_norm: mi.Float
    j00: mi.Float
    j01: mi.Float
    j10: mi.Float
    j11: mi.Float
    has_jacobian: mi.Bool
    step: mi.Point2f
    scale: mi.Float
    anchored: mi.Bool
    fresh: mi.Bool
    evaluations: mi.UInt32
    budget: mi.UInt32
    tolerance: mi.Float
    done: mi.Bool
    valid: mi.Bool
    result: mi.Point2f

    @classmethod
    def start(cls, problem: _WalkProblem, motion: ShapeMotion, camera: PinholeCamera) -> "_WalkState":
        """Start from the chain of frame t transported: its first vertex, moved with
        its object, seen from the new camera."""
        chains, size = problem.chains, problem.chains.size
        start, in_front = camera.project(motion.move_points(chains.first_slot, chains.first_point))
        start = dr.select(in_front, start, problem.sample_t)
        zero = lambda kind: dr.zeros(kind, size)  # noqa: E731
        # Every field its own array: `update` scatters into them one by one.
        return cls(start, mi.Point2f(start), zero(mi.Point2f), dr.full(mi.Float, dr.inf, size),
                   *[zero(mi.Float) for _ in range(4)],
                   zero(mi.Bool), zero(mi.Point2f), dr.ones(mi.Float, size), zero(mi.Bool), dr.ones(mi.Bool, size),
                   zero(mi.UInt32), dr.full(mi.UInt32, NEWTON_ITERATIONS, size), dr.full(mi.Float, CONVERGED_PX, size),
                   zero(mi.Bool), zero(mi.Bool), mi.Point2f(problem.sample_t))

    def fields(self) -> tuple:
        return tuple(getattr(self, f.name) for f in dataclasses.fields(self))

    def subset(self, index: mi.UInt32) -> "_WalkState":
        return _WalkState(*[dr.gather(type(v), v, index) for v in self.fields()])

    def update(self, index: mi.UInt32, part: "_WalkState") -> None:
        for mine, theirs in zip(self.fields(), part.fields()):
            dr.scatter(mine, theirs, index)

    @property
    def jacobian(self):
        return self.j00, self.j01, self.j10, self.j11

    def seeded(self, candidate: mi.Point2f, jacobian, where: mi.Bool, tolerance: float, budget) -> "_WalkState":
        """Where `where`, start from `candidate` with a Jacobian known from a walk
        that solved a neighbouring problem (Broyden corrects it), converging at steps
        below `tolerance` pixels; `budget` evaluations everywhere."""
        j00, j01, j10, j11 = (dr.select(where, new, old) for new, old in zip(jacobian, self.jacobian))
        candidate = dr.select(where, candidate, self.candidate)
        return dataclasses.replace(
            self, candidate=candidate, anchor=mi.Point2f(candidate), j00=j00, j01=j01, j10=j10, j11=j11,
            has_jacobian=self.has_jacobian | where, tolerance=dr.select(where, tolerance, self.tolerance),
            budget=mi.UInt32(budget) + dr.zeros(mi.UInt32, dr.width(where)))


def _newton_iteration(scene, shapes, camera: PinholeCamera, problem: _WalkProblem, s: _WalkState) -> _WalkState:
    """One damped Newton step of every walking lane.

    C at the candidate; J from forward differences (two more chains, steps of
    JACOBIAN_STEP_PX) where the lane has none, else Broyden's rank-one update of
    the anchor's, J += (dC - J du) du^T / |du|^2. A candidate whose chain is intact
    and whose |C| decreased becomes the anchor and the damping relaxes (x2, up to
    the full step); otherwise the damping tightens from the same anchor (Dennis &
    Schnabel's backtracking: the minimiser of the parabola through f(0),
    f'(0) = -2 f(0) and f(scale) of f = |C|^2 / 2 along the Newton direction,
    kept within [scale/10, scale/2]; a quarter of the step where the chain broke).
    The next step keeps Broyden's J if it is shorter than BROYDEN_STEP_PX. A lane
    converges when the Newton step at an accepted anchor is below its tolerance
    (the step is applied) and the last segment really reaches x_k' (its hit on the
    end shape lies within VISIBLE_FOOTPRINTS pixel footprints, from J's columns:
    nothing in front); it gives up when damped below MIN_SCALE, when neither start
    is intact, when x_k' is hidden, or when its budget of evaluations is spent."""
    width, height = float(camera.crop_size[0]), float(camera.crop_size[1])
    h = (JACOBIAN_STEP_PX / width, JACOBIAN_STEP_PX / height)
    walking = ~s.done
    u = s.candidate
    c, intact, end_hit = problem.constraint(scene, shapes, camera, u, walking)
    differenced = walking & ~s.has_jacobian
    c_x, intact_x, _ = problem.constraint(scene, shapes, camera, u + mi.Point2f(h[0], 0), differenced)
    c_y, intact_y, _ = problem.constraint(scene, shapes, camera, u + mi.Point2f(0, h[1]), differenced)
    intact &= s.has_jacobian | (intact_x & intact_y)
    du, dc = u - s.anchor, c - s.c
    j00, j01, j10, j11 = s.jacobian
    r = mi.Point2f(dc.x - (j00 * du.x + j01 * du.y), dc.y - (j10 * du.x + j11 * du.y))
    weight = dr.select(~s.fresh & (dr.squared_norm(du) > 0), dr.rcp(dr.squared_norm(du)), 0)
    broyden = (j00 + r.x * du.x * weight, j01 + r.x * du.y * weight,
               j10 + r.y * du.x * weight, j11 + r.y * du.y * weight)
    finite = ((c_x.x - c.x) / h[0], (c_y.x - c.x) / h[1], (c_x.y - c.y) / h[0], (c_y.y - c.y) / h[1])
    jacobian = [dr.select(s.has_jacobian, b, f) for b, f in zip(broyden, finite)]
    step, invertible = _solve_2x2(*jacobian, c)
    c_norm = dr.norm(c)
    accept = walking & intact & invertible & (c_norm < s.c_norm)

    tried, f0, f1 = s.scale, 0.5 * dr.square(s.c_norm), 0.5 * dr.square(c_norm)
    parabola = f0 * dr.square(tried) / dr.maximum(f1 - f0 + 2 * f0 * tried, 1e-30)
    shrunk = dr.select(intact & dr.isfinite(f0), dr.clip(parabola, 0.1 * tried, 0.5 * tried), 0.25 * tried)
    scale = dr.select(accept, dr.minimum(2 * tried, 1.0), shrunk)
    anchor, anchor_step = dr.select(accept, u, s.anchor), dr.select(accept, step, s.step)
    anchored = s.anchored | accept
    pixels = lambda v: dr.norm(mi.Point2f(v.x * width, v.y * height))  # noqa: E731

    converged = accept & (pixels(step) < s.tolerance)
    footprint = dr.maximum(dr.sqrt(dr.square(jacobian[0]) + dr.square(jacobian[2])) / width,
                           dr.sqrt(dr.square(jacobian[1]) + dr.square(jacobian[3])) / height)
    visible = dr.norm(end_hit - problem.target) < VISIBLE_FOOTPRINTS * footprint
    evaluations = s.evaluations + 1
    # Where the transported start is broken, try the position the chain had at t.
    gives_up = dr.select(anchored, scale < MIN_SCALE, ~s.fresh) | (converged & ~visible)
    gives_up |= ~converged & (evaluations >= s.budget)
    kept = [dr.select(accept, new, old) for new, old in zip(jacobian, s.jacobian)]
    next_state = _WalkState(
        candidate=dr.select(anchored, anchor - scale * anchor_step, problem.sample_t), anchor=anchor,
        c=dr.select(accept, c, s.c), c_norm=dr.select(accept, c_norm, s.c_norm), j00=kept[0], j01=kept[1],
        j10=kept[2], j11=kept[3], has_jacobian=accept & (pixels(scale * anchor_step) < BROYDEN_STEP_PX),
        step=anchor_step, scale=scale, anchored=anchored, fresh=dr.zeros(mi.Bool, dr.width(u)),
        evaluations=evaluations, budget=s.budget, tolerance=s.tolerance, done=converged | gives_up,
        valid=converged & visible, result=dr.select(converged, u - step, s.result))
    return _WalkState(*[dr.select(walking, new, old) for new, old in zip(next_state.fields(), s.fields())])


def _walk(scene, shapes, camera: PinholeCamera, problem: _WalkProblem, state: _WalkState) -> _WalkState:
    """Newton iterations until every lane is done: a Dr.Jit symbolic loop, so the
    iteration is traced once and runs as one kernel, each lane for as many
    iterations as it needs."""
    if problem.chains.size == 0:
        return state
    final = dr.while_loop(
        state.fields(), lambda *fields: ~_WalkState(*fields).done,
        lambda *fields: _newton_iteration(scene, shapes, camera, problem, _WalkState(*fields)).fields(),
        label="manifold walk")
    state = _WalkState(*final)
    dr.eval(state.fields())
    return state


def specular_motion(
    scene, shapes: ShapeTable, samples: PrimarySamples, chains: SpecularChains, motion: ShapeMotion,
    camera: PinholeCamera, opposite: _WalkState | None = None,
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], _WalkState | None]:
    """Path-space motion of every chain to the neighbour frame (the manifold walk of
    the module docstring), per kind: {"R": (motion, valid), "T": ...}, and the final
    walk state, to seed the walk to the other neighbour (`opposite`). The scene must
    be set to the neighbour frame.

    One chain per block of pixels and chain signature walks first
    (`SpecularChains.representatives`); the block's other chains through the same
    shapes then start from its solution, shifted by their offset from it, with its
    Jacobian: they start within the change of the motion across the block of the
    solution, so a Newton step below JOINED_STEP_PX leaves an error of the order of
    its square or of the Jacobian's error times it (hundredths of a pixel), and that
    step also verifies each of them (the chain and occlusion can differ within a
    block). They get JOINED_EVALUATIONS evaluations, or the full budget where their
    leader failed. Where the `opposite` walk converged, a chain starts from the
    mirrored solution (for motion smooth in time the image moves back as far as it
    moves on) with that walk's Jacobian."""
    if chains.size == 0:
        empty = samples.per_pixel(dr.zeros(mi.Point2f, 1), mi.Bool(False), dr.zeros(mi.UInt32, 1))
        return {"R": empty, "T": empty}, None
    sample_t = dr.gather(mi.Point2f, samples.sample, chains.lane)
    problem = _WalkProblem.build(chains, motion, sample_t)
    state = _WalkState.start(problem, motion, camera)
    if opposite is not None:
        state = state.seeded(2 * sample_t - opposite.result, opposite.jacobian, opposite.valid, CONVERGED_PX,
                             NEWTON_ITERATIONS)
    everything = dr.arange(mi.UInt32, chains.size)
    first = chains.representatives(samples.width, samples.height, samples.spp)
    leaders = dr.compress(first == everything)
    state.update(leaders, _walk(scene, shapes, camera, problem.subset(leaders), state.subset(leaders)))
    dependents = dr.compress(first != everything)
    if dr.width(dependents):
        led_by = dr.gather(mi.UInt32, first, dependents)
        leader = state.subset(led_by)
        shifted = dr.gather(mi.Point2f, sample_t, dependents) + leader.result - dr.gather(mi.Point2f, sample_t, led_by)
        own = state.subset(dependents).seeded(shifted, leader.jacobian, leader.valid, JOINED_STEP_PX,
                                              dr.select(leader.valid, JOINED_EVALUATIONS, NEWTON_ITERATIONS))
        state.update(dependents, _walk(scene, shapes, camera, problem.subset(dependents), own))
    motion_px = camera.to_pixels(state.result - sample_t)
    return {
        "R": samples.per_pixel(motion_px, state.valid & chains.reflection, chains.lane),
        "T": samples.per_pixel(motion_px, state.valid & ~chains.reflection, chains.lane),
    }, state


# ---------------------------------------------------------------------------- the layers


def _frame_range(frames: int | range) -> range:
    frames = range(frames) if isinstance(frames, int) else frames
    if not isinstance(frames, range) or frames.step != 1 or len(frames) == 0:
        raise ValueError(f"frames must be a frame count or a non-empty range with step 1; got {frames!r}")
    return frames


def motion_layers(
    loaded,
    animation,
    t: int,
    frames: int | range,
    components: list[str],
    specular_components: dict[str, str],
    *,
    spp: int = 4,
    seed: int = 0,
    timings: dict[str, float] | None = None,
) -> dict[str, np.ndarray]:
    """The motion layers of frame t: for each name in `components` (primary-hit
    motion) and in `specular_components` (name -> "R" or "T": path-space motion of
    that kind's chains), `<c>.motion`, `<c>.motion_prev` (H,W,2) and
    `<c>.motion_valid`, `<c>.motion_prev_valid` (H,W,1), float32.

    `frames` is the job's frame range (or its count, frames 0..n-1): the neighbours
    outside it have zero motion and valid 0; a single-frame job has no motion layers.
    The scene is left set to frame t. `timings`, if given, receives wall seconds per
    part (for `pathfarm bench render`): `primary_s` (the primary samples and their
    motion), `specular_s` (recording the chains, the walks and the scene updates they
    need), `total_s`."""
    started = time.perf_counter()
    frames = _frame_range(frames)
    if t not in frames:
        raise ValueError(f"frame {t} is outside the job's frames {frames.start}:{frames.stop}")
    for name, kind in specular_components.items():
        if kind not in KINDS:
            raise ValueError(f"specular component {name!r}: kind must be one of {KINDS}, got {kind!r}")
    primary_names = [c for c in components if c not in specular_components]
    if len(frames) == 1 or not (primary_names or specular_components):
        return {}

    clock = time.perf_counter()
    loaded.set_frame(animation, t)
    scene = loaded.scene
    sensor = scene.sensors()[0]
    shapes = ShapeTable.build(scene)
    samples = PrimarySamples.trace(scene, shapes, spp, seed)
    spent = {"primary_s": time.perf_counter() - clock, "specular_s": 0.0}
    chains = None
    if specular_components:
        clock = time.perf_counter()
        chains = SpecularChains.record(scene, shapes, samples, specular_components.values())
        spent["specular_s"] += time.perf_counter() - clock
    layers: dict[str, np.ndarray] = {}
    zero_motion = np.zeros((samples.height, samples.width, 2), np.float32)
    zero_valid = np.zeros((samples.height, samples.width, 1), np.float32)
    last_walk = None
    neighbours = ((t + 1, ".motion", ".motion_valid"), (t - 1, ".motion_prev", ".motion_prev_valid"))
    for neighbour, motion_name, valid_name in neighbours:
        if neighbour not in frames:
            for name in [*primary_names, *specular_components]:
                layers[name + motion_name], layers[name + valid_name] = zero_motion, zero_valid
            continue
        clock = time.perf_counter()
        motion = ShapeMotion(shape_deltas(loaded, animation, t, neighbour))
        camera = PinholeCamera.from_sensor(sensor, loaded.sensor_to_world(animation, neighbour))
        if primary_names:
            vectors, valid = primary_motion(samples, motion, camera)
            for name in primary_names:
                layers[name + motion_name], layers[name + valid_name] = vectors, valid
        spent["primary_s"] += time.perf_counter() - clock
        if specular_components:
            clock = time.perf_counter()
            loaded.set_frame(animation, neighbour)
            by_kind, last_walk = specular_motion(scene, shapes, samples, chains, motion, camera, last_walk)
            for name, kind in specular_components.items():
                layers[name + motion_name], layers[name + valid_name] = by_kind[kind]
            spent["specular_s"] += time.perf_counter() - clock
    if specular_components:  # the walks moved the scene to a neighbour (one is in the job's frames)
        clock = time.perf_counter()
        loaded.set_frame(animation, t)
        spent["specular_s"] += time.perf_counter() - clock
    if timings is not None:
        timings.update(spent, total_s=time.perf_counter() - started)
    return layers


def motion_cost(loaded, animation, t: int, frames: int | range, components: list[str],
                specular_components: dict[str, str], *, spp: int = 4, repeats: int = 3) -> dict[str, float]:
    """What `motion_layers` costs for frame t, for `pathfarm bench render` (which
    renders the same frame with and without motion): the wall seconds `primary_s`,
    `specular_s`, `total_s` of its `timings` and the process CPU seconds `cpu_s`
    (steadier than wall time on a shared machine), each the minimum over `repeats`
    runs after one that compiles the kernels."""
    if repeats < 1:
        raise ValueError(f"repeats must be at least 1; got {repeats}")
    best: dict[str, float] = {}
    for run in range(repeats + 1):
        timings: dict[str, float] = {}
        cpu = time.process_time()
        motion_layers(loaded, animation, t, frames, components, specular_components, spp=spp, timings=timings)
        dr.sync_thread()
        timings["cpu_s"] = time.process_time() - cpu
        if run:
            best = {key: min(value, best.get(key, value)) for key, value in timings.items()}
    return best
