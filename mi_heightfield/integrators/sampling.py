"""Monte Carlo building blocks shared by ``hf_path`` and ``hf_volpath``.

Both integrators combine two strategies for every scattering event (a surface's BSDF or a
medium's phase function): sampling a direction from the event itself, and sampling a
point on an emitter (next-event estimation). Their estimates are weighted by multiple
importance sampling with the power heuristic, as in Mitsuba's ``path`` and ``volpath``;
paths are stopped by Russian roulette on their throughput. Visibility (a shadow-ray test,
or transmittance through media) is the caller's.
"""

import drjit as dr
import mitsuba as mi


def scaled(spectrum, factor, mask):
    """``spectrum`` times ``factor`` where ``mask`` is set, ``spectrum`` elsewhere.

    ``factor``: a float, an unpolarized spectrum (a medium's coefficients or
    transmittance) or a ``mi.Spectrum``. In unpolarized variants this is what
    ``spectrum[mask] *= factor`` compiles to; in polarized ones ``spectrum`` is a Mueller
    matrix, which a masked assignment would index by row, and which Dr.Jit's Python does
    not multiply by an unpolarized spectrum: the factor is made a ``mi.Spectrum`` (a
    diagonal matrix) and multiplies from the right, as in Mitsuba's ``volpath``.
    """
    return dr.select(mask, spectrum * mi.Spectrum(factor), spectrum)


def mis_weight(pdf_a, pdf_b):
    """Power heuristic (exponent 2) weight of a sample drawn with density ``pdf_a``.

    Zero where the weight is not finite: densities of ~1e20 (a light sampled from its own
    surface) square to infinity, and inf / inf must not become a NaN pixel.
    """
    a2 = dr.square(pdf_a)
    weight = a2 / dr.fma(pdf_b, pdf_b, a2)
    return dr.detach(dr.select(dr.isfinite(weight), weight, 0), True)


def emission_weight(geometry, si, prev, prev_pdf, prev_specular, active=True):
    """MIS weight of the emission that direction sampling at ``prev`` found at ``si``
    (``geometry``: the scene's :class:`~mi_heightfield.scene.SceneGeometry`).

    ``prev`` is the last scattering event (an ``mi.Interaction3f``: surface or medium),
    ``prev_pdf`` the solid-angle density of the direction it sampled; ``prev_specular``
    marks events (camera rays, delta lobes) that next-event estimation cannot produce, whose
    emission counts fully (weight 1).
    """
    ds = mi.DirectionSample3f(geometry.scene, si=si, ref=prev)
    emitter_pdf = geometry.pdf_emitter_direction(prev, ds, mi.Bool(active) & ~prev_specular)
    return mis_weight(prev_pdf, emitter_pdf)


def sample_emitter(geometry, ref, sampler, active):
    """A direction from ``ref`` to a sampled emitter point of ``geometry``'s scene,
    visibility not tested.

    Returns ``(ds, weight, active)``: the direction sample, the emitter's radiance divided
    by the sample's density, and ``active`` restricted to samples of non-zero density.
    """
    ds, weight = geometry.sample_emitter_direction(ref, sampler.next_2d(active), active)
    return ds, weight, mi.Bool(active) & (ds.pdf != 0.0)


def moving_emitter_sample(geometry, ref, ds, weight, active):
    """The emitter sample ``ds`` (its ``weight``, radiance over density) as a
    differentiated render needs it: where ``ref``'s point moves with the parameters (the
    heights of the field it lies on), the emitter's point, drawn detached, is seen from the
    moving point, and its radiance evaluated with AD, as in Mitsuba's ``path``. Returns
    ``(ds, weight)``; unchanged where nothing is differentiated."""
    if not dr.grad_enabled(ref.p):
        return ds, weight
    ds.d = dr.normalize(ds.p - ref.p)  # in place: the caller's sample, made for this
    value = geometry.scene.eval_emitter_direction(ref, ds, active)
    return ds, dr.select(ds.pdf != 0, value / ds.pdf, 0)


def detached_bounce(ray, weight, evaluate):
    """The bounce ray ``ray`` sampled from a BSDF (its sample's ``weight``, value over
    density) as a differentiated render needs it: where the ray moves with the parameters,
    it is detached, origin and direction fixed in the world while the surface moves, and
    the BSDF's value in that direction over its detached density carries the derivative,
    as in Mitsuba's ``path`` (a direction that turned with the surface would sweep across
    visibility's discontinuities, whose derivatives are missing, and bias the rest).
    ``evaluate(d)``: ``(value, density)`` of the world direction ``d``. Returns ``(ray,
    weight)``; unchanged where nothing is differentiated."""
    if not dr.grad_enabled(ray):
        return ray, weight
    ray = dr.detach(ray)
    return ray, _weight_of_detached(ray.d, weight, evaluate)


def detached_direction(wo, weight, evaluate):
    """The direction ``wo`` sampled from a medium's phase function (its sample's ``weight``,
    value over density) as a differentiated render needs it: where the direction moves with
    the parameters (the phase function's own, such as ``hg``'s ``g``), it is detached and
    the phase function's value in it over its detached density carries the derivative, as
    :func:`detached_bounce` does for a surface's bounce. Only the direction: the scattering
    point, which moves with the medium's extinction (its free-flight distance), stays the
    origin of the ray spawned from it, so that what the path meets beyond it moves along
    (a detached origin had dropped that derivative: the gradient of a fog's ``sigma_t``
    4.8% below its finite difference). ``evaluate(d)``: ``(value, density)`` of ``d``.
    Returns ``(wo, weight)``; unchanged where nothing is differentiated."""
    if not dr.grad_enabled(wo):
        return wo, weight
    wo = dr.detach(wo)
    return wo, _weight_of_detached(wo, weight, evaluate)


def _weight_of_detached(d, weight, evaluate):
    """The sample weight of the detached direction ``d``: the scattering's value in it
    (``evaluate(d)``: ``(value, density)``) over the detached density, with the
    derivative of the value; ``weight`` where the density is zero."""
    value, pdf = evaluate(d)
    return dr.select(pdf > 0, value / dr.detach(pdf), weight)


def next_event_weight(ds, scatter_pdf):
    """MIS weight of an emitter sample ``ds`` against the scattering event's density
    ``scatter_pdf`` of the same direction (1 for delta emitters, which only it finds)."""
    return dr.select(ds.delta, 1.0, mis_weight(ds.pdf, scatter_pdf))


def russian_roulette(throughput, eta, sampler, perform, active=True):
    """Stop paths with probability ``1 - q``, ``q = min(max(throughput) eta^2, 0.95)``,
    where ``perform`` is set; the survivors' throughput is divided by ``q``.

    ``eta^2`` accounts for the radiance scaling of refraction, so a path inside glass or
    water is not stopped for a throughput that only the interface scaled; ``q`` is
    detached, as in Mitsuba's integrators: the survivors' division by it is the sampling
    weight of a discrete choice, which carries no derivative. Returns
    ``(throughput, survives)``.
    """
    q = dr.minimum(dr.max(mi.unpolarized_spectrum(dr.detach(throughput))) * dr.square(eta),
                   0.95)
    survives = ~perform | (sampler.next_1d(active) < q)
    return dr.select(perform, throughput * dr.rcp(q), throughput), survives
