from __future__ import annotations  # Delayed parsing of type annotations

import drjit as dr
import mitsuba as mi

from .common import HeightFieldIntegrator
from .hf_path import HeightFieldPathIntegrator
from .media import (MAX_NULL_COLLISIONS, MAX_NULL_CROSSINGS, free_flight_channel,
                    index_spectrum, medium_at, transmittance)
from .sampling import (detached_bounce, detached_direction, emission_weight,
                       moving_emitter_sample, next_event_weight, russian_roulette,
                       sample_emitter, scaled)


class HeightFieldVolPathIntegrator(HeightFieldPathIntegrator):
    r"""
    .. _integrator-hf_volpath:

    Volumetric path tracer that sees height fields (:monosp:`hf_volpath`)
    ----------------------------------------------------------------------

    .. pluginparameters::

     * - max_depth
       - |int|
       - Longest path depth in the output image (-1 means no limit): surface and medium
         scattering events count, null events (index-matched boundaries, null
         collisions) do not. (Default: -1, as Mitsuba's ``volpath``)

     * - rr_depth
       - |int|
       - Depth from which Russian roulette may stop paths. (Default: 5)

     * - hide_emitters
       - |bool|
       - Hide directly visible emitters. (Default: |false|)

     * - compaction
       - |bool|
       - As ``hf_path``'s (packing the paths alive after the first bounces), in scenes
         that ``hf_path``'s kernel renders (see below). (Default: |true|)

    Volumetric path tracing following Mitsuba's ``volpath``: free-flight distances are
    sampled in the current medium with one colour channel per path (spectrally varying
    extinction is weighted by the ratio of transmittance to that channel's density), and
    in heterogeneous media a collision is real with probability the mean over the channels
    of sigma_t / majorant; a medium scattering event samples the phase function, a surface
    event the BSDF, and both estimate direct light by next-event estimation with the power
    heuristic (:mod:`~mi_heightfield.integrators.sampling`, shared with ``hf_path``).
    Shadow rays accumulate the transmittance of every medium and index-matched surface
    they cross (:func:`~mi_heightfield.integrators.media.transmittance`). The path's
    medium starts as the sensor's and changes where a path crosses a shape with media
    (``si.target_medium``), height fields included: a ``heightfield``'s ``interior``
    lies on the side its normal points away from (below it, unless ``flip_normals``).

    Every ray, shadow rays included, is intersected with Mitsuba's scene *and* with
    every ``heightfield`` (:class:`mi_heightfield.scene.SceneGeometry`).

    Only what the scene calls for is compiled: without media, and without surfaces
    whose BSDF has a null component (``null``, ``mask``, ``thindielectric``), this is
    ``hf_path``'s kernel exactly (same samples, same image). Such surfaces call for
    ``volpath``'s algorithm even without media: its shadow rays pass their null
    transmission, its depth does not count their crossings (neither for ``max_depth`` nor
    for ``hide_emitters``), where ``hf_path``'s, as ``path``'s, block and count. Null
    collisions (delta and ratio tracking) only if a medium is heterogeneous, homogeneous
    media get analytic transmittance along shadow rays; emitter sampling only if the scene
    has emitters. An emitter sample that the BSDF or phase function gives no value is not
    traced. As in ``hf_path``, the camera rays are intersected before the loop, where
    Embree can be told they are coherent.
    A path is stopped after ``MAX_NULL_CROSSINGS`` crossings of null surfaces or
    ``MAX_NULL_COLLISIONS`` null collisions in a row, guards against rays that cannot move
    on (see :mod:`.media`). With ``hide_emitters`` the camera rays pass through the shapes
    of area lights outside media, as in Mitsuba's ``volpath`` (inside a medium they stop at
    the light's shape, shaded as its BSDF).

    .. tabs::

        .. code-tab:: python

            'type': 'hf_volpath',
            'max_depth': 16
    """

    name = 'hf_volpath'

    def prepare(self, geometry):
        """Media are rendered: nothing to warn about."""

    @staticmethod
    def traces_volpath(features):
        """Whether a scene of :class:`~mi_heightfield.scene.SceneFeatures` ``features`` is
        traced by :meth:`sample_media`, ``volpath``'s algorithm: where it has media or
        surfaces with a null component (see the class docstring); else by ``hf_path``'s
        kernel."""
        return features.media or features.null_surfaces

    def wavefront(self, scene, sampler):
        """Paths of :meth:`sample_media` are traced in one loop (not packed), which keeps
        no state per sample: their passes are bounded only by the render loop."""
        if self.traces_volpath(self.geometry(scene).features):
            return HeightFieldIntegrator.wavefront(self, scene, sampler)
        return super().wavefront(scene, sampler)

    def sample(self, scene, sampler, ray, medium=None, active=True):
        if self.max_depth[0] == 0:  # volpath traces nothing, but a visible environment is seen
            return mi.Spectrum(0), mi.Bool(self.sees_environment(scene)), []
        geometry = self.geometry(scene)
        features = geometry.features.from_sensor_in(medium)
        if not self.traces_volpath(features):
            return super().sample(scene, sampler, ray, medium, active)
        return self.sample_media(scene, geometry, features, sampler, ray, medium, active)

    @dr.syntax
    def sample_media(self, scene, geometry, features, sampler, ray, medium, active):
        """:meth:`sample` of a scene with media or null surfaces (``geometry``: its
        :class:`~mi_heightfield.scene.SceneGeometry`; ``features``: its
        :class:`~mi_heightfield.scene.SceneFeatures` with the sensor's medium; ``medium``:
        the sensor's or ``None``)."""
        # Plain booleans: a dataclass would become loop state of the symbolic loops.
        heterogeneous = features.heterogeneous_media
        sample_lights = features.emitters
        bsdf_ctx = mi.BSDFContext()
        phase_ctx = mi.PhaseFunctionContext(sampler)

        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        medium = dr.zeros(mi.MediumPtr) if medium is None else mi.MediumPtr(medium)
        channel = free_flight_channel(sampler, active)
        depth = mi.UInt32(0)
        crossings, collisions = mi.UInt32(0), mi.UInt32(0)  # null events in a row
        L = mi.Spectrum(0)
        β = mi.Spectrum(1)
        η = mi.Float(1)
        # The camera rays are intersected before the loop, where Embree can be told they
        # are coherent (as in hf_path); the loop intersects a ray again only after a
        # scattering or null event has spawned a new one. The nearest hit does not depend
        # on the free-flight distance, so shortening the ray to it first changes nothing.
        si = geometry.ray_intersect(ray, active, coherent=True, view=self.camera_view)
        needs_intersection = mi.Bool(False)
        prev = dr.zeros(mi.Interaction3f)  # the last scattering event
        prev_pdf = mi.Float(1.0)           # its sampled direction's density
        specular_chain = active & (not self.hide_emitters)
        valid_ray = mi.Bool(self.sees_environment(scene))

        while dr.hint(active, label="hf_volpath"):
            # ------------------- Russian roulette, depth -------------------
            active &= dr.any(mi.unpolarized_spectrum(β) != 0)
            β, survives = russian_roulette(β, η, sampler, depth > self.rr_depth, active)
            active &= survives & (depth < self.max_depth) & (crossings < MAX_NULL_CROSSINGS) \
                & (collisions < MAX_NULL_COLLISIONS)

            # ---------------------- Free flight in the medium ----------------------
            in_medium = active & (medium != None)  # noqa: E711 (a pointer array)
            on_surface = active & ~in_medium
            mei = medium.sample_interaction(ray, sampler.next_1d(in_medium), channel, in_medium)
            ray.maxt[in_medium & medium.is_homogeneous() & mei.is_valid()] = mei.t
            intersect = active & needs_intersection
            si[intersect] = geometry.ray_intersect(ray, intersect)
            needs_intersection &= ~intersect
            mei.t[in_medium & (si.t < mei.t)] = dr.inf

            spectral = in_medium & medium.has_spectral_extinction()
            tr, free_flight_pdf = medium.transmittance_eval_pdf(mei, si, spectral)
            tr_pdf = index_spectrum(free_flight_pdf, channel)
            β = scaled(β, dr.select(tr_pdf > 0, tr / tr_pdf, 0), spectral)
            escaped = in_medium & ~mei.is_valid()
            in_medium &= mei.is_valid()

            scatter = mi.Bool(in_medium)
            null = mi.Bool(False)
            real = 1.0  # the probability that a collision is real
            if dr.hint(heterogeneous, mode='scalar'):
                # Delta tracking: a collision is real with probability the mean over the
                # channels of sigma_t / majorant, as in volpath (a channel without majorant,
                # of a homogeneous medium, has no null collisions). Not the ratio of the
                # path's channel alone: where that channel has no extinction, a path drawing
                # its distances in it would never scatter the other channels' light.
                real = dr.mean(dr.select(mei.combined_extinction > 0,
                                         mei.sigma_t / mei.combined_extinction, 1))
                null = in_medium & (sampler.next_1d(in_medium) >= real)
                scatter &= ~null
                β = scaled(β, mei.sigma_n / (1 - real), null & spectral)
                ray.o[null] = mei.p
                si.t[null] = si.t - mei.t

            depth[scatter] += 1
            prev[scatter] = mei
            active &= depth < self.max_depth
            scatter &= active
            β = scaled(β, mei.sigma_s / real, scatter & spectral)
            β = scaled(β, mei.sigma_s / mei.sigma_t, scatter & ~spectral)
            phase = mei.medium.phase_function()
            phase[~scatter] = dr.zeros(mi.PhaseFunctionPtr)
            sample_emitters = scatter & mei.medium.use_emitter_sampling()
            valid_ray |= scatter
            specular_chain &= ~scatter
            specular_chain |= scatter & ~sample_emitters

            # --------------- Surfaces: emission found by scattering ---------------
            on_surface |= escaped
            if self.hide_emitters:  # the camera sees through the shapes of area lights,
                # outside media as Mitsuba's volpath (a skip in one would leave out the
                # medium between the light and the surface behind it)
                ray, si = geometry.past_emitters(
                    ray, si, on_surface & (depth == 0) & (medium == None))  # noqa: E711
            if dr.hint(sample_lights, mode='scalar'):
                emitting = on_surface & ~((depth == 0) & self.hide_emitters)
                mis = emission_weight(geometry, si, prev, prev_pdf, specular_chain | (depth == 0),
                                      emitting)
                L = dr.select(emitting, L + β * mis * si.emitter(scene).eval(si, emitting), L)
            on_surface &= si.is_valid()
            bsdf = si.bsdf(ray)

            # ------------- Emitter sampling from the medium or the surface -------------
            if dr.hint(sample_lights, mode='scalar'):
                from_surface = on_surface & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth) & \
                    (depth + 1 < self.max_depth)
                ref = dr.select(from_surface, mi.Interaction3f(si), mi.Interaction3f(mei))
                ds, em_weight, active_em = sample_emitter(geometry, ref, sampler,
                                                          from_surface | sample_emitters)
                ds, em_weight = moving_emitter_sample(geometry, ref, ds, em_weight, active_em)
                wo = si.to_local(ds.d)
                bsdf_value, bsdf_pdf = bsdf.eval_pdf(bsdf_ctx, si, wo, active_em & from_surface)
                # Polarized variants: the BSDF's Mueller matrix in the world's Stokes
                # frames, as in Mitsuba's volpath (the identity elsewhere).
                bsdf_value = si.to_world_mueller(bsdf_value, -wo, si.wi)
                phase_value, phase_pdf = phase.eval_pdf(phase_ctx, mei, ds.d,
                                                        active_em & ~from_surface)
                value = dr.select(from_surface, bsdf_value, phase_value)
                # A sample with no value (a light behind an opaque surface) contributes
                # nothing, so its transmittance is not traced.
                active_em &= dr.any(mi.unpolarized_spectrum(value * em_weight) != 0)
                # The transmittance acts on the emitted light first (Mueller matrices in
                # polarized variants), as in Mitsuba's volpath.
                em_weight = transmittance(geometry, heterogeneous, ref, si, from_surface, ds,
                                          medium, channel, sampler, active_em) * em_weight
                mis_em = next_event_weight(ds, dr.select(from_surface, bsdf_pdf, phase_pdf))
                L += dr.select(active_em, β * mis_em * value * em_weight, 0)

            # ------------------------- Phase function sampling -------------------------
            wo, phase_weight, phase_pdf = phase.sample(phase_ctx, mei, sampler.next_1d(scatter),
                                                       sampler.next_2d(scatter), scatter)
            scatter &= phase_pdf > 0
            wo, phase_weight = detached_direction(
                wo, phase_weight, lambda d: phase.eval_pdf(phase_ctx, mei, d, scatter))
            β = scaled(β, phase_weight, scatter)
            ray[scatter] = mei.spawn_ray(wo)
            needs_intersection |= scatter
            prev_pdf[scatter] = phase_pdf

            # ------------------------------ BSDF sampling ------------------------------
            bs, bsdf_weight = bsdf.sample(bsdf_ctx, si, sampler.next_1d(on_surface),
                                          sampler.next_2d(on_surface), on_surface)
            bounce, bsdf_weight = detached_bounce(
                si.spawn_ray(si.to_world(bs.wo)), bsdf_weight,
                lambda d: bsdf.eval_pdf(bsdf_ctx, si, si.to_local(d), on_surface))
            β = scaled(β, si.to_world_mueller(bsdf_weight, -bs.wo, si.wi), on_surface)
            η[on_surface] *= bs.eta
            ray[on_surface] = bounce
            needs_intersection |= on_surface
            real_surface = on_surface & ~mi.has_flag(bs.sampled_type, mi.BSDFFlags.Null)
            depth[real_surface] += 1
            prev[real_surface] = si
            prev_pdf[real_surface] = bs.pdf
            valid_ray |= real_surface
            specular_chain |= real_surface & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Delta)
            specular_chain &= ~(on_surface & mi.has_flag(bs.sampled_type, mi.BSDFFlags.Smooth))
            medium = medium_at(si, on_surface, medium, ray.d)

            real_event = scatter | real_surface
            crossings = dr.select(real_event, 0, crossings + mi.UInt32(on_surface))
            collisions = dr.select(real_event, 0, collisions + mi.UInt32(null))
            active &= on_surface | in_medium

        return L, valid_ray, []


def register():
    mi.register_integrator('hf_volpath', lambda props: HeightFieldVolPathIntegrator(props))
