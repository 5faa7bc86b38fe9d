"""Participating media along rays: free-flight channels and shadow-ray transmittance.

Used by ``hf_volpath``, following Mitsuba's ``volpath``: in RGB variants each path draws
one colour channel with which it samples free-flight distances, and spectrally varying
extinction is accounted for by the ratio of transmittance to that channel's density.

:func:`transmittance` walks a shadow ray from a scattering event to an emitter sample
through every medium and every surface in between, querying
:class:`mi_heightfield.scene.SceneGeometry` (Embree and the height fields) for the next
surface: a surface whose BSDF has a null component (an index-matched medium boundary,
``null`` or ``thindielectric``) lets its null transmission through and may change the
current medium (``si.target_medium``); any other surface blocks the ray. Homogeneous
media contribute their transmittance analytically, ``exp(-sigma_t d)`` over each segment
(no noise); heterogeneous ones by ratio tracking against their majorant.
"""

import drjit as dr
import mitsuba as mi

from .sampling import scaled

#: Crossings of null surfaces (index-matched boundaries) in a row after which a path or a
#: shadow ray is stopped: a guard against rays that cannot move on (a spawned ray that
#: meets the same surface again, far from the origin in float32); real scenes need a few.
MAX_NULL_CROSSINGS = 1024
#: Null collisions in heterogeneous media in a row after which a path or a shadow ray is
#: stopped: a guard against steps too short to move a ray in float32 (a majorant of 1e8
#: per unit far from the origin). A medium of majorant sigma takes about sigma * l of them
#: over a length l, 2000 through a cloud of majorant 2000 one unit deep: stopping such rays
#: after 1024, as both kinds of null event once were, darkened dense clouds (by 6% on
#: average, 56% behind their cores); the guard costs no bias below sigma * l of about 10^5.
MAX_NULL_COLLISIONS = 1 << 20


def index_spectrum(spectrum, channel):
    """Component ``channel`` of an (unpolarised) spectrum: the free-flight channel's."""
    value = spectrum[0]
    if mi.is_rgb:
        value = dr.select(channel == 1, spectrum[1], value)
        value = dr.select(channel == 2, spectrum[2], value)
    return value


def free_flight_channel(sampler, active=True):
    """The colour channel a path samples distances with: uniform in RGB, else 0 (the
    hero wavelength of spectral variants), as in Mitsuba's ``volpath``."""
    if not mi.is_rgb:
        return mi.UInt32(0)
    channels = dr.size_v(mi.Spectrum)
    return mi.UInt32(dr.minimum(channels * sampler.next_1d(active), channels - 1))


def medium_at(si, on_surface, medium, direction):
    """The medium a ray leaving ``si`` along ``direction`` travels in: the target medium
    where ``si`` (a surface interaction, for lanes ``on_surface``) is a medium boundary,
    ``medium`` elsewhere."""
    crossing = on_surface & si.is_medium_transition()
    return dr.select(crossing, si.target_medium(direction), medium)


@dr.syntax
def transmittance(geometry, heterogeneous, ref, si_ref, on_surface, ds, medium, channel, sampler,
                  active):
    """Transmittance (a spectrum) from ``ref`` to the emitter sample ``ds``.

    ``ref`` is the scattering event (``mi.Interaction3f``), ``si_ref`` its surface
    interaction where ``on_surface`` (the medium may change there), ``medium`` the medium
    the path is in. Ratio tracking is compiled only if ``heterogeneous`` (a Python bool: the
    scene has a heterogeneous medium). Zero where a surface
    without null transmission blocks the ray (see the module docstring).
    """
    ray = ref.spawn_ray_to(ds.p)
    length = mi.Float(ray.maxt)
    medium = medium_at(si_ref, on_surface, medium, ray.d)
    travelled = mi.Float(0)
    result = mi.Spectrum(1)
    crossings, collisions = mi.UInt32(0), mi.UInt32(0)  # null events in a row
    active = mi.Bool(active)
    si = dr.zeros(mi.SurfaceInteraction3f)
    needs_intersection = mi.Bool(True)

    while dr.hint(active, label="hf_volpath transmittance"):
        remaining = length - travelled
        ray.maxt = remaining
        intersect = active & needs_intersection
        si[intersect] = geometry.ray_intersect(ray, intersect)
        in_medium = active & (medium != None)  # noqa: E711 (a pointer array)
        mei = medium.sample_interaction(ray, sampler.next_1d(in_medium), channel, in_medium)
        segment = dr.minimum(remaining, si.t)

        homogeneous = mi.Bool(in_medium)
        collided = mi.Bool(False)
        if dr.hint(heterogeneous, mode='scalar'):
            homogeneous &= medium.is_homogeneous()
            # Ratio tracking: a tentative collision before the segment's end is null, with
            # weight sigma_n / majorant (per channel where the extinction is spectral).
            tracked = in_medium & ~homogeneous
            collided = tracked & (mei.t < segment)
            spectral = tracked & medium.has_spectral_extinction()
            flight = dr.maximum(dr.select(collided, mei.t, segment) - mei.mint, 0)
            tr = dr.exp(-flight * mei.combined_extinction)
            pdf = index_spectrum(dr.select(collided, tr * mei.combined_extinction, tr), channel)
            result = scaled(result, dr.select(pdf > 0, tr / pdf, 0) *
                            dr.select(collided, mei.sigma_n, 1), spectral)
            result = scaled(result, mei.sigma_n / mei.combined_extinction, collided & ~spectral)
            ray.o[collided] = mei.p
            si.t[collided] = si.t - mei.t
            travelled[collided] += mei.t

        # Homogeneous media: the transmittance of the whole segment, exactly.
        mei.t[homogeneous] = segment
        result = scaled(result, medium.transmittance_eval_pdf(mei, si, homogeneous)[0],
                        homogeneous)

        # Otherwise the segment ends at a surface, or at the emitter sample.
        ended = active & ~collided
        at_surface = ended & si.is_valid()
        travelled[ended] += segment
        bsdf = si.bsdf(ray)
        # Polarized variants: in the world's Stokes frames, as in Mitsuba's volpath.
        result = scaled(result, si.to_world_mueller(bsdf.eval_null_transmission(si, at_surface),
                                                    si.wi, si.wi), at_surface)
        ray[at_surface] = si.spawn_ray(ray.d)
        medium = medium_at(si, at_surface, medium, ray.d)
        needs_intersection = ended
        active &= (at_surface | collided) & dr.any(mi.unpolarized_spectrum(result) != 0)
        crossings[active & at_surface] += 1
        collisions[active & collided] += 1
        stuck = active & ((crossings >= MAX_NULL_CROSSINGS) | (collisions >= MAX_NULL_COLLISIONS))
        result = dr.select(stuck, 0, result)
        active &= ~stuck

    return result
