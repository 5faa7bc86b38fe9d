from __future__ import annotations  # Delayed parsing of type annotations

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .common import HeightFieldIntegrator
from .compaction import PackedSampler, alive_lanes, pack, unpack
from .sampling import (detached_bounce, emission_weight, moving_emitter_sample,
                       next_event_weight, russian_roulette, sample_emitter)
from ..parameters import UINT32_MAX, bool_parameter, integer_parameter
from ..scene import scene_media


@dataclass
class PathState:
    """What a path carries from one vertex to the next (one entry per lane)."""
    radiance: mi.Spectrum        # the radiance the path has gathered
    throughput: mi.Spectrum      # its throughput (BSDF weights, Russian roulette)
    eta: mi.Float                # product of the relative indices of refraction crossed
    depth: mi.UInt32             # surface interactions so far
    previous: mi.Interaction3f   # the last scattering event (MIS of emission found later)
    previous_pdf: mi.Float       # the density of the direction sampled there
    previous_delta: mi.Bool      # that direction had no density (camera ray, delta lobe)
    valid: mi.Bool               # the sample saw something (the film's alpha)

    @staticmethod
    def start(width, valid):
        """The state of ``width`` camera paths; ``valid``: a visible environment counts
        as something seen."""
        return PathState(radiance=dr.zeros(mi.Spectrum, width),
                         # the identity (a Mueller matrix's, in polarized variants,
                         # where dr.full would fill every entry)
                         throughput=mi.Spectrum(dr.full(mi.Float, 1, width)),
                         eta=dr.full(mi.Float, 1, width), depth=dr.zeros(mi.UInt32, width),
                         previous=dr.zeros(mi.Interaction3f, width),
                         previous_pdf=dr.full(mi.Float, 1, width),
                         previous_delta=dr.full(mi.Bool, True, width),
                         valid=dr.full(mi.Bool, valid, width))

    @staticmethod
    def event(si):
        """The scattering event at ``si``, as the MIS of a later emission needs it."""
        event = dr.zeros(mi.Interaction3f, dr.width(si.t))
        event.t, event.time, event.wavelengths = si.t, si.time, si.wavelengths
        event.p, event.n = si.p, si.n
        return event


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
       - Hide directly visible emitters: the environment is not seen, and camera rays
         pass through the shapes of area lights, as in Mitsuba's ``path``. (Default:
         |false|)

     * - compaction
       - |bool|
       - Trace the paths still alive after each of the first three bounces packed into
         dense wavefronts, as described below. (Default: |true|)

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

    After the first bounce most paths of a terrain frame have ended (their bounce rays
    escaped to the sky), and one symbolic loop over all of them would trace the rest in
    SIMD packets with most lanes idle, each as slow as its slowest active lane. So the
    camera rays and the first bounce run over the whole wavefront, then the paths still
    alive are packed into a dense one, their random streams with them
    (:mod:`~mi_heightfield.integrators.compaction`), and traced on, packed again after the
    second and the third bounce for the rest: the same samples, so the same image as one
    loop, 1.2-1.3x faster terrain frames. On those wavefronts the shadow rays and the bounce
    rays are evaluated first and then traced in an order grouped by direction
    (:mod:`mi_heightfield.grouping`), so that the lanes of a packet travel alike: the same
    answers, 1.05-1.06x faster frames at 1024^2. Samplers
    other than ``independent`` tie a lane's samples to its place in the wavefront; with
    them, with ``compaction`` off and for passes of fewer than ``PACK_FROM`` samples, the
    paths are traced in one loop.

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
    #: Bounces after which the paths still alive are packed (with ``compaction``): after
    #: the first, terrain frames render 1.2-1.3x faster; after the second as well, another
    #: 1.02-1.1x (fBm and DEM 1024²); after a third too, with the rays of every packed
    #: wavefront grouped by direction, 1.01-1.025x more (fBm and DEM at 1024² and 4096²,
    #: 0.99x in one of two runs of the 4096² DEM; without the grouping it gained nothing).
    PACKINGS = 3
    #: With ``compaction``, the packed paths keep about 200 bytes per sample of a pass
    #: (ray, hit record, path state; 0.76 GB for 640x360 pixels at 16 spp): a pass holds
    #: at most 2^23 samples (1.7 GB), more samples render in passes.
    PACKED_WAVEFRONT = 1 << 23
    #: Smaller passes are traced in one loop: there the packing's extra kernels cost more
    #: than they save (fBm 256², packed against one loop: 0.78x for 160x90 pixels at 4 spp,
    #: 0.98x for 320x180 at 4, 1.16x for 320x180 at 16).
    PACK_FROM = 1 << 18

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        # -1 (the default, as Mitsuba's path): no limit, stored as the largest UInt32
        max_depth = integer_parameter(props, self.name, 'max_depth', -1, -1, UINT32_MAX - 1,
                                      '-1: no limit')
        self.max_depth = mi.UInt32(max_depth if max_depth != -1 else UINT32_MAX)
        self.rr_depth = mi.UInt32(integer_parameter(props, self.name, 'rr_depth', 5, 1,
                                                    UINT32_MAX))
        self.compaction = bool_parameter(props, self.name, 'compaction', True)

    def wavefront(self, scene, sampler):
        """A pass of packed paths holds at most ``PACKED_WAVEFRONT`` samples (their
        memory); paths traced in one loop keep no state per sample."""
        if self.compaction and PackedSampler.packs_kind(sampler):
            return self.PACKED_WAVEFRONT
        return super().wavefront(scene, sampler)

    def prepare(self, geometry):
        """Warn once per scene that participating media are ignored (see the class
        docstring)."""
        media = scene_media(geometry.scene)
        if media:
            mi.Log(mi.LogLevel.Warn,
                   f"{self.name} ignores participating media, but the scene has "
                   f"{', '.join(place for place, _ in media)}: they render as if absent (as "
                   f"with Mitsuba's 'path'); use 'hf_volpath' (Mitsuba's 'volpath') for them")

    def sample(self, scene, sampler, ray, medium=None, active=True):
        if self.max_depth[0] == 0:
            return mi.Spectrum(0), mi.Bool(False), []
        geometry = self.geometry(scene)
        ray = mi.Ray3f(ray)
        active = mi.Bool(active)
        width = dr.width(ray.o)
        sees_environment = self.sees_environment(scene)
        path = PathState.start(width, sees_environment)
        # The camera rays are intersected first, where Embree can be told they are coherent.
        si = geometry.ray_intersect(ray, active, coherent=True,
                                     view=self.camera_view)
        if self.hide_emitters:  # the camera sees through the shapes of area lights
            _, si = geometry.past_emitters(ray, si, active)
        scatters = self._emission(scene, geometry, sampler, si, path, active)
        if not (self.compaction and width >= self.PACK_FROM
                and PackedSampler(sampler, width).packable()):
            return self._result(*self._trace(scene, geometry, sampler, si, path, scatters),
                                sees_environment)
        # The first bounce while the packets are full; then, after each of the first
        # PACKINGS bounces, the paths still alive are packed densely (their sampler
        # streams with them) and traced on, the rest in one loop.
        levels = []  # per packing: the sampler, the lanes kept, their wavefront's results
        radiance = valid = None
        for _ in range(self.PACKINGS):
            ray, active = self._scatter(scene, geometry, sampler, si, path, scatters,
                                        wavefront=True)
            hit = geometry.ray_intersect_grouped(ray, active)
            scatters = self._emission(scene, geometry, sampler,
                                      geometry.surface_interaction(ray, hit), path, active)
            # A path keeps its ray and hit record, not the surface interaction (a third
            # of the memory), which its packed lane computes again.
            sampler.schedule_state()
            dr.eval(ray, hit, path, scatters)
            lanes = alive_lanes(scatters)
            if lanes is None:
                radiance, valid = path.radiance, path.valid
                break
            packed_sampler = PackedSampler(sampler, dr.width(scatters))
            packed_sampler.pack(lanes)
            levels.append((packed_sampler, lanes, path.radiance, path.valid))
            ray, path = pack(ray, lanes), pack(path, lanes)
            si = geometry.surface_interaction(ray, pack(hit, lanes))
            scatters = dr.full(mi.Bool, True, dr.width(lanes))
        if radiance is None:
            radiance, valid = self._trace(scene, geometry, sampler, si, path, scatters)
        for packed_sampler, lanes, level_radiance, level_valid in reversed(levels):
            packed_sampler.unpack()
            radiance, valid = unpack((radiance, valid), lanes, (level_radiance, level_valid))
            # Each packed wavefront's kernel runs here, so that the next wider one reads
            # its results and its sampler streams written back.
            sampler.schedule_state()
            dr.eval(radiance, valid)
        return self._result(radiance, valid, sees_environment)

    def sees_environment(self, scene):
        """Whether the camera sees the environment of ``scene`` (it has one, and
        ``hide_emitters`` is off): then every sample has seen something."""
        return (not self.hide_emitters) and scene.environment() is not None

    @staticmethod
    def _result(radiance, valid, sees_environment):
        """What :meth:`sample` returns for paths that gathered ``radiance``: as Mitsuba's
        ``path``, none where the sample saw nothing (``valid`` false: its path only crossed
        null lobes, such as a ``mask``'s transparent part), whatever emitter sampling at
        the crossings added. Where the environment is seen (``sees_environment``) every
        sample is valid, and the kernel selects nothing."""
        if sees_environment:
            return radiance, valid, []
        return dr.select(valid, radiance, 0), valid, []

    def _trace(self, scene, geometry, sampler, si, path, scatters):
        """The rest of the paths from their hits ``si``, where ``scatters``, in one
        symbolic loop: their ``(radiance, valid)``."""
        def vertex(scatters, si, path, sampler):
            ray, active = self._scatter(scene, geometry, sampler, si, path, scatters)
            si = geometry.ray_intersect(ray, active)
            return (self._emission(scene, geometry, sampler, si, path, active), si, path,
                    sampler)

        _, _, path, _ = dr.while_loop(state=(scatters, si, path, sampler),
                                      cond=lambda scatters, *_: scatters, body=vertex,
                                      label='hf_path')
        return path.radiance, path.valid

    def _emission(self, scene, geometry, sampler, si, path, active):
        """Add the emission the path found at ``si`` (with its MIS weight); returns where
        the path scatters on from there."""
        scatters = mi.Bool(active)
        if self.hide_emitters:
            scatters &= ~((path.depth == 0) & ~si.is_valid())
        if geometry.features.emitters:
            mis = emission_weight(geometry, si, path.previous, path.previous_pdf,
                                  path.previous_delta)
            emitted = si.emitter(scene).eval(si, scatters)
            path.radiance += dr.select(active, path.throughput * mis * emitted, 0)
        # A surface without null lobes is something seen, even at the last depth; one
        # with them, where the path leaves it by a lobe of another kind (:meth:`_bounce`,
        # and :meth:`_last_vertex` at the last depth), as in Mitsuba's path.
        bsdf = si.bsdf()
        path.valid |= active & si.is_valid() & ~mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
        deeper = path.depth + 1 < self.max_depth
        if geometry.features.null_surfaces and not self.sees_environment(scene):
            self._last_vertex(sampler, si, bsdf, path, active & si.is_valid() & ~deeper,
                              geometry.features.emitters)
        return scatters & deeper & si.is_valid()

    @staticmethod
    def _last_vertex(sampler, si, bsdf, path, last, emitters):
        """Where ``last`` (a path's vertex at its last depth), a BSDF sample that only
        decides whether the path has seen something: as Mitsuba's path in its JIT
        variants, which samples the BSDF at the last vertex too (its scalar variants stop
        there), the path has where the lobe sampled is not a null one (on a ``mask``, with
        probability its opacity). Only the vertices that need the sample draw numbers for
        it, on a surface with a null lobe, of a path that has seen nothing yet: in a scene
        without null lobes the same numbers are drawn as without it. They are the last the
        path draws, in path's order: where a vertex would sample an emitter (``emitters``,
        a smooth lobe) the two numbers of the emitter sample path draws there and does not
        use, then the BSDF sample's three. A lane draws them alike whether its paths are
        packed or not."""
        last = last & ~path.valid & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Null)
        if emitters:
            sampler.next_2d(last & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth))
        bsdf_sample, _ = bsdf.sample(mi.BSDFContext(), si, sampler.next_1d(last),
                                     sampler.next_2d(last), last)
        path.valid |= last & ~mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Null)

    def _scatter(self, scene, geometry, sampler, si, path, scatters, wavefront=False):
        """Next-event estimation at ``si`` and the next direction from its BSDF, then
        Russian roulette: ``(next ray, active)``. With ``wavefront`` (a whole wavefront,
        outside the loop) the shadow rays and the next rays are evaluated first, and the
        shadow rays traced in an order grouped by direction (:mod:`mi_heightfield.
        grouping`), as the caller traces the next rays: the same samples and sums, so the
        same image."""
        shadow = None
        if geometry.features.emitters:
            shadow = self._next_event(geometry, sampler, si, path, scatters)
        ray, active = self._bounce(sampler, si, path, scatters)
        if wavefront:
            sampler.schedule_state()
            dr.eval(shadow, ray, active, path, scatters)
        if shadow is not None:
            shadow_ray, contribution, traced = shadow
            test = geometry.ray_test_grouped if wavefront else geometry.ray_test
            path.radiance += dr.select(traced & ~test(shadow_ray, traced), contribution, 0)
        return ray, active

    def _next_event(self, geometry, sampler, si, path, scatters):
        """Next-event estimation at ``si``: ``(shadow ray, what it adds to the path's
        radiance if unblocked, whether it is traced)``."""
        bsdf = si.bsdf()
        traced = scatters & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Smooth)
        ds, em_weight, traced = sample_emitter(geometry, si, sampler, traced)
        ds, em_weight = moving_emitter_sample(geometry, si, ds, em_weight, traced)
        wo = si.to_local(ds.d)
        bsdf_value_em, bsdf_pdf_em = bsdf.eval_pdf(mi.BSDFContext(), si, wo, traced)
        # Polarized variants: the BSDF's Mueller matrix from its local Stokes frames into
        # the world's, as in Mitsuba's path (the identity elsewhere).
        bsdf_value_em = si.to_world_mueller(bsdf_value_em, -wo, si.wi)
        # A sample the BSDF gives no value (a light behind an opaque surface) contributes
        # nothing, so it needs no shadow ray.
        traced &= dr.any(mi.unpolarized_spectrum(bsdf_value_em * em_weight) != 0)
        mis_em = next_event_weight(ds, bsdf_pdf_em)
        contribution = path.throughput * mis_em * bsdf_value_em * em_weight
        return si.spawn_ray_to(ds.p), contribution, traced

    def _bounce(self, sampler, si, path, scatters):
        """The next direction from the BSDF at ``si``, then Russian roulette: ``(next ray,
        active)``."""
        bsdf = si.bsdf()
        # Only a vertex that scatters draws numbers (and, for the alpha, a last vertex on
        # a null lobe: :meth:`_last_vertex`), so that a lane's stream does not depend on
        # whether its paths were traced packed (hf_path's kernels) or not.
        live = mi.Bool(scatters)
        bsdf_sample, bsdf_weight = bsdf.sample(mi.BSDFContext(), si, sampler.next_1d(live),
                                               sampler.next_2d(live), live)
        path.valid |= live & ~mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Null)
        ray, bsdf_weight = detached_bounce(
            si.spawn_ray(si.to_world(bsdf_sample.wo)), bsdf_weight,
            lambda d: bsdf.eval_pdf(mi.BSDFContext(), si, si.to_local(d), live))
        bsdf_weight = si.to_world_mueller(bsdf_weight, -bsdf_sample.wo, si.wi)
        path.eta *= bsdf_sample.eta
        path.previous = PathState.event(si)
        path.previous_pdf = bsdf_sample.pdf
        path.previous_delta = mi.has_flag(bsdf_sample.sampled_type, mi.BSDFFlags.Delta)
        path.depth = dr.select(si.is_valid(), path.depth + 1, path.depth)
        throughput = path.throughput * bsdf_weight
        scatters &= dr.any(mi.unpolarized_spectrum(throughput) != 0)
        path.throughput, survives = russian_roulette(throughput, path.eta, sampler,
                                                     path.depth >= self.rr_depth, live)
        return ray, scatters & survives

    def aov_names(self):
        return []

    def to_string(self):
        return (f"{type(self).__name__}[max_depth={self.max_depth[0]}, "
                f"rr_depth={self.rr_depth[0]}, hide_emitters={self.hide_emitters}]")


def register():
    mi.register_integrator('hf_path', lambda props: HeightFieldPathIntegrator(props))
