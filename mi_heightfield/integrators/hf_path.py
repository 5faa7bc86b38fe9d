from __future__ import annotations  # Delayed parsing of type annotations

import drjit as dr
import mitsuba as mi

from .common import HeightFieldIntegrator
from .sampling import (emission_weight, next_event_weight, russian_roulette,
                       sample_emitter)
from ..scene import scene_media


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
    never queries Embree, and without emitters it skips emitter sampling. The BSDF is
    evaluated for an emitter sample before its shadow ray is traced, and a sample it
    gives no value (a light below an opaque surface's horizon) traces none: the same
    image as ``path``, which traces them all, and frames 4-11% faster on terrain. As in
    ``path``, the camera rays are intersected before the loop, where Embree can be told they
    are coherent (1.11x faster frames of a terrain mesh). The image is rendered by the
    package's render loop (:mod:`mi_heightfield.integrators.render`): Mitsuba's, with the
    same samples, but splatting them without coalescing, 1.07-1.10x faster on this backend.

    Participating media (on shapes, height fields or the sensor) are ignored, as by
    Mitsuba's ``path``; the first time the integrator sees such a scene it logs a warning
    naming them and ``hf_volpath``, which renders them.

    .. tabs::

        .. code-tab:: python

            'type': 'hf_path',
            'max_depth': 8
    """

    #: The plugin's name, in messages.
    name = 'hf_path'

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        max_depth = props.get('max_depth', -1)  # as Mitsuba's path: no limit
        if max_depth < 0 and max_depth != -1:
            raise ValueError(f"{self.name}: 'max_depth' must be -1 (unlimited) or >= 0")
        self.max_depth = mi.UInt32(max_depth if max_depth != -1 else 0xffffffff)
        rr_depth = props.get('rr_depth', 5)
        if rr_depth <= 0:
            raise ValueError(f"{self.name}: 'rr_depth' must be > 0")
        self.rr_depth = mi.UInt32(rr_depth)
        self.hide_emitters = props.get('hide_emitters', False)

    def prepare(self, geometry):
        """Warn once per scene that participating media are ignored (see the class
        docstring)."""
        media = scene_media(geometry.scene)
        if media:
            mi.Log(mi.LogLevel.Warn,
                   f"{self.name} ignores participating media, but the scene has "
                   f"{', '.join(place for place, _ in media)}: they render as if absent (as "
                   f"with Mitsuba's 'path'); use 'hf_volpath' (Mitsuba's 'volpath') for them")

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
        # The camera rays are intersected before the loop, where Embree can be told they
        # are coherent; the loop intersects each next ray at its end.
        si = geometry.ray_intersect(ray, active, coherent=True)

        while dr.hint(active, label="hf_path"):
            bsdf = si.bsdf(ray)
            active_next = mi.Bool(active)

            # ---------------------- Direct emission ----------------------
            if dr.hint(self.hide_emitters, mode='scalar'):
                active_next &= ~((depth == 0) & ~si.is_valid())
            if dr.hint(sample_emitters, mode='scalar'):
                mis = emission_weight(scene, si, si_prev, bsdf_pdf_prev, bsdf_delta_prev)
                L += β * mis * si.emitter(scene).eval(si, active_next)

            # ---------------------- Emitter sampling ----------------------
            active_next &= (depth + 1 < self.max_depth) & si.is_valid()
            valid_ray |= active & si.is_valid() & ~mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
            if dr.hint(sample_emitters, mode='scalar'):
                active_em = active_next & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
                ds, em_weight, active_em = sample_emitter(scene, si, sampler, active_em)
                wo = si.to_local(ds.d)
                bsdf_value_em, bsdf_pdf_em = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em)
                # A sample the BSDF gives no value (a light behind an opaque surface)
                # contributes nothing, so it needs no shadow ray.
                active_em &= dr.any(mi.unpolarized_spectrum(bsdf_value_em * em_weight) != 0)
                active_em &= ~geometry.ray_test(si.spawn_ray_to(ds.p), active_em)
                mis_em = next_event_weight(ds, bsdf_pdf_em)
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
            active_next &= dr.any(mi.unpolarized_spectrum(β) != 0)
            β, survives = russian_roulette(β, η, sampler, depth >= self.rr_depth)
            active = active_next & survives
            si = geometry.ray_intersect(ray, active)

        return L, valid_ray, []

    def aov_names(self):
        return []

    def to_string(self):
        return (f"{type(self).__name__}[max_depth={self.max_depth[0]}, "
                f"rr_depth={self.rr_depth[0]}, hide_emitters={self.hide_emitters}]")


def register():
    mi.register_integrator('hf_path', lambda props: HeightFieldPathIntegrator(props))
