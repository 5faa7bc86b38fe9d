from __future__ import annotations  # Delayed parsing of type annotations

import drjit as dr
import mitsuba as mi

from .common import HeightFieldIntegrator


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (exponent 2) weight of a sample drawn with density ``pdf_a``.

    Zero where the weight is not finite: densities of ~1e20 (a light sampled from its own
    surface) square to infinity, and inf / inf must not become a NaN pixel.
    """
    a2 = dr.square(pdf_a)
    weight = a2 / dr.fma(pdf_b, pdf_b, a2)
    return dr.detach(dr.select(dr.isfinite(weight), weight, 0), True)


class HeightFieldPathIntegrator(HeightFieldIntegrator):
    r"""
    .. _integrator-hf_path:

    Path tracer that sees height fields (:monosp:`hf_path`)
    --------------------------------------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path depth in the output image (-1 means no limit). 1 renders only
         directly visible emitters, 2 direct illumination, and so on. (Default: -1, as
         Mitsuba's ``path``)

     * - rr_depth
       - |int|
       - Depth from which Russian roulette may stop paths. (Default: 5)

     * - hide_emitters
       - |bool|
       - Hide directly visible environment emitters. (Default: |false|)

    Unidirectional path tracing with next-event estimation, multiple importance sampling
    (power heuristic) and Russian roulette, following Mitsuba's ``path`` integrator,
    except that every ray is intersected with Mitsuba's scene *and* with every
    ``heightfield`` shape (:class:`mi_heightfield.scene.SceneGeometry`), keeping the
    nearest hit, and shadow rays are blocked by either. Mitsuba 3.9.1's own integrators
    cannot see height fields. On scenes without height fields it computes what ``path``
    computes.

    The kernel is specialised for the scene: without shapes other than height fields it
    never queries Embree, without emitters it skips emitter sampling, and height fields
    only build minimum bounds when rays can reach them from below.

    .. tabs::

        .. code-tab:: python

            'type': 'hf_path',
            'max_depth': 8
    """

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        max_depth = props.get('max_depth', -1)  # as Mitsuba's path: no limit
        if max_depth < 0 and max_depth != -1:
            raise ValueError("hf_path: 'max_depth' must be -1 (unlimited) or >= 0")
        self.max_depth = mi.UInt32(max_depth if max_depth != -1 else 0xffffffff)
        rr_depth = props.get('rr_depth', 5)
        if rr_depth <= 0:
            raise ValueError("hf_path: 'rr_depth' must be > 0")
        self.rr_depth = mi.UInt32(rr_depth)
        self.hide_emitters = props.get('hide_emitters', False)


    @dr.syntax
    def sample(self, scene, sampler, ray, medium=None, active=True):
        if dr.hint(self.max_depth[0] == 0, mode='scalar'):
            return mi.Spectrum(0), mi.Bool(False), []
        geometry = self.geometry(scene)
        sample_emitters = geometry.features.emitters
        bsdf_ctx = mi.BSDFContext()

        ray = mi.Ray3f(ray)
        depth = mi.UInt32(0)
        L = mi.Spectrum(0)
        β = mi.Spectrum(1)
        η = mi.Float(1)
        active = mi.Bool(active)
        si_prev = dr.zeros(mi.SurfaceInteraction3f)
        bsdf_pdf_prev = mi.Float(1.0)
        bsdf_delta_prev = mi.Bool(True)
        valid_ray = mi.Bool((not self.hide_emitters) and scene.environment() is not None)

        while dr.hint(active, label="hf_path"):
            si = geometry.ray_intersect(ray, active)
            bsdf = si.bsdf(ray)
            active_next = mi.Bool(active)

            # ---------------------- Direct emission ----------------------
            if dr.hint(self.hide_emitters, mode='scalar'):
                active_next &= ~((depth == 0) & ~si.is_valid())
            if dr.hint(sample_emitters, mode='scalar'):
                ds = mi.DirectionSample3f(scene, si=si, ref=si_prev)
                mis = mis_weight(bsdf_pdf_prev,
                                 scene.pdf_emitter_direction(si_prev, ds, ~bsdf_delta_prev))
                L += β * mis * ds.emitter.eval(si, active_next)

            # ---------------------- Emitter sampling ----------------------
            active_next &= (depth + 1 < self.max_depth) & si.is_valid()
            valid_ray |= active & si.is_valid() & ~mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
            if dr.hint(sample_emitters, mode='scalar'):
                active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                ds, em_weight = scene.sample_emitter_direction(si, sampler.next_2d(), False,
                                                               active_em)
                active_em &= ds.pdf != 0.0
                active_em &= ~geometry.ray_test(si.spawn_ray_to(ds.p), active_em)
                wo = si.to_local(ds.d)
                bsdf_value_em, bsdf_pdf_em = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em)
                mis_em = dr.select(ds.delta, 1, mis_weight(ds.pdf, bsdf_pdf_em))
                L += dr.select(active_em, β * mis_em * bsdf_value_em * em_weight, 0)

            # ----------------------- BSDF sampling -----------------------
            bsdf_sample, bsdf_weight = bsdf.sample(bsdf_ctx, si, sampler.next_1d(),
                                                   sampler.next_2d(), active_next)
            ray = si.spawn_ray(si.to_world(bsdf_sample.wo))
            η *= bsdf_sample.eta
            β *= bsdf_weight
            si_prev = si
            bsdf_pdf_prev = bsdf_sample.pdf
            bsdf_delta_prev = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)

            # -------------------- Stopping criterion ---------------------
            depth[si.is_valid()] += 1
            β_max = dr.max(mi.unpolarized_spectrum(β))
            active_next &= β_max != 0
            rr_prob = dr.minimum(β_max * dr.square(η), 0.95)
            rr_active = depth >= self.rr_depth
            β[rr_active] *= dr.rcp(rr_prob)
            rr_continue = sampler.next_1d() < rr_prob
            active_next &= ~rr_active | rr_continue
            active = active_next

        return L, valid_ray, []

    def aov_names(self):
        return []

    def to_string(self):
        return (f"HeightFieldPathIntegrator[max_depth={self.max_depth[0]}, "
                f"rr_depth={self.rr_depth[0]}, hide_emitters={self.hide_emitters}]")


def register():
    mi.register_integrator('hf_path', lambda props: HeightFieldPathIntegrator(props))
