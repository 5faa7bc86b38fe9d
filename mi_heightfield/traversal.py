"""The stackless maximum-mipmap traversal: one ``dr.while_loop`` per ray wavefront.

Rays are given in *grid space*: ``x`` in ``[0, nx]`` and ``y`` in ``[0, ny]`` are cell units
(cell ``(ix, iy)`` is ``[ix, ix+1] x [iy, iy+1]``), ``z`` is raw height (see
:mod:`mi_heightfield.mipmap`). The grid transform is affine, so the ray parameter ``t``
is the same as in world space.

Each lane holds one node ``(level, ix, iy)`` of the mipmap and the parameter ``s`` where
the ray currently is inside it. The traversal visits every second level (0, 2, 4, ... and
the top, the levels the mipmap stores, see :data:`mi_heightfield.mipmap.LEVELS_PER_STEP`):
a node has 4 x 4 children (2 x 2 below an odd top). A low ray that creeps over the ground
then climbs and refines half as often as in the paper's quadtree, whose "one level up
when the parent changes" makes such a ray go up every second cell and straight back
down: shadow rays towards a sun 15° up take 43 instead of 72 packet iterations on the
1024² DEM, 1.5x (1024²) to 2.6x (4096²) their speed.

One iteration looks at the ray's stretch ``[s, s_exit]`` inside the node; the lowest z of
that stretch (an end point, the ray is straight) is compared with the node's maximum:

* above the maximum (or, from level ``MIN_LEVEL`` up, below the minimum): the node is
  skipped. The lane steps to the neighbour across the
  exit face, and goes *up to the parent's level* when that neighbour has a different
  parent (the policy the paper found best; going up only then also saves iterations),
  or when a rising ray crosses into the neighbour above the parent's maximum: it stays
  above the parent, whose other children it then need not visit. The parent's maximum
  is the node's own bound, carried from the refinement that entered the children (and
  fetched once for the start cell), so climbing costs no gather; after going up it is
  unknown until the next refinement. Measured against going up only when the parent
  changes (same hits, packet iterations and speed): shadow rays at 15° / 30° / 60° on
  the 1024² DEM 38.9 → 36.8 / 33.6 → 30.6 / 22.6 → 18.8 iterations, 1.01 / 1.03 / 1.12x
  (1.06 / 1.16 / 1.33x on the 512² fBm), bounce rays 0.94-1.09x, camera rays 0.96x;
* at or below it, above level 0: the lane refines to the child that contains the ray
  at the point where it sinks below the node's maximum;
* at level 0 the cell's surface is intersected by the leaf, which fetches the four
  corner heights itself (a cell's maximum is not stored); a hit ends the lane, otherwise
  it steps on.

Where a lane starts: a ray whose origin lies inside the field's box (a bounce or shadow
ray from a surface point, a ray under water) starts in its origin's cell at level 0,
and the stepping climbs only as high as the ray's clearance allows; a ray
from outside starts at the root, where it enters the box. Starting from the root, a
surface ray spent its first ``K`` iterations (10 at 1024^2) descending to the cell it
started in; measured on bounce and shadow rays from the DEM at 1024^2, the start in the
cell takes 10 iterations off every such ray and 1.0-1.2x its time (the descent's
iterations are the cheap ones: few gathers, all of them to the same top nodes). A ray
from a point in the air above its cell's parent (a camera inside the box, lower than the
highest peaks) starts at the root after all: from its cell it would walk cell by cell
until the parent changes (a sinking ray never clears its parent, a rising one climbs
only one level so, after which the grandparent's maximum is unknown), while from the
root it refines straight into the coarsest node it is not above. Camera rays of a low
view over the 1024^2 fields (the camera 0.2-0.26 high in a box 0.3 high) then take
15.0-18.6 instead of 22.5-23.9 iterations on the DEM, 1.43-1.48x as fast, and 1.02-1.30x
on fBm, with the same hits; surface rays keep their iterations to 0.1. Finding that node
before the loop instead (a climb over the origin's ancestors, one gather each) saves
another 1-3 iterations per ray, but no time (0.95-1.03x).

The exact leaves are screened in float32 first (:func:`screen_cell`): the double-precision
solve runs only in lanes whose ray may cross the cell's surface, and is skipped by a
packet in which no lane needs it. A creeping ray's cells are mostly clear misses, so the
``bilinear`` leaf, whose solve (a square root, two roots with a Newton step each, in
float64) is the dearest part of an iteration, traces bounce and low-sun shadow rays
1.3-1.45x as fast at 1024^2; the ``triangles`` leaf's solve is cheap, and gained 0-4% on
AVX-512, but 1.16-1.25x on an AVX2 CPU (AMD Zen 3, with the sure crossings below). Where
the float32 gap shows that the ray surely crosses the cell's surface
(:func:`sure_crossing`), the loop needs no solve either: a shadow ray is blocked, whatever
the root, and a nearest-hit ray, which visits cells front to back, has its hit in this
cell; it ends, and is solved after the loop with the other such lanes, in full packets
(the same call on the same cell, so the same bits). On the 1024^2 DEM's shadow rays at
15 / 30 / 60 degrees that makes the ``bilinear`` leaf 1.22 / 1.19 / 1.07x as fast and the
``triangles`` leaf 1.10 / 1.07 / 1.04x (1.03 / 1.02 / 1.00x on the AVX2 target): most
solves of a blocked ray are in the cell where it crosses. Camera rays, whose packets ran
the solve in 30% of their iterations (almost only in the hit cell), now run it in 1-2%:
``bilinear`` 1.18x as fast (1.11x on the AVX2 target), ``triangles`` 1.08x (1.00x),
bounce rays 1.10x and 1.01-1.04x (1.02x and 0.96-1.00x).

A shadow ray may be judged before the loop from two of its points
(:func:`crossing_between_ends`): one that starts surely under the surface and, inside the
field, rises above its highest sample or leaves it surely above its surface has crossed
it. Mitsuba's ``spawn_ray`` starts a shadow ray under the surface where it points into a
slope facing away from the light (41% / 31% / 8% of the rays towards a sun 15 / 30 / 60
degrees up on the 1024^2 DEM); such a ray travels under the ground, cell by cell, until it
comes out (15 iterations on average). Those are blocked without a step: 1.26 / 1.18 / 1.02x
the speed on the DEM, 1.17 / 1.05 / 0.97x on fBm (AVX2 target 1.30 / 1.15 / 0.98x and
1.18 / 1.04 / 0.94x). ``hf_path`` traces no such ray (its BSDF is zero there), so its
frames gain nothing (0.99-1.00x); rays from a sea floor under a water surface do
(``water.xml`` 1.03x).

Level of detail (off unless a ``footprint`` is given): a node that the ray sinks into is
accepted as solid instead of refined when it looks smaller than the ray's cone (a
pixel's footprint) in width *and* in height: ``2^L`` cells below ``footprint[0] * t`` and
its height range (maximum minus minimum, so from ``MIN_LEVEL`` up) below
``footprint[1] * t``. The paper's LOD
tests the width alone; a wide flat-topped box over rough ground then swallows rays that
skim the ground at a grazing angle, and silhouettes grow by many pixels. With both
bounds the box lies within about a footprint of the surface in every direction, so the
image moves by about a pixel at most. The hit is where the ray enters the node's top,
reported on the cell below that point, and only where the surface there faces the ray
(:func:`_faces_ray`); a node whose point below is turned away is refined.

Robustness: the node is tracked by integer coordinates, never re-derived from a floored
position after a step; a step sets the exit axis exactly and keeps the other; only a
refinement floors a position, clamps it to the parent's children, and within the slack of
a child boundary takes the child the ray enters first. Direction components too small to
move the ray by a fraction of the slack across the whole box (``TINY_RELATIVE``, at least
the smallest normal float, ``TINY_FLOOR``) are replaced by that signed amount before the
reciprocal, so ``-0.0`` never produces NaN, nor a huge height range a step through a face
the ray never reaches. The skip test has a tolerance of ``2^-20`` of the height range; node faces,
the bounding box and the leaves' in-cell tests are widened by :func:`grid_slack`, a
ray that leaves the box within the slack of a face still visits the neighbour, and one
that crosses a node's two exit faces within the slack of each other, the nearer one on
the field's border, goes on across the other (a ray aimed at a border vertex), so float32
rounding can only cause extra work, never a leak. The entry into the box and the exact
leaves are computed in float64 from the ray as given, so neither a far origin nor a
grazing angle moves a hit.

Every node is processed at most once per ray and the ray crosses at most
``ceil(nx / 2^L) + ceil(ny / 2^L) + 1`` nodes of level ``L``, so a lane ends after at most
:func:`iteration_bound` iterations; the loop also stops there, whatever happens, and
reports such lanes as ``exhausted`` (tests assert there are none).
"""

from dataclasses import dataclass, fields

import drjit as dr
import mitsuba as mi

from .leaf import CELL_SLACK
from .minmax import fast_clip, fast_max, fast_min
from .mipmap import LEVELS_PER_STEP, MIN_LEVEL, tiled_index, tiled_size, tiles_across
from .surface import cell_corners, height_and_slopes

#: A direction component below this fraction of the ray's largest one, times the slack
#: over the box's extent, is replaced by it: across the whole box the ray then drifts by
#: at most 2^-20 of the slack, whatever the height range.
TINY_RELATIVE = 2.0 ** -20
#: The least replacement: the smallest normal float32, whose reciprocal is finite.
TINY_FLOOR = 2.0 ** -126
SKIP_TOLERANCE = 2.0 ** -20
#: The least direction component in the float64 entry into the box: its reciprocal is
#: finite, and it moves a ray by less than 2^-900 over any distance below 2^100.
CLIP_TINY = 2.0 ** -1000


def grid_slack(nx, ny):
    """Tolerance in cell units for in-cell tests and node faces on an ``nx x ny`` grid.

    Grid-space positions are float32 numbers up to ``max(nx, ny)``, so they carry an
    absolute rounding error of a few ulps of that size; a ray exactly on the field's border
    (or on a cell edge) must not fall through that gap.
    """
    return CELL_SLACK + 4 * max(nx, ny) * 2.0 ** -24


def iteration_bound(nx, ny, top):
    """Upper bound on loop iterations for one ray over ``nx x ny`` cells, ``top`` levels.

    Twice the number of nodes a straight ray can touch (summed over all levels), plus
    the refinements, with a small constant for corner crossings.
    """
    crossed = sum(((nx + (1 << level) - 1) >> level) + ((ny + (1 << level) - 1) >> level) + 1
                  for level in range(top + 1))
    return 2 * crossed + 2 * (top + 1) + 16


@dataclass
class TraversalResult:
    """Per-ray outcome of :func:`traverse` (all Dr.Jit arrays, one entry per ray)."""
    hit: mi.Bool          # the ray hit the surface within [tmin, tmax]
    t: mi.Float           # hit distance in the ray's parameter (inf on a miss)
    cell_x: mi.Int32      # hit cell (ix, iy); 0 on a miss
    cell_y: mi.Int32
    u: mi.Float           # in-cell coordinates of the hit, [0, 1] (up to the leaf slack)
    v: mi.Float
    iterations: mi.UInt32  # loop iterations the ray took
    exhausted: mi.Bool    # still running when the iteration bound stopped the loop


@dataclass
class GridConstants:
    """The mipmap's sizes and bounds as opaque values (one kernel for every field size), or
    as one value per lane for a table of fields (:mod:`mi_heightfield.field_table`)."""
    nx: mi.Int32
    ny: mi.Int32
    sample_tiles: mi.Int32  # tiles per row of samples
    top: mi.Int32
    top_offset: mi.Int32  # where the top level starts in the maxima
    cell_offset: mi.Int32  # level 0's (virtual) start
    minima_shift: mi.Int32  # a level's start in the minima, relative to the maxima
    z_lo: mi.Float
    z_hi: mi.Float
    tolerance: mi.Float
    slack: mi.Float
    tiny: mi.Float64  # the least direction component per unit of the largest
    bound: mi.UInt32
    sample_base: mi.UInt32 = None  # where the samples start (a table's; None: at 0)

    @staticmethod
    def values(mip):
        """The constants of ``mip`` as Python numbers, by field name (without
        ``sample_base``)."""
        lo, hi = mip.height_range
        span = max(abs(lo), abs(hi), hi - lo, 1e-30)
        tolerance = SKIP_TOLERANCE * span
        slack = grid_slack(mip.nx, mip.ny)
        extent = mip.nx + mip.ny + (hi - lo) + 2 * tolerance  # at least the box's diagonal
        return dict(nx=mip.nx, ny=mip.ny, sample_tiles=mip.sample_tiles, top=mip.top,
                    top_offset=mip.level_offsets[mip.top], cell_offset=mip.level_offsets[0],
                    minima_shift=mip.minima_shift, z_lo=lo - tolerance, z_hi=hi + tolerance,
                    tolerance=tolerance, slack=slack, tiny=TINY_RELATIVE * slack / extent,
                    bound=iteration_bound(mip.nx, mip.ny, mip.top))

    @staticmethod
    def of(mip):
        kinds = {f.name: f.type for f in fields(GridConstants)}
        return GridConstants(**{name: dr.opaque(kinds[name], value)
                                for name, value in GridConstants.values(mip).items()})


def unpacked_cell(index, nx):
    """``(ix, iy)`` of the cell index ``iy * nx + ix`` (``nx`` opaque, so that one kernel
    serves every grid size), in the index's own integer type. The division is done in
    float64 (exact below 2^31 cells): an integer division by an opaque value traps (SIGFPE)
    in lanes where it reads 0, as masked lanes of a Dr.Jit call do."""
    kind = type(index)
    iy = kind(dr.floor((mi.Float64(index) + 0.5) / mi.Float64(nx)))
    return index - iy * kind(nx), iy


def _safe_direction(d, k):
    """Float64 ``d`` with its components too small for a reciprocal (see
    :data:`TINY_RELATIVE`) replaced by the signed least one."""
    largest = fast_max(fast_max(dr.abs(d.x), dr.abs(d.y)), dr.abs(d.z))
    tiny = fast_max(largest * k.tiny, TINY_FLOOR)
    return mi.Vector3d([dr.select(dr.abs(c) < tiny, dr.copysign(tiny, c), c) for c in d])


def clip_to_grid(o, d, inv, k, tmin, tmax):
    """Parameter range ``[t_lo, t_hi]`` of the ray inside the grid's bounding box.

    Generic in precision: the traversal calls it in float64, so that a ray from far away
    enters the box where it really does (float32 would misplace a ray from 1e5 away by
    ~1e-2 of its length unit).
    """
    slack, Float, Vector = type(tmin)(k.slack), type(tmin), type(o)
    z_lo, z_hi = Float(k.z_lo), Float(k.z_hi)
    # The box's height widened by the rounding of the entry's o.z + t d.z (2^-52 of the
    # magnitudes involved): a flat field's box (heights all 0: 2e-36 high) is thinner than
    # that, and a ray's stretch inside it would have no length for a search to sample.
    blur = (2 * dr.abs(o.z) + dr.abs(z_lo) + dr.abs(z_hi)) * 2.0 ** -50
    lo = Vector(-slack, -slack, z_lo - blur)
    hi = Vector(Float(k.nx) + slack, Float(k.ny) + slack, z_hi + blur)
    return box_interval(lo, hi, o, inv, tmin, tmax)


def box_interval(lo, hi, o, inv, t_min, t_max):
    """``[t_lo, t_hi]``: the part of ``[t_min, t_max]`` where the ray ``o + t d`` (``inv =
    1 / d``) is inside the box ``[lo, hi]`` (empty where ``t_lo > t_hi``); the box has as
    many axes as ``lo`` (a rectangle is a slab in z)."""
    t_lo, t_hi = t_min, t_max
    for axis in range(len(lo)):
        t_a, t_b = (lo[axis] - o[axis]) * inv[axis], (hi[axis] - o[axis]) * inv[axis]
        t_lo = fast_max(fast_min(t_a, t_b), t_lo)
        t_hi = fast_min(fast_max(t_a, t_b), t_hi)
    return t_lo, t_hi


@dataclass
class _NodeStep:
    """What one traversal iteration found at its node, and how the lane moves on."""
    found: mi.Bool     # the leaf (or level of detail) hit the surface here
    t: mi.Float        # the hit's t, cell and (u, v) where found
    u: mi.Float
    v: mi.Float
    cell_x: mi.Int32
    cell_y: mi.Int32
    following: tuple   # the lane's next (on, s, level, offset, ix, iy, parent_top)


def _start_cell(o, back_x, back_y, k):
    """The cell holding grid point ``o``; within the slack of an edge, the one the ray
    is in first (as a refinement chooses a child: ``back`` is the slack against the
    ray's direction)."""
    x = dr.clip(mi.Int32(dr.floor(o.x - back_x)), 0, k.nx - 1)
    y = dr.clip(mi.Int32(dr.floor(o.y - back_y)), 0, k.ny - 1)
    return x, y


SCREEN_REACH = 2.0 ** -16  # relative widening of the screened ray interval
SCREEN_MARGIN = 16  # the screen's height margin, in units of the skip tolerance


def screen_cell(leaf, o, d, inv, ix, iy, corners, s_lo, s_hi, k):
    """False where the float32 ray ``o + s d`` surely misses cell ``(ix, iy)``'s surface.

    The double-precision leaf accepts roots within ``[s_lo, s_hi]`` and up to ``k.slack``
    outside the cell. Here the ray's interval over the cell's rectangle widened by twice
    the slack is clipped to ``[s_lo, s_hi]``, and the leaf's gap
    (the ray's height over the surface) is evaluated at both ends and at its one interior
    extremum: where all three lie above a margin, or all below minus the margin, the
    continuous gap has no root there. The margin covers float32 rounding of positions
    (up to the slack times the cell's height range, also the gap between the two
    triangles' planes within the slack of the diagonal) and of the heights (16 times the
    skip tolerance), so a cell is only screened out where the exact leaf finds nothing.
    """
    p = mi.Vector3f(o.x - mi.Float(ix), o.y - mi.Float(iy), o.z)
    reach = 2 * k.slack
    s_a, s_b = box_interval((-reach, -reach), (1 + reach, 1 + reach), p, inv, s_lo, s_hi)
    s_c = leaf.gap_extremum(p, d, corners)
    s_c = dr.select(dr.isfinite(s_c), fast_clip(s_c, s_a, s_b), s_a)
    gaps = [leaf.gap(p, d, corners, s) for s in (s_a, s_b, s_c)]
    margin = screen_margin(corners, k)
    above = (gaps[0] > margin) & (gaps[1] > margin) & (gaps[2] > margin)
    below = (gaps[0] < -margin) & (gaps[1] < -margin) & (gaps[2] < -margin)
    return (s_a <= s_b) & ~above & ~below


def sure_crossing(leaf, o, d, inv, ix, iy, corners, s_lo, s_hi, k):
    """True where the float32 ray ``o + s d`` surely crosses cell ``(ix, iy)``'s surface at
    some ``s`` strictly inside ``[s_lo, s_hi]``.

    The counterpart of :func:`screen_cell`: the gap (the ray's height over
    the surface) is evaluated where the ray enters and leaves the cell's rectangle shrunk
    by twice the slack, within ``[s_lo, s_hi]`` (which the caller shrinks inside the ray's
    ``[tmin, tmax]``); above the screen's margin at one end and below minus it at the other,
    the continuous gap of the true ray has a root in between, inside the cell and the ray's
    range (the margin covers float32 rounding as in :func:`screen_cell`, the inset the
    rounding of positions). The double-precision leaf would find a root there as well, so
    a shadow ray is blocked without it, and a nearest-hit ray's solve can wait until the
    loop is done.
    """
    p = mi.Vector3f(o.x - mi.Float(ix), o.y - mi.Float(iy), o.z)
    inset = 2 * k.slack
    s_a, s_b = box_interval((inset, inset), (1 - inset, 1 - inset), p, inv, s_lo, s_hi)
    gap_a, gap_b = (leaf.gap(p, d, corners, s) for s in (s_a, s_b))
    margin = screen_margin(corners, k)
    return (s_a < s_b) & (((gap_a > margin) & (gap_b < -margin))
                          | ((gap_a < -margin) & (gap_b > margin)))


def sample_corners(mip, k, ix, iy, fetch):
    """Corner heights ``(h00, h10, h01, h11)`` of cell ``(ix, iy)``: from ``mip``'s own
    ``corners`` where it reads its samples elsewhere (a merged grid of tiles, from the
    tiles', :mod:`mi_heightfield.merged_grid`), else from its tiled samples."""
    own = getattr(mip, 'corners', None)
    if own is not None:
        return own(ix, iy, fetch)
    return cell_corners(mip.samples, k.sample_tiles, ix, iy, fetch, k.sample_base)


def crossing_between_ends(leaf, mip, o, d, inv, s_lo, s_hi, active, k):
    """True where the float32 ray ``o + s d`` surely crosses the surface at some ``s``
    strictly inside ``[s_lo, s_hi]``, told from two of its points before any traversal
    (the any-hit kernel's early out).

    The first point is where the ray, within ``[s_lo, s_hi]``, enters the field's rectangle
    shrunk by twice the slack; its gap (height over its cell's surface) beyond the screen's
    margin says on which side of the surface the ray starts. A ray that starts surely under
    the surface and rises, still inside the rectangle, to the screen's margin above the
    field's box has crossed the surface in between; so has one that starts surely above it
    and sinks below the box. One that starts under the surface and leaves the rectangle
    surely above its surface there has crossed it too (the gap, continuous along the ray,
    changes sign; its end cell is fetched only in packets that hold such a ray). Mitsuba's
    ``spawn_ray`` starts a shadow ray under the surface where its direction points into it
    (a slope facing away from the light): such rays travel under the ground until they
    come out, and are blocked here without a step.
    """
    inset = 2 * k.slack
    s_a, s_b = box_interval((inset, inset), (mi.Float(k.nx) - inset, mi.Float(k.ny) - inset),
                            o, inv, s_lo, s_hi)
    inside = active & (s_a < s_b)

    def gap_at(s, fetch):
        point = mi.Point3f(dr.fma(d.x, s, o.x), dr.fma(d.y, s, o.y), dr.fma(d.z, s, o.z))
        ix, iy = _start_cell(point, 0, 0, k)
        corners = sample_corners(mip, k, ix, iy, fetch)
        cell_point = mi.Vector3f(point.x - mi.Float(ix), point.y - mi.Float(iy), point.z)
        return leaf.gap(cell_point, d, corners, mi.Float(0)), screen_margin(corners, k)

    gap_a, margin_a = gap_at(s_a, inside)
    under = inside & (gap_a < -margin_a)
    over = inside & (gap_a > margin_a)
    # Where the ray is the margin beyond the box (above it rising, below it sinking), from
    # its own d.z: ``inv.z`` is that of the replaced component where d.z is tiny (a field
    # of raw heights 1e-12 scaled 1e12), steeper than the ray, and had judged rays that
    # stay over the surface to sink through it (9% of the shadow rays blocked in vain).
    # A d.z of 0 gives no finite level crossing, so no early judgement.
    rising = d.z > 0
    beyond = SCREEN_MARGIN * k.tolerance
    level = dr.select(rising, k.z_hi + 2 * beyond, k.z_lo - 2 * beyond)
    s_c = (level - o.z) / d.z
    leaves_box = (s_c > s_a) & (s_c < s_b)
    crossed = leaves_box & ((under & rising) | (over & ~rising))

    def above_at_end(s_b, fetch):
        gap_b, margin_b = gap_at(s_b, fetch)
        return fetch & (gap_b > margin_b)

    ends_open = under & ~crossed & dr.isfinite(s_b)
    return crossed | dr.if_stmt(args=(s_b, ends_open), cond=ends_open, true_fn=above_at_end,
                                false_fn=lambda *_: mi.Bool(False),
                                label='heightfield_crossing_between_ends')


def screen_margin(corners, k):
    """The float32 gap's error bound over a cell (see :func:`screen_cell`)."""
    h00, h10, h01, h11 = corners
    low = fast_min(fast_min(h00, h10), fast_min(h01, h11))
    high = fast_max(fast_max(h00, h10), fast_max(h01, h11))
    return dr.fma(8 * k.slack, high - low, SCREEN_MARGIN * k.tolerance)


def _no_hit(*_):
    """``(found, t, u, v)`` of a branch that intersects nothing."""
    return mi.Bool(False), mi.Float(0), mi.Float(0), mi.Float(0)


def _coarse_point(x0, y0, x1, y1, o, d, s_sink):
    """Where a node accepted as solid is hit, at ``s_sink``: ``(cell_x, cell_y, u, v)``,
    the cell under that point (clamped into the node) and the point's position in it."""
    gx, gy = dr.fma(d.x, s_sink, o.x), dr.fma(d.y, s_sink, o.y)
    cx = dr.clip(mi.Int32(dr.floor(gx)), x0, x1 - 1)
    cy = dr.clip(mi.Int32(dr.floor(gy)), y0, y1 - 1)
    return cx, cy, dr.clip(gx - mi.Float(cx), 0, 1), dr.clip(gy - mi.Float(cy), 0, 1)


def _faces_ray(corners, u, v, o, d, s_sink):
    """Whether the bilinear patch over ``corners`` faces the ray at ``(u, v)``: the ray,
    at ``s_sink``, is on one side of the surface there and heads towards it (the sign of
    the height gradient's ``dz - dh/du dx - dh/dv dy``). A level-of-detail hit reports the
    surface under the ray's entry into the node's box, and that point may lie on a slope
    turned away from the ray, hidden behind the box's top (at 4 pixels, a tenth of the
    hits of an oblique view of fBm faced away, and shaded black)."""
    height, slope_u, slope_v = height_and_slopes('bilinear', corners, u, v)
    approach = d.z - dr.fma(slope_u, d.x, slope_v * d.y)
    above = dr.fma(d.z, s_sink, o.z) >= height
    return dr.select(above, approach < 0, approach > 0)


def traverse(mip, leaf, o, d, tmin, tmax, active=True, footprint=None, any_hit=False,
             counters=None, constants=None, near_start=None):
    """Nearest hit of grid-space rays ``o + t d``, ``tmin <= t <= tmax``, with the field.

    ``leaf`` is one of the intersectors of :mod:`mi_heightfield.leaf`. The traversal
    visits cells front to back, so the first hit found is the nearest one and the lane
    stops there: the same call serves closest-hit queries and shadow tests.

    From level ``MIN_LEVEL`` up a node is also skipped when the ray passes entirely
    *under* its minimum, so rays travelling below the surface (beside the field's border,
    through water, from a camera underneath) skip empty space as well.

    ``footprint``, a pair (cells, raw height units) per unit of ``t``, per ray or one value,
    turns on level of detail (see the module docstring); ``None`` keeps the traversal
    exact and its kernel free of the test.

    Where a ray surely crosses a cell's surface (:func:`sure_crossing`), the exact leaves'
    solve is left out of the loop: the lane ends there, marked by ``t = -inf``, and is
    solved after it.

    ``any_hit=True`` asks only whether the ray is blocked (shadow rays): the loop then
    carries no hit distance, cell or ``(u, v)``, marks a blocked lane by an infinite
    ``s``, and a sure crossing blocks it without any solve; a ray whose two ends show that
    it crosses the surface (:func:`crossing_between_ends`) does not enter the loop. The
    result's ``t`` is then 0 where blocked and inf elsewhere, its cell and ``(u, v)`` are
    zero.

    ``counters``, a :class:`mi_heightfield.counters.TraversalCounters`, is filled with what
    every iteration did (a profile; ``None`` keeps the counting out of the kernel).

    ``constants``, :class:`GridConstants` of one value per lane, traces each lane in its
    own field of a table (:mod:`mi_heightfield.field_table`), whose arrays ``mip`` then
    holds; ``None`` takes ``mip``'s own, opaque.
    """
    k = GridConstants.of(mip) if constants is None else constants
    # The ray enters in double precision, the exact leaves run in double precision on the
    # ray as given, and the traversal in between in float32.
    o64, d64 = mi.Point3d(o), mi.Vector3d(d)
    o, d = mi.Point3f(o64), mi.Vector3f(d64)
    d_safe64 = _safe_direction(d64, k)
    d_safe = mi.Vector3f(d_safe64)
    inv = dr.rcp(d_safe)
    # The entry and exit from the float64 direction: where z is scaled far more than x and
    # y (a tiny height scale), the float32 direction's rounding would misplace the entry by
    # more than the box's whole height. Only components below CLIP_TINY are replaced here:
    # the traversal's replacement is relative to the largest component, and at a height
    # scale of 1e-13 it moved a vertical ray from 3 world units above the field by 7 cells
    # before the box (a tenth of the rays missed, all at 1e-15; inside the box it moves by
    # 1e-13 cells).
    d_clip64 = mi.Vector3d([dr.select(dr.abs(c) < CLIP_TINY, dr.copysign(CLIP_TINY, c), c)
                            for c in d64])
    t_lo64, t_hi64 = clip_to_grid(o64, d64, dr.rcp(d_clip64), k, mi.Float64(tmin),
                                  mi.Float64(tmax))
    active = mi.Bool(active) & (t_lo64 <= t_hi64)
    # Restart the ray at its entry into the box: positions stay within the grid's
    # magnitude, whatever the origin's, and s = t - t_lo.
    t_lo64 = dr.select(active, t_lo64, 0)
    t_lo = mi.Float(t_lo64)
    # Clamped into the box: the float64 entry point is off by rounding in the origin's
    # magnitude (1e-15 of it), which may exceed a flat field's slab (heights all 0: a box
    # 2e-36 high) and leave the float32 ray above or below it.
    entry = dr.fma(d64, t_lo64, o64)
    o = mi.Point3f(dr.clip(mi.Float(entry.x), -k.slack, mi.Float(k.nx) + k.slack),
                   dr.clip(mi.Float(entry.y), -k.slack, mi.Float(k.ny) + k.slack),
                   dr.clip(mi.Float(entry.z), k.z_lo, k.z_hi))
    s_end = mi.Float(dr.select(active, t_hi64 - t_lo64, 0))
    # Roots are accepted over the ray's own [tmin, tmax], not the box's: a hit at the very
    # bottom (or side) of the box may round to just outside it.
    s_min, s_max = mi.Float(tmin - t_lo64), mi.Float(tmax - t_lo64)
    # The ray's range inside the box. The float32 screening of a cell considers the ray a
    # little beyond it (see screen_cell); a sure crossing must lie as surely inside it
    # (the box bounds it where tmax is infinite) as the screen's interval lies outside.
    s_lo_near, s_hi_near = dr.maximum(s_min, 0), dr.minimum(s_max, s_end)
    s_lo_screen = s_lo_near - SCREEN_REACH * (1 + dr.abs(s_min))
    s_hi_screen = s_hi_near + SCREEN_REACH * (1 + dr.abs(s_end))
    s_lo_inside = s_lo_near + SCREEN_REACH * (1 + dr.abs(s_min))
    s_hi_inside = s_hi_near - SCREEN_REACH * (1 + dr.abs(s_hi_near))
    step_x = dr.select(d_safe.x > 0, mi.Int32(1), mi.Int32(-1))
    step_y = dr.select(d_safe.y > 0, mi.Int32(1), mi.Int32(-1))
    descending = d_safe.z < 0
    # The slack against the ray's direction: where a position lies within it of a cell
    # or child boundary, the cell the ray is in first is taken.
    back_x = mi.Float(step_x) * k.slack
    back_y = mi.Float(step_y) * k.slack

    # The last node index along x and y at a level: ceil(n / 2^level) - 1 in one shift.
    last_x, last_y = k.nx - 1, k.ny - 1

    def level_widths(level):
        return (last_x >> level) + 1, (last_y >> level) + 1

    def level_size(level):
        # The level's values in whole tiles (see mi_heightfield.mipmap).
        return tiled_size(*level_widths(level))

    def node_index(ix, iy, width):
        # Where node (ix, iy) of a stored level ``width`` nodes wide lies from its start.
        return tiled_index(ix, iy, tiles_across(width))

    def corners_at(ix, iy, fetch=True):
        return sample_corners(mip, k, ix, iy, fetch)

    exact = getattr(leaf, 'exact', False)
    if exact:
        def solve_leaf(ix, iy, h00, h10, h01, h11):
            # Solve for the absolute t in float64 from the original origin: the hit point is
            # then accurate to ~1e-15 cells, wherever the ray started and however grazing
            # it is (float32 would put it off by up to ~1e-5 cells at the field's border).
            p = mi.Vector3d(o64.x - mi.Float64(ix), o64.y - mi.Float64(iy), o64.z)
            corners = [mi.Float64(h) for h in (h00, h10, h01, h11)]
            found, t, u, v = leaf(p, d64, *corners, mi.Float64(tmin), mi.Float64(tmax), None,
                                  mi.Float64(k.slack))
            return found, mi.Float(t), mi.Float(u), mi.Float(v)

        def solve_unless_crossing(ix, iy, *corners):
            # A ray that surely crosses the surface here has its hit in this cell: a
            # shadow ray is blocked, a nearest-hit ray ends and is solved after the loop
            # (marked by t = -inf).
            crossed = sure_crossing(leaf, o, d, inv, ix, iy, corners, s_lo_inside,
                                    s_hi_inside, k)
            if counters is not None:
                counters.solve(~crossed)
            found, t, u, v = dr.if_stmt(args=(ix, iy, *corners), cond=~crossed,
                                        true_fn=solve_leaf, false_fn=_no_hit,
                                        label='heightfield_leaf_exact')
            return found | crossed, dr.select(crossed, -dr.inf, t), u, v

        def run_leaf(s, s_exit, ix, iy):
            corners = corners_at(ix, iy)
            maybe = screen_cell(leaf, o, d, inv, ix, iy, corners, s_lo_screen, s_hi_screen, k)
            return dr.if_stmt(args=(ix, iy, *corners), cond=maybe,
                              true_fn=solve_unless_crossing,
                              false_fn=_no_hit, label='heightfield_leaf_solve')
    else:
        def run_leaf(s, s_exit, ix, iy):
            h00, h10, h01, h11 = corners_at(ix, iy)
            p = mi.Vector3f(dr.fma(d.x, s, o.x) - mi.Float(ix),
                            dr.fma(d.y, s, o.y) - mi.Float(iy), dr.fma(d.z, s, o.z))
            found, s_leaf, u, v = leaf(p, d, h00, h10, h01, h11, s_min - s, s_max - s,
                                      s_exit - s, None)
            return found, t_lo + (s + s_leaf), u, v

    def step_node(on, s, level, offset, ix, iy, parent_top):
        """One iteration's look at node ``(level, ix, iy)``: a :class:`_NodeStep`."""
        size = mi.Int32(1) << level
        x0, y0 = ix << level, iy << level
        x1, y1 = dr.minimum(x0 + size, k.nx), dr.minimum(y0 + size, k.ny)
        # Exit faces pushed out by the slack: rounding may only lengthen the stretch (and
        # the choice of the next neighbour stays right for rays along a face).
        face_x = (mi.Float(dr.select(step_x > 0, x1, x0)) - o.x) * inv.x
        face_y = (mi.Float(dr.select(step_y > 0, y1, y0)) - o.y) * inv.y
        sx = dr.fma(k.slack, dr.abs(inv.x), face_x)
        sy = dr.fma(k.slack, dr.abs(inv.y), face_y)
        s_exit = fast_max(fast_min(fast_min(sx, sy), s_end), s)

        # A cell (level 0) always goes to the leaf, which gathers its corners itself: the
        # steps above the cells then gather one value, the node's bound.
        at_leaf = level == 0
        width_x, width_y = level_widths(level)
        index = mi.UInt32(offset + node_index(ix, iy, width_x))
        top = dr.select(at_leaf, dr.inf, dr.gather(mi.Float, mip.maxima, index, on & ~at_leaf))
        z_low = dr.fma(d.z, dr.select(descending, s_exit, s), o.z)
        overlap = on & (z_low <= top + k.tolerance)
        z_now = dr.fma(d.z, s, o.z)
        # Where the ray enters the node's [bottom, top] slab (it may start above or below).
        s_sink = dr.select(descending & (z_now > top), (top - o.z) * inv.z, s)
        has_minimum = level >= MIN_LEVEL
        bottom = dr.select(has_minimum, dr.gather(mi.Float, mip.minima,
                                                  index - mi.UInt32(k.minima_shift),
                                                  on & has_minimum), -dr.inf)
        z_high = dr.fma(d.z, dr.select(descending, s, s_exit), o.z)
        overlap &= z_high >= bottom - k.tolerance
        s_sink = dr.select(~descending & (z_now < bottom), (bottom - o.z) * inv.z, s_sink)
        s_sink = fast_clip(s_sink, s, s_exit)

        if counters is not None:
            counters.cell_visit(overlap & at_leaf)
        found, t_leaf, u, v = dr.if_stmt(
            args=(s, s_exit, ix, iy), cond=overlap & at_leaf,
            true_fn=run_leaf, false_fn=_no_hit, label='heightfield_leaf')

        # Refine: enter the child holding the point where the ray enters the slab.
        refine = overlap & ~at_leaf
        if footprint is not None:
            # Small enough, and the ray really meets the box there: a ray that passes
            # under the field (below the node's minimum) must not hit its box.
            distance = t_lo + s_sink
            coarse = (refine & (mi.Float(size) < footprint[0] * distance)
                      & (top - bottom < footprint[1] * distance)
                      & (dr.fma(d.z, s_sink, o.z) >= bottom - k.tolerance))
            # The hit is on the cell under the entry point, and only where it faces the
            # ray; elsewhere the node is refined as without level of detail.
            cx, cy, cu, cv = _coarse_point(x0, y0, x1, y1, o, d, s_sink)
            corners = corners_at(cx, cy, coarse)
            coarse &= _faces_ray(corners, cu, cv, o, d, s_sink)
            found |= coarse
            t_leaf = dr.select(coarse, t_lo + s_sink, t_leaf)
            u, v = dr.select(coarse, cu, u), dr.select(coarse, cv, v)
            ix_hit, iy_hit = dr.select(coarse, cx, ix), dr.select(coarse, cy, iy)
            refine &= ~coarse
        else:
            ix_hit, iy_hit = ix, iy
        # The child level: the next visited level down (levels 0, 2, 4, ... and the top).
        child_level = dr.maximum(level - 1, 0) // LEVELS_PER_STEP * LEVELS_PER_STEP
        down = level - child_level
        # Within the slack of a child boundary, take the child the ray is in first: a lane
        # that starts one child early only steps on, one that starts late would skip a hit.
        # floor(position / child width) as an arithmetic shift of the floored position.
        cx = mi.Int32(dr.floor(dr.fma(d.x, s_sink, o.x) - back_x)) >> child_level
        cy = mi.Int32(dr.floor(dr.fma(d.y, s_sink, o.y) - back_y)) >> child_level
        children = (mi.Int32(1) << down) - 1  # the last child index within the node
        cx = dr.clip(cx, ix << down, dr.minimum((ix << down) + children, last_x >> child_level))
        cy = dr.clip(cy, iy << down, dr.minimum((iy << down) + children, last_y >> child_level))

        # Step: cross the exit face; go up to the parent's level when the parent changes.
        # The neighbours off the grid (a negative index wraps to a large unsigned one).
        off_x = mi.UInt32(ix + step_x) >= mi.UInt32(width_x)
        off_y = mi.UInt32(iy + step_y) >= mi.UInt32(width_y)
        # Within the slack of the node's corner the two faces may be crossed in either
        # order: where the nearer one leads off the grid, the ray goes on across the other,
        # into a node that may hold a root within the slack of that corner (a ray aimed
        # at a vertex on the field's border).
        at_corner = (face_y <= sx) & (face_x <= sy)
        leave_x = dr.select(at_corner & (off_x != off_y), off_y, sx <= sy)
        # The ray ends inside this node only if it ends before its true exit: a ray that
        # leaves the box within the slack of a face still visits the neighbour.
        ends = fast_min(face_x, face_y) >= s_end
        nx_ = ix + dr.select(leave_x, step_x, 0)
        ny_ = iy + dr.select(leave_x, 0, step_y)
        outside = dr.select(leave_x, off_x, off_y)
        up_shift = dr.minimum(level + LEVELS_PER_STEP, k.top) - level
        # The parent changes where the crossed index changes above the child bits.
        up = ((dr.select(leave_x, nx_ ^ ix, ny_ ^ iy) >> up_shift) != 0) & (level < k.top)

        # The lane's next node; a hit ends it.
        step = on & ~found & ~refine
        # The neighbour's stretch starts where the ray crosses the face, not at the
        # exit pushed out by the slack: its bounds then also hold at the crossing itself
        # (a ray that leaves a cell exactly through the lowest vertex of the next node
        # would otherwise pass under that node's minimum).
        s_cross = fast_max(dr.select(leave_x, face_x, face_y), s)
        # Climb as soon as a rising ray clears the parent where it crosses into the next
        # child: it stays above the parent, whose other children it need not visit.
        clears = (step & ~descending & (level < k.top)
                  & (dr.fma(d.z, s_cross, o.z) > parent_top + k.tolerance))
        if counters is not None:  # the indices of counters.OUTCOMES
            counters.outcome(on, level, dr.select(at_leaf, dr.select(found, 0, 1), dr.select(
                refine, 2, dr.select(up, 3, dr.select(clears, 4, 5)))))
        up |= clears
        next_s = dr.select(refine, s_sink, dr.select(step, s_cross, s))
        next_x = dr.select(refine, cx, dr.select(step, dr.select(up, nx_ >> up_shift, nx_), ix))
        next_y = dr.select(refine, cy, dr.select(step, dr.select(up, ny_ >> up_shift, ny_), iy))
        # Where the new level starts in `maxima`, updated instead of looked up: the stored
        # levels follow each other, each in whole tiles (level 0's start is virtual, the
        # first stored level's minus the cells' tiled size).
        next_offset = dr.select(refine, offset - level_size(child_level),
                                dr.select(step & up, offset + tiled_size(width_x, width_y), offset))
        next_level = dr.select(refine, child_level, dr.select(step & up, level + up_shift, level))
        # The parent's maximum is known after a refinement (this node's) and stays while
        # the lane steps among its children; after going up it is unknown.
        next_parent_top = dr.select(refine, top, dr.select(step & up, dr.inf, parent_top))
        following = (on & ~found & ~(step & (ends | outside)), next_s, next_level, next_offset,
                     next_x, next_y, next_parent_top)
        return _NodeStep(found=found, t=t_leaf, u=u, v=v, cell_x=ix_hit, cell_y=iy_hit,
                         following=following)

    zero_i = dr.zeros(mi.Int32, dr.width(active))
    # A ray that starts inside the box (bounces, shadow rays) starts in its origin's cell
    # rather than descending from the root; stepping then climbs only as far as it needs.
    start_x, start_y = _start_cell(o, back_x, back_y, k)
    inside = t_lo64 <= mi.Float64(tmin)
    # The start cell's parent's maximum, for climbing: the parent is a node of the first
    # stored level, which follows the (virtual) cells as every stored level follows the
    # one below (the rule a step up applies). A ray from the root has no parent.
    first = dr.minimum(k.top, LEVELS_PER_STEP)
    has_parent = active & inside & (k.top > 0)
    start_parent = dr.gather(mi.Float, mip.maxima, mi.UInt32(
        k.cell_offset + level_size(0) + node_index(start_x >> first, start_y >> first,
                                                    level_widths(first)[0])),
        has_parent)
    # A ray that starts in the air above that parent (from a camera, or an object, inside
    # the field's box) would walk from cell to cell until the parent changes (a sinking
    # ray never clears its parent, and a rising one climbs only one level that way); from
    # the root it refines straight into the coarsest node it is not above.
    in_air = has_parent & (o.z > start_parent + k.tolerance)
    has_parent &= ~in_air
    in_node = None
    if near_start is not None:
        # A ray started just before its hit (near_start) starts in its start point's node
        # of the first stored level when in the air there: it is close to the ground.
        in_node = in_air & mi.Bool(near_start) & (k.top > first)
    inside &= ~in_air if in_node is None else ~in_air | in_node
    level = dr.select(inside, 0, k.top + zero_i)
    offset = dr.select(inside, k.cell_offset, k.top_offset)
    x, y = dr.select(inside, start_x, 0), dr.select(inside, start_y, 0)
    if in_node is not None:
        level = dr.select(in_node, first, level)
        offset = dr.select(in_node, k.cell_offset + level_size(0), offset)
        x, y = dr.select(in_node, start_x >> first, x), dr.select(in_node, start_y >> first, y)
    start = (level, offset + zero_i, x, y, dr.select(has_parent, start_parent, dr.inf))

    def within_bound(on, *state):  # the iteration count is the last state variable
        return on & (state[-1] < k.bound)

    if any_hit:
        # Rays whose ends alone show a crossing are blocked without entering the loop. Their
        # far point may lie beyond the box (above its top), so it is sought over the ray's
        # own range, shrunk as for a sure crossing (an unbounded one stays unbounded).
        crossed = mi.Bool(False)
        if exact:
            s_ray_end = dr.select(dr.isinf(s_max), s_max,
                                  s_max - SCREEN_REACH * (1 + dr.abs(s_max)))
            crossed = crossing_between_ends(leaf, mip, o, d, inv, s_lo_inside, s_ray_end,
                                            active, k)

        def any_hit_body(on, s, level, offset, ix, iy, parent_top, it):
            if counters is not None:
                counters.begin_iteration(on, it)
            step = step_node(on, s, level, offset, ix, iy, parent_top)
            on, s, level, offset, ix, iy, parent_top = step.following
            return on, dr.select(step.found, dr.inf, s), level, offset, ix, iy, parent_top, it + 1

        state = (active & ~crossed, mi.Float(0), *start, mi.UInt32(0))
        on, s_last, _, _, _, _, _, it = dr.while_loop(
            state=state, cond=within_bound, body=any_hit_body,
            label='heightfield_any_hit', mode='symbolic',
            labels=('active', 's', 'level', 'offset', 'ix', 'iy', 'parent_top', 'iterations'))
        blocked = dr.isinf(s_last) | crossed
        return TraversalResult(hit=blocked, t=dr.select(blocked, 0, dr.inf), cell_x=zero_i,
                               cell_y=zero_i, u=mi.Float(0), v=mi.Float(0), iterations=it,
                               exhausted=on)

    def nearest_body(on, s, level, offset, ix, iy, parent_top, t_hit, cell, hu, hv, it):
        if counters is not None:
            counters.begin_iteration(on, it)
        step = step_node(on, s, level, offset, ix, iy, parent_top)
        t_hit = dr.select(step.found, step.t, t_hit)
        cell = dr.select(step.found, step.cell_y * k.nx + step.cell_x, cell)
        hu, hv = dr.select(step.found, step.u, hu), dr.select(step.found, step.v, hv)
        return (*step.following, t_hit, cell, hu, hv, it + 1)

    state = (active, mi.Float(0), *start, mi.Float(dr.inf), mi.Int32(zero_i),
             mi.Float(0), mi.Float(0), mi.UInt32(0))
    on, _, _, _, _, _, _, t_hit, cell, hu, hv, it = dr.while_loop(
        state=state, cond=within_bound, body=nearest_body,
        label='heightfield_traversal', mode='symbolic',
        labels=('active', 's', 'level', 'offset', 'ix', 'iy', 'parent_top', 't_hit',
                'hit_cell', 'u', 'v', 'iterations'))
    # A hit is the only way t_hit becomes finite (-inf: a sure crossing, solved below).
    cell_x, cell_y = unpacked_cell(cell, k.nx)
    if exact:
        # The lanes that ended at a sure crossing, solved together after the loop.
        deferred = t_hit == -dr.inf
        corners = corners_at(cell_x, cell_y, deferred)
        found, t, u, v = solve_leaf(cell_x, cell_y, *corners)
        t_hit = dr.select(deferred, dr.select(found, t, dr.inf), t_hit)
        hu, hv = dr.select(deferred, u, hu), dr.select(deferred, v, hv)
    hit = dr.isfinite(t_hit)
    return TraversalResult(hit=hit, t=t_hit, cell_x=cell_x, cell_y=cell_y,
                           u=hu, v=hv, iterations=it, exhausted=on)
