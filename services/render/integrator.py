"""The FSM path tracer: Mitsuba's `path` integrator (next-event estimation and
multiple importance sampling, the same max_depth / rr_depth semantics) that in the
same pass splits every contribution into light-path components (seed-notes §1).

Each lane carries the state of one deterministic automaton (services/render/lpe.py,
compiled once per job). Sampling a BSDF lobe emits that lobe's symbol (D, R or T,
services/render/lobes.py) and moves the state by one gather from the transition
table; a contribution that reaches a light, by hitting an emitter or by next-event
estimation, belongs to the component `emit[state]`. Next-event estimation splits the
BSDF value by lobe when a BSDF has several non-delta lobes (a rough coating over a
diffuse base feeds both `ER...` and `ED...`), so each lobe's share follows its own
symbol. BSDF sampling is split less exactly: the state moves by the sampled lobe's
symbol, but the throughput takes Mitsuba's weight for the whole BSDF (f/p, all lobes),
so where a BSDF picks its lobes in other proportions than their values at the sampled
direction (a rough coating, a blend) some of the light found by BSDF sampling goes to
the other lobe's component. The sum over components stays unbiased; smooth coatings
(`plastic`, the built-ins') and single-lobe BSDFs are split exactly.

The AOVs are, per component, the sample mean and the sample second moment (the
per-pixel variance of the mean follows from both, given a box reconstruction
filter), the albedo of the primary hit (to factor the diffuse components into
albedo × irradiance) and the features of the first non-specular vertex.

The primary albedo is the diffuse reflectance of a primary hit whose BSDF has a lobe
classed D, and 0 at any other (glass, a mirror, a glossy metal classed R, the sky):
no diffuse component has paths there, and the filter multiplies the diffuse
components' filtered irradiance back by this albedo (filter/stage.py), so 0 keeps
what the neighbours lend a pixel from showing. `PrimaryPassIntegrator` traces the
same albedo, and the emitter seen directly, with primary rays alone.
"""
from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from services.mitsuba_env import mitsuba
from services.render.lobes import NULL, SYMBOL_IDS, LobeTable
from services.render.lpe import ComponentAutomaton
from services.store.exr import channel_letters

mi = mitsuba()

PLUGIN_NAME = "pathfarm_fsm"
PRIMARY_PASS_PLUGIN_NAME = "pathfarm_primary_pass"

# Features of the first non-specular vertex (DESIGN.md "Frame file"), with channels.
FEATURES = (("albedo", 3), ("normal", 3), ("position", 3), ("depth", 1), ("visibility", 1))
PRIMARY_ALBEDO = "primary_albedo"
PRIMARY_EMISSION = "primary_emission"  # written by the render stage, from PrimaryPassIntegrator
SECOND_MOMENT = ".sq"


@dataclass(frozen=True)
class RenderPlan:
    """What one job's integrator computes: which components, which of them are
    diffuse (carry albedo × irradiance), and the lobe classification of the scene."""

    automaton: ComponentAutomaton
    lobes: LobeTable
    components: tuple[str, ...]
    diffuse_components: tuple[str, ...]

    def aov_layers(self) -> list[tuple[str, int]]:
        """(layer, channels) in AOV order: component means, their second moments,
        the primary albedo if any component is diffuse, features and theirs."""
        layers = [(c, 3) for c in self.components]
        layers += [(c + SECOND_MOMENT, 3) for c in self.components]
        if self.diffuse_components:
            layers.append((PRIMARY_ALBEDO, 3))
        layers += list(FEATURES)
        layers += [(name + SECOND_MOMENT, n) for name, n in FEATURES]
        return layers


def _primary_intersection(integrator, scene, ray, active):
    """The first intersection of the camera ray, and the distance to it already
    travelled (the depth feature counts from the camera): hidden area emitters are
    seen through, as in `path`."""
    path_length = mi.Float(0)
    pi = scene.ray_intersect_preliminary(ray, coherent=True, active=active)
    if dr.hint(integrator.hide_emitters, mode="scalar"):
        skip = pi.is_valid() & (pi.shape.emitter() != None) & active  # noqa: E711 (Dr.Jit pointer test)
        si_skip = pi.compute_surface_interaction(ray, mi.RayFlags.Minimal, skip)
        pi[skip] = integrator.skip_area_emitters(scene, si_skip.spawn_ray(ray.d), True, skip)
        path_length[skip] = si_skip.t
    return pi, path_length


def _mis_weight(pdf_a, pdf_b):
    """Power heuristic, as Mitsuba's own integrators use it."""
    a2, b2 = dr.square(pdf_a), dr.square(pdf_b)
    w = a2 / (a2 + b2)
    return dr.select(dr.isfinite(w), w, 0)


class FSMIntegrator(mi.SamplingIntegrator):
    def __init__(self, props: mi.Properties):
        super().__init__(props)
        max_depth = props.get("max_depth", -1)
        if max_depth < 0 and max_depth != -1:
            raise ValueError('"max_depth" must be -1 (infinite) or a value >= 0')
        self.max_depth = max_depth if max_depth != -1 else 0xFFFFFFFF
        self.rr_depth = props.get("rr_depth", 5)
        if self.rr_depth <= 0:
            raise ValueError('"rr_depth" must be greater than zero')
        self.plan: RenderPlan | None = None
        self._tables = None

    def configure(self, plan: RenderPlan) -> None:
        """Set the job's components and the scene's lobes (changes the AOV list)."""
        self.plan = plan
        a, lobes = plan.automaton, plan.lobes
        self._tables = (
            mi.UInt32(a.transition.astype(np.uint32).ravel()),
            mi.UInt32(a.emit.astype(np.uint32)),
            mi.UInt32(lobes.symbol),
            mi.UInt32(lobes.has_diffuse),
            mi.UInt32(lobes.glossy_as_diffuse),
            mi.UInt32(lobes.smooth_symbol),
            mi.UInt32(lobes.by_component),
        )

    def _loop_constants(self, scene) -> tuple[int, int, int, bool, bool]:
        plan = self.plan
        if plan is None:  # Mitsuba sizes the film from aov_names(), before sample() could make one
            raise RuntimeError(f"{PLUGIN_NAME} renders the components of a RenderPlan: configure() it first "
                               "(render.stage.prepare_scene does)")
        return (plan.automaton.start, len(plan.components), plan.lobes.lobes,
                plan.lobes.several_smooth_lobes, bool(plan.diffuse_components))

    def aov_names(self):
        if self.plan is None:
            return []
        return [f"{layer}.{letter}" for layer, n in self.plan.aov_layers() for letter in channel_letters(layer, n)]

    def to_string(self):
        return f"FSMIntegrator[max_depth={self.max_depth}, rr_depth={self.rr_depth}]"

    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        # Plain values only: Dr.Jit would take a dataclass read in the loop for loop state
        start, n_components, n_lobes, split_nee_by_lobe, want_primary_albedo = self._loop_constants(scene)
        (transition, emit, lobe_symbol, lobe_has_diffuse, glossy_as_diffuse, smooth_symbol,
         lobe_by_component) = self._tables
        bsdf_ctx = mi.BSDFContext()

        # --------------------- Configure loop state ----------------------
        ray = mi.Ray3f(ray)
        depth = mi.UInt32(0)
        β = mi.Spectrum(1)
        η = mi.Float(1)
        active = mi.Bool(active) & (self.max_depth != 0)  # max_depth 0 renders black, as in `path`
        state = mi.UInt32(start)                     # automaton state after E
        L_c = [mi.Spectrum(0) for _ in range(n_components)]  # radiance per component

        # Previous vertex, for MIS of emitters hit by BSDF sampling
        prev_si = dr.zeros(mi.SurfaceInteraction3f)
        prev_bsdf_pdf = mi.Float(1.0)
        prev_bsdf_delta = mi.Bool(True)

        # Features of the first non-specular vertex, and the primary hit's albedo
        feature_found = mi.Bool(False)
        f_albedo = mi.Color3f(0)
        f_normal = mi.Vector3f(0)
        f_position = mi.Point3f(0)
        f_depth = mi.Float(0)
        f_visibility = mi.Float(0)
        primary_albedo = mi.Color3f(0)
        seen_through = mi.Bool(True)  # every vertex so far a null one (a mask, a thin glass passed straight)

        pi, path_length = _primary_intersection(self, scene, ray, active)

        while dr.hint(active, max_iterations=self.max_depth, label="pathfarm FSM path tracer"):
            si = pi.compute_surface_interaction(ray, ray_flags=mi.RayFlags.All)
            bsdf = si.bsdf(ray)
            bsdf_rid = dr.reinterpret_array(mi.UInt32, bsdf)

            # -------- 1. Emitter hit: the path reads L in its current state --------
            visible = mi.Bool(active)
            if dr.hint(self.hide_emitters, mode="scalar"):
                visible &= ~(seen_through & ~si.is_valid())  # hidden environment, through null surfaces too
            ds = mi.DirectionSample3f(scene, si=si, ref=prev_si)
            em_pdf = scene.pdf_emitter_direction(prev_si, ds, ~prev_bsdf_delta)
            mis_bsdf = _mis_weight(prev_bsdf_pdf, em_pdf)
            Le = β * mis_bsdf * ds.emitter.eval(si, visible & (prev_bsdf_pdf > 0))
            hit_component = dr.gather(mi.UInt32, emit, state, active)
            L_c = _route(L_c, Le, hit_component)

            # -------- 2. Features of the first non-specular vertex -----------------
            path_length += dr.select(si.is_valid(), si.t, 0)
            non_specular = dr.gather(mi.UInt32, lobe_has_diffuse, bsdf_rid, active & si.is_valid()) != 0
            record = active & ~feature_found & (non_specular | ~si.is_valid())
            record_valid = record & si.is_valid()
            # One albedo evaluation serves both the primary hit and the feature vertex
            first_hit = active & (depth == 0) & si.is_valid() & non_specular
            albedo = bsdf.eval_diffuse_reflectance(si, record_valid | first_hit)
            if dr.hint(want_primary_albedo, mode="scalar"):
                primary_albedo[first_hit] = albedo
            f_albedo[record_valid] = albedo
            f_normal[record_valid] = si.sh_frame.n
            f_position[record_valid] = si.p
            f_depth[record_valid] = path_length
            feature_found |= record

            # Should we continue tracing to reach one more vertex?
            active_next = active & (depth + 1 < self.max_depth) & si.is_valid()

            # -------- 3. Next-event estimation: L read after this vertex's lobe ----
            active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
            ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), True, active_em)
            active_em &= ds.pdf != 0.0
            wo = si.to_local(ds.d)
            # One BSDF call evaluates towards the light and samples the next
            # direction, as `path` does.
            sample_1, sample_2 = sampler.next_1d(), sampler.next_2d()
            bsdf_value_em, bsdf_pdf_em, bsdf_sample, bsdf_weight = bsdf.eval_pdf_sample(
                bsdf_ctx, si, wo, sample_1, sample_2, active_next)
            mis_em = dr.select(ds.delta, 1, _mis_weight(ds.pdf, bsdf_pdf_em))
            weight_em = β * mis_em * em_weight
            if dr.hint(split_nee_by_lobe, mode="scalar"):
                # Split by lobe: each lobe's share follows its own symbol. A BSDF whose
                # eval ignores the lobe asked for gives its whole value by its first
                # smooth lobe's symbol: the colour stays right, the split does not.
                by_lobe = active_em & (dr.gather(mi.UInt32, lobe_by_component, bsdf_rid, active_em) != 0)
                for k in range(n_lobes):
                    lobe_ctx = mi.BSDFContext()
                    lobe_ctx.component = k
                    lobe_value = bsdf.eval(lobe_ctx, si, wo, by_lobe)
                    lobe_sym = dr.gather(mi.UInt32, lobe_symbol, bsdf_rid * n_lobes + k, by_lobe)
                    L_c = _route(L_c, dr.select(by_lobe, weight_em * lobe_value, 0),
                                 _nee_component(transition, emit, state, lobe_sym, by_lobe))
                whole = active_em & ~by_lobe
                lobe_sym = dr.gather(mi.UInt32, smooth_symbol, bsdf_rid, whole)
                L_c = _route(L_c, dr.select(whole, weight_em * bsdf_value_em, 0),
                             _nee_component(transition, emit, state, lobe_sym, whole))
            else:
                lobe_sym = dr.gather(mi.UInt32, smooth_symbol, bsdf_rid, active_em)
                L_c = _route(L_c, dr.select(active_em, weight_em * bsdf_value_em, 0),
                             _nee_component(transition, emit, state, lobe_sym, active_em))
            f_visibility[record_valid] = dr.select(active_em & (dr.max(em_weight) > 0), 1.0, 0.0)

            # -------- 4. BSDF sampling: the sampled lobe's symbol moves the state --
            sampled_sym = _sampled_symbol(bsdf_sample.sampled_type,
                                          dr.gather(mi.UInt32, glossy_as_diffuse, bsdf_rid, active_next) != 0)
            moved = active_next & (sampled_sym != NULL)
            state[moved] = dr.gather(mi.UInt32, transition, state * 3 + sampled_sym, moved)

            # ---- Update loop variables based on current interaction -----
            ray = si.spawn_ray(si.to_world(bsdf_sample.wo))
            η *= bsdf_sample.eta
            β *= bsdf_weight
            prev_si = dr.detach(si, True)
            prev_bsdf_pdf = bsdf_sample.pdf
            prev_bsdf_delta = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)
            seen_through &= mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Null)
            # `path` counts the vertex before its roulette test (prb_basic after it)
            depth[si.is_valid()] += 1

            # -------------------- Stopping criterion ---------------------
            β_max = dr.max(β)
            active_next &= β_max != 0
            # Russian roulette (cancels η² to compare unitless throughput), as in `path`
            rr_prob = dr.minimum(β_max * η**2, 0.95)
            rr_active = depth >= self.rr_depth
            β[rr_active] *= dr.rcp(rr_prob)
            rr_continue = sampler.next_1d() < rr_prob
            active_next &= ~rr_active | rr_continue

            # ----------------- Find the next interaction -----------------
            pi = scene.ray_intersect_preliminary(ray, coherent=False, active=active_next)
            active = active_next

        # ----------------------------- AOVs -----------------------------
        primary = [primary_albedo] if want_primary_albedo else []
        features = [f_albedo, f_normal, f_position, f_depth, f_visibility]
        return _sum(L_c), mi.Bool(True), _aov_channels(L_c, primary, features)


def _sampled_symbol(sampled_type, glossy_as_diffuse):
    """The symbol of a sampled event from its flags, as `lobes.symbol_of_flags` gives a
    lobe's. Not from `sampled_component`: principled numbers its lobes 0-3 whichever it
    has, and that index read past the scene's lobe table (a crash, now and then)."""
    def has(flag):
        return mi.has_flag(sampled_type, flag)

    specular = dr.select(has(mi.BSDFFlags.Transmission), mi.UInt32(SYMBOL_IDS["T"]), mi.UInt32(SYMBOL_IDS["R"]))
    diffuse = has(mi.BSDFFlags.Diffuse) | (has(mi.BSDFFlags.Glossy) & glossy_as_diffuse)
    return dr.select(has(mi.BSDFFlags.Null), NULL, dr.select(diffuse, SYMBOL_IDS["D"], specular))


def _nee_component(transition, emit, state, lobe_sym, active):
    """Component of a path that goes through a lobe with symbol `lobe_sym`, then L."""
    after = dr.select(lobe_sym == NULL, state, dr.gather(mi.UInt32, transition, state * 3 + lobe_sym, active))
    return dr.gather(mi.UInt32, emit, after, active)


def _sum(values):
    total = values[0]
    for value in values[1:]:
        total = total + value
    return total


def _channels(values) -> list:
    """Flatten vectors and scalars into one Float per channel."""
    out = []
    for value in values:
        out += [value[i] for i in range(3)] if dr.size_v(value) == 3 else [value]
    return out


def _aov_channels(L_c, primary, features) -> list:
    """The AOVs in RenderPlan.aov_layers order."""
    means = _channels(L_c)
    feature_means = _channels(features)
    return (means + [x * x for x in means] + _channels(primary)
            + feature_means + [x * x for x in feature_means])


def _route(L_c, contribution, component):
    return [L + dr.select(component == c, contribution, 0) for c, L in enumerate(L_c)]


class PrimaryPassIntegrator(mi.SamplingIntegrator):
    """What a primary ray alone finds, for the render's primary pass: the FSM
    integrator's `primary_albedo` (the diffuse reflectance of a first hit whose BSDF
    has a lobe classed D, else 0; Mitsuba's `aov` integrator knows no such class and
    gave a glossy metal its lobe's value at normal incidence, a diffuse albedo where
    no diffuse light is), and the emitter it sees (the `EL` paths: the same emitter
    the FSM integrator's first vertex reads, with the same visibility), as AOVs
    `albedo` and `emission`."""

    AOVS = ("albedo", "emission")

    def __init__(self, props: mi.Properties):
        super().__init__(props)
        self._has_diffuse = None

    def configure(self, lobes: LobeTable) -> None:
        self._has_diffuse = mi.UInt32(lobes.has_diffuse)

    def aov_names(self):
        return [f"{name}.{letter}" for name in self.AOVS for letter in "RGB"]

    def to_string(self):
        return "PrimaryPassIntegrator[]"

    def sample(self, scene, sampler, ray, medium=None, active=True):
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        pi, _ = _primary_intersection(self, scene, ray, active)
        si = pi.compute_surface_interaction(ray, ray_flags=mi.RayFlags.All)
        bsdf = si.bsdf(ray)
        hit = active & si.is_valid()
        diffuse = hit & (dr.gather(mi.UInt32, self._has_diffuse, dr.reinterpret_array(mi.UInt32, bsdf), hit) != 0)
        albedo = dr.select(diffuse, bsdf.eval_diffuse_reflectance(si, diffuse), 0)
        visible = mi.Bool(active)
        if dr.hint(self.hide_emitters, mode="scalar"):
            visible &= si.is_valid()  # a hidden environment
        emitted = si.emitter(scene).eval(si, visible)
        return emitted, hit, _channels([albedo, emitted])


def register() -> None:
    """Make `pathfarm_fsm` and `pathfarm_primary_pass` loadable by name (idempotent)."""
    if not getattr(register, "done", False):
        mi.register_integrator(PLUGIN_NAME, lambda props: FSMIntegrator(props))
        mi.register_integrator(PRIMARY_PASS_PLUGIN_NAME, lambda props: PrimaryPassIntegrator(props))
        register.done = True


register()
