"""Tracing an evaluated wavefront's rays in an order grouped by direction.

A SIMD packet traverses the height field until its slowest lane is done. In a path
tracer's wavefront a packet holds one pixel's samples side by side (16 lanes of one
pixel at 16 spp), so its bounce and shadow rays start from about the same point in
directions all over the hemisphere, and the few that skim the ground set the packet's
time: on the first vertex of the ``frames`` benchmark's frame (fBm 1024^2) the slowest
of 16 bounce rays takes 29.8 iterations, a ray 10.9 on average. Traced in another order,
the rays of a packet travel alike: within each block of :data:`BLOCK` consecutive lanes
(the samples of 256 neighbouring pixels at 16 spp, so that neighbouring origins stay
together), by the elevation of the direction over the field's surface
(:data:`ELEVATION_BINS` bins of its sine) and its azimuth (:data:`AZIMUTH_BINS`
quadrants). The results are scattered back to their lanes: the same answers, bit for
bit, since a ray's traversal does not depend on its lane.

Measured on that frame's first-vertex rays traced alone (AMD EPYC Zen 5, 16 lanes, CPU
time): bounce rays 1.37x and shadow rays 1.21x as fast (packets of 1.42x and 1.24x
fewer iterations, by a count of each ray's iterations). Inside ``hf_path``'s pass, whose
first bounces run on evaluated wavefronts (:mod:`~mi_heightfield.integrators.hf_path`),
the frame's shadow-ray kernel took 130 instead of 156 ms and its bounce-ray kernel 174
instead of 214 ms, the sort 4 ms each; the pass 1.05x (fBm) and 1.06x (DEM) as fast at
1024^2, 1.03x and 0.99x at 4096^2 (where a packet's lanes, now from 256 pixels instead of
one, miss the caches more often), 1.03-1.04x on the AVX2 target. Other bins (8 or 32 of
elevation, 1 or 8 of azimuth) and blocks (1024 or 16384 lanes) ran within 2% of these.

Tracing in rounds as well, the lanes still traversing after 16 (or 12 and 24)
iterations packed densely and traced on from where they were, was measured and not
kept: the same answers, but the grouped rays 1.11-1.15x (bounce) and 0.87-0.96x (shadow)
as fast instead of 1.37x and 1.21x: the packed lanes' packets, all busy, cost 2.8x a
ray's share of the first round's (134 ms for the 15% of the bounce rays left after 16
iterations, 309 ms for all of them up to there).
"""

import drjit as dr
import mitsuba as mi

#: Lanes within which rays are reordered (the samples of 256 pixels at 16 spp).
BLOCK = 4096
#: Bins of the sine of the direction's elevation over the field (over [-1, 1]).
ELEVATION_BINS = 16
#: Bins of the direction's azimuth about the field's up axis: its quadrant.
AZIMUTH_BINS = 4
#: The buckets of the sort (a power of two): the direction bins, then one for the lanes
#: that trace no ray.
BUCKETS = 128


def direction_order(d, active, axes):
    """The order in which to trace the rays of directions ``d`` (evaluated, unit length):
    lane ``i`` traces ray ``order[i]``. ``axes`` are the field's unit world-space x, y and
    up directions (opaque ``mi.Vector3f``); rays not ``active`` go to the end of their
    block. Dr.Jit's stable bucket sort within blocks (``block_mkperm``, the one its
    evaluated calls use): 4 ms for the 3.7 M rays of a 640x360 pass of 16 spp, against
    22 ms for a counting sort by atomic increments."""
    across, along, up = axes
    elevation = dr.floor((dr.dot(d, up) + 1) * (ELEVATION_BINS / 2))
    # A NaN direction (0/0, whose plain query misses) goes to bin 0: dr.clip keeps a NaN,
    # whose bucket would lie beyond the sort's and make it write out of bounds.
    elevation = mi.UInt32(dr.minimum(dr.select(elevation >= 0, elevation, 0),
                                     ELEVATION_BINS - 1))
    quadrant = (dr.select(dr.dot(d, across) >= 0, mi.UInt32(1), 0)
                + dr.select(dr.dot(d, along) >= 0, mi.UInt32(2), 0))
    bucket = dr.select(active, elevation * AZIMUTH_BINS + quadrant,
                       ELEVATION_BINS * AZIMUTH_BINS)
    return dr.detail.block_mkperm(bucket, BLOCK, BUCKETS)


def field_axes(fields):
    """The first of ``fields``' unit world-space x, y and up axes (the world's without a
    field), as opaque ``mi.Vector3f``: the frame of :func:`direction_order`."""
    axes = (fields[0].world_axes() if fields
            else [mi.ScalarVector3f(axis) for axis in ((1, 0, 0), (0, 1, 0), (0, 0, 1))])
    axes = [mi.Vector3f(axis) for axis in axes]
    dr.make_opaque(*axes)
    return axes


def ordered_rays(ray, active, axes):
    """``(order, rays, active)``: :func:`direction_order` of the evaluated wavefront
    ``ray`` and its rays and mask (one per ray, or one value) in that order."""
    active = mi.Bool(active) | dr.zeros(mi.Bool, dr.width(ray.o))
    order = direction_order(ray.d, active, axes)
    return order, dr.gather(mi.Ray3f, ray, order), dr.gather(mi.Bool, active, order)


def in_direction_order(trace, ray, active, axes):
    """``trace(ray, active)`` (a Dr.Jit array or Mitsuba struct per ray) of the evaluated
    wavefront ``ray``, traced in :func:`direction_order` and returned in the rays' own
    order; ``active`` a mask per ray or one value."""
    order, ordered, ordered_active = ordered_rays(ray, active, axes)
    traced = trace(ordered, ordered_active)
    result = dr.zeros(type(traced), dr.width(order))
    dr.scatter(result, traced, order)
    return result
