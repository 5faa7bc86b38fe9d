"""Where a camera ray can first meet the field: a horizon table for one viewpoint.

Rays from a pinhole (every camera ray of a ``perspective`` sensor) share one origin ``P``.
In grid space (``x``, ``y`` in cells, ``z`` raw height, see :mod:`mi_heightfield.traversal`)
a ray from ``P`` keeps its azimuth ``phi`` (the angle of its direction around ``z``) and
its elevation ``alpha = atan2(d_z, |d_xy|)``, and at the horizontal range ``r`` from ``P``
it is at height ``P_z + r tan(alpha)``. A cell whose highest corner ``M`` lies below that
everywhere over the cell cannot be hit by the ray: that is the case if ``alpha`` exceeds
the cell's *elevation bound*, the highest elevation of a point at height ``M`` over the
cell as seen from ``P`` (``atan2(M - P_z, r_min)`` where ``M > P_z``, else over
``r_max``; the bilinear and the triangle surfaces lie below their corners' maximum).

The table splits the azimuths of the camera's rays into ``K`` wedges and their elevations
into ``J`` bins. Entry ``(k, j)`` is the least range ``r_min`` of the cells in wedge ``k``
whose elevation bound reaches bin ``j`` (the least over the bins above, a suffix minimum:
a higher ray is blocked by fewer cells). A ray in wedge ``k`` with its elevation in bin
``j`` cannot meet the surface before that range, so its traversal may start there
(:func:`HorizonTable.starts`): one gather per ray instead of the descent and the steps over
everything in front of the terrain. A wedge that no cell's bound reaches holds ``inf``:
its rays miss the field without a traversal.

The bound is conservative, and the hits are the same bits as without it (tested): the
cells are widened by ``LATERAL_TOLERANCE`` cells and raised by ``HEIGHT_TOLERANCE`` of the
height range before their bounds are taken, in float64, and a ray whose line passes
farther than those tolerances from ``P`` (rounding of its float32 origin, or a camera
that is not a pinhole) gets no bound. Measured on the ``frames`` benchmark's camera rays
(640 x 360, 16 per pixel, 1024² fields), started where the table says, in their start
point's level-2 node (:func:`mi_heightfield.traversal.traverse`, ``near_start``): 6.3
instead of 19.4 iterations per ray, 1.51-1.65x as fast, for a table made in 26 ms; see the
README's *Camera rays from a horizon table*.
"""

import math

import drjit as dr
import mitsuba as mi
import numpy as np

from .mipmap import level_shape, tiled_index, tiles_across
from .surface import cell_corners

#: Cells are widened by this many cells (at least, see :class:`HorizonTable`) before
#: their directions and ranges are taken: a ray whose line passes within half of it of
#: the viewpoint keeps a conservative bound, whatever the float32 rounding.
LATERAL_TOLERANCE = 1.0 / 64
#: Cells are raised by this fraction of the field's height range and the viewpoint's
#: height (the larger) for the same reason, vertically.
HEIGHT_TOLERANCE = 2.0 ** -20
#: The table's size: wedges at most (about one cell wide at the far range, fewer on a
#: small field) and elevation bins (512: camera rays 1.56x as fast on the 1024² fBm, AVX2
#: target; 1024 bins 1.53x, 256 1.50x).
MAX_WEDGES = 4096
ELEVATION_BINS = 512
#: The table is made from the cells up to this many, else from the nodes of the lowest
#: stored level that has no more (their maxima, one gather each): at 4096² the cells'
#: table took 213-283 ms to make (camera rays 1.30x as fast), the level-2 nodes' 39 ms
#: (1.18x; Zen 5, AVX-512 and the AVX2 target).
TABLE_NODES = 1 << 20
#: Film positions sampled along each axis to find the camera's range of directions; rays
#: outside it (a range widened by two of these steps) get no bound.
FRUSTUM_SAMPLES = 33
#: The widest view the table serves: every direction within this angle (radians) of its
#: mean azimuth, so that the tangent of the angle to that azimuth orders the wedges.
WIDEST_AZIMUTH = math.radians(80)


def node_level(mip):
    """The mipmap level whose nodes the table of ``mip`` is made from: 0 (the cells), or
    the lowest stored level of at most ``TABLE_NODES`` nodes."""
    for level in [0] + mip.stored:
        width, height = level_shape(mip.nx, mip.ny, level)
        if width * height <= TABLE_NODES:
            return level
    return mip.top


class HorizonTable:
    """The start ranges of rays from the grid-space point ``viewpoint`` over ``mip``.

    Wedges are uniform in ``u = y' / x'``, the tangent of a direction's azimuth from
    ``axis`` (the camera's mean azimuth, a unit vector in the grid's ``xy`` plane; ``x'``
    along it, ``y'`` to its left), over ``spread``; elevation bins are uniform over
    ``rise`` in the sine of the elevation with ``z`` stretched by ``stretch`` (grid space
    holds raw heights, whose unit may be a millionth of a cell's width, or a million of
    them; the stretch makes the view's slopes about 1, where float32 sines resolve them).
    Both are ``(lo, hi)`` pairs; a ray outside them gets no bound."""

    def __init__(self, mip, viewpoint, axis, spread, rise, stretch):
        self.viewpoint = tuple(float(c) for c in viewpoint)
        self.axis = (float(axis[0]), float(axis[1]))
        px, py, pz = self.viewpoint
        far = max(math.hypot(x - px, y - py) for x in (0, mip.nx) for y in (0, mip.ny))
        # float32 positions relative to P and tangents of far directions are off by a few
        # ulps of the farthest range: the widening covers that too.
        self.lateral_tolerance = max(LATERAL_TOLERANCE, far * 2.0 ** -17)
        self.wedges = int(min(MAX_WEDGES, max(1, math.ceil((spread[1] - spread[0]) * far))))
        self.bins = ELEVATION_BINS
        self.u_lo, self.u_step = spread[0], (spread[1] - spread[0]) / self.wedges
        self.stretch = float(stretch)
        self.sin_lo = rise[0]
        self.sin_step = max(rise[1] - rise[0], 2.0 ** -20) / self.bins
        low, high = mip.height_range
        self.height_tolerance = HEIGHT_TOLERANCE * max(high - low, abs(low), abs(high),
                                                       abs(pz), 1e-30)
        self._layout = self._opaque()
        with dr.suspend_grad():  # heights tracked for their derivatives add nothing here
            self.ranges = self._build(mip)

    def _opaque(self):
        """The viewpoint, the axis and the table's layout as opaque float32 values, and
        its sizes as opaque integers: one kernel for every camera and field. They are made
        once, with the table: made while a kernel is traced, they would start a new scope
        of Dr.Jit's common subexpressions and change the kernel around them."""
        values = [mi.Float(c) for c in self.viewpoint + self.axis + (
            self.u_lo, self.u_step, self.sin_lo, self.sin_step, self.stretch,
            self.lateral_tolerance, self.height_tolerance)]
        values += [mi.Int32(self.wedges), mi.Int32(self.bins)]
        dr.make_opaque(*values)
        return values

    def _build(self, mip):
        """The ``wedges x bins`` table of start ranges (float32, rounded down)."""
        level = node_level(mip)
        width, height = level_shape(mip.nx, mip.ny, level)
        # Sizes as opaque values: a field of another size makes its table with the same
        # kernel.
        across, nx, ny, sample_tiles = (dr.opaque(mi.UInt32, v) for v in (
            width, mip.nx, mip.ny, mip.sample_tiles))
        index = dr.arange(mi.UInt32, width * height)
        iy = index // across
        ix = index - iy * across
        if level == 0:
            h00, h10, h01, h11 = cell_corners(mip.samples, sample_tiles, ix, iy)
            top = dr.maximum(dr.maximum(h00, h10), dr.maximum(h01, h11))
        else:
            start = dr.opaque(mi.UInt32, mip.level_offsets[level])
            top = dr.gather(mi.Float, mip.maxima, start + tiled_index(
                ix, iy, dr.opaque(mi.UInt32, tiles_across(width))))
        px, py, pz, ax, ay, first_u, u_step, sin_lo, sin_step, stretch, tol, height_tol, \
            wedges, bins = self._layout
        span = 1 << level
        x0, y0 = mi.Float(ix * span) - tol - px, mi.Float(iy * span) - tol - py
        x1 = mi.Float(dr.minimum((ix + 1) * span, nx)) + tol - px
        y1 = mi.Float(dr.minimum((iy + 1) * span, ny)) + tol - py
        # The (widened) cell's nearest and farthest horizontal distances from P.
        near_x = dr.maximum(dr.maximum(x0, -x1), 0)
        near_y = dr.maximum(dr.maximum(y0, -y1), 0)
        r_min = dr.sqrt(dr.fma(near_x, near_x, near_y * near_y))
        far_x, far_y = dr.maximum(-x0, x1), dr.maximum(-y0, y1)
        r_max = dr.sqrt(dr.fma(far_x, far_x, far_y * far_y))
        rise = ((top + height_tol) - pz) * stretch
        reach = dr.select(rise > 0, r_min, r_max)
        # The sine of its (stretched) elevation, rounded up.
        bound = rise * dr.rsqrt(dr.fma(rise, rise, reach * reach))
        bound += dr.abs(bound) * 2.0 ** -20 + 2.0 ** -60
        # The cell's tangents seen from P: between its corners' where it lies ahead of P
        # (x' > 0 at every corner); a cell beside P reaches from its corners ahead to one
        # end of the view (the side it lies on); one that holds P, or lies on both sides
        # of it, covers every wedge. Cells behind P lie in none.
        ahead, left, right = mi.Bool(True), mi.Bool(True), mi.Bool(True)
        behind = mi.Bool(True)
        u_lo, u_hi = mi.Float(dr.inf), mi.Float(-dr.inf)
        for x, y in ((x0, y0), (x1, y0), (x0, y1), (x1, y1)):
            along, side = dr.fma(x, ax, y * ay), dr.fma(y, ax, -x * ay)
            front = along > 0
            ahead &= front
            behind &= ~front
            left &= side > 0
            right &= side < 0
            u = side / along
            u_lo = dr.select(front, dr.minimum(u_lo, u), u_lo)
            u_hi = dr.select(front, dr.maximum(u_hi, u), u_hi)
        last = mi.Float(wedges - 1)
        first_wedge = dr.floor((u_lo - first_u) / u_step)
        last_wedge = dr.floor((u_hi - first_u) / u_step)
        beside = ~ahead & ~behind
        first_wedge = dr.select(ahead | (beside & left), first_wedge, 0)
        last_wedge = dr.select(ahead | (beside & right), last_wedge, last)
        first_wedge = mi.Int32(dr.maximum(first_wedge, 0))
        last_wedge = mi.Int32(dr.minimum(last_wedge, last))
        # The highest elevation bin the cell's bound reaches (none: it blocks no ray).
        top_bin = dr.floor((bound - sin_lo) / sin_step)
        blocks = ~behind & (top_bin >= 0) & (first_wedge <= last_wedge)
        row = mi.UInt32(dr.minimum(top_bin, mi.Float(bins - 1)))
        # The cells' minima are reduced into a buffer of the largest table's size, always
        # the same: Dr.Jit's Expand mode (per-thread copies, 1.1-2.2x as fast as atomics
        # at 4096²) compiles the target's size into its kernel.
        reduced = dr.full(mi.Float, dr.inf, MAX_WEDGES * ELEVATION_BINS)
        r_start = r_min * (1 - 2.0 ** -20)  # below the float32 rounding of r_min

        def body(k, active):
            dr.scatter_reduce(dr.ReduceOp.Min, reduced, r_start,
                              mi.UInt32(k * bins) + row, active,
                              mode=dr.ReduceMode.Expand)
            return k + 1, active & (k < last_wedge)

        dr.while_loop(state=(first_wedge, blocks), cond=lambda k, active: active,
                      body=body, label='horizon_cells', mode='symbolic')
        dr.eval(reduced)
        # Suffix minimum along each wedge's bins: a ray in bin j is blocked by the cells
        # whose bound reaches any bin from j up. The table is the buffer's first wedges.
        ranges = dr.empty(mi.Float, self.wedges * self.bins)
        wedge_start = dr.arange(mi.UInt32, self.wedges) * mi.UInt32(bins)

        def suffix(j, running):
            slot = wedge_start + mi.UInt32(j)
            running = dr.minimum(running, dr.gather(mi.Float, reduced, slot))
            dr.scatter(ranges, running, slot)
            return j - 1, running

        dr.while_loop(state=(bins - 1 + dr.zeros(mi.Int32, self.wedges),
                             dr.full(mi.Float, dr.inf, self.wedges)),
                      cond=lambda j, running: j >= 0, body=suffix, label='horizon_suffix',
                      mode='symbolic')
        dr.eval(ranges)
        return ranges

    def starts(self, o, d, active=True):
        """``(s, bounded)``: for grid-space rays ``o + s d``, the ray parameter before
        which none of them meets the surface, where ``bounded``; 0 elsewhere (the ray's
        line passes too far from the viewpoint, or it lies outside the table). ``s`` is
        ``inf`` where the table shows the ray misses."""
        px, py, pz, ax, ay, u_lo, u_step, sin_lo, sin_step, stretch, tol, height_tol, \
            wedges, bins = self._layout
        # The ray's offset from the line through P with its direction (constant along
        # it), in float64: the origin lies far from P (a camera's near clip) in
        # magnitudes whose float32 rounding could exceed the tolerances.
        o, d = mi.Point3d(o), mi.Vector3d(d)
        rel = mi.Vector3d(o.x - mi.Float64(px), o.y - mi.Float64(py), o.z - mi.Float64(pz))
        along = dr.dot(rel, d) / dr.squared_norm(d)
        off = rel - along * d
        near = (dr.sqrt(off.x * off.x + off.y * off.y) <= mi.Float64(tol) / 2) & (
            dr.abs(off.z) <= mi.Float64(height_tol) / 2)
        d = mi.Vector3f(d)
        forward, side = dr.fma(d.x, ax, d.y * ay), dr.fma(d.y, ax, -d.x * ay)
        k = dr.floor((side / forward - u_lo) / u_step)
        dz = d.z * stretch
        sin_rise = dz * dr.rsqrt(dr.fma(dz, dz, dr.fma(d.x, d.x, d.y * d.y)))
        sin_rise -= dr.abs(sin_rise) * 2.0 ** -20 + 2.0 ** -60  # rounded down
        j = dr.floor((sin_rise - sin_lo) / sin_step)
        bounded = mi.Bool(active) & near & (forward > 0) & (k >= 0) & (k < mi.Float(wedges)) & (
            j >= 0)
        j = dr.minimum(j, mi.Float(bins - 1))
        r = dr.gather(mi.Float, self.ranges, mi.UInt32(mi.Int32(k) * bins + mi.Int32(j)), bounded)
        # The line reaches range r at parameter r / |d_xy| from P, ``along`` before o.
        horizontal = dr.sqrt(dr.fma(d.x, d.x, d.y * d.y))
        s = mi.Float64(r / horizontal * (1 - 2.0 ** -20)) - along
        return dr.select(bounded, dr.maximum(s, 0), 0), bounded

    @property
    def nbytes(self):
        return 4 * self.wedges * self.bins


def camera_table(mip, viewpoint, directions):
    """A :class:`HorizonTable` for rays from the grid-space ``viewpoint`` whose directions
    range over ``directions`` (an ``(n, 3)`` float64 NumPy array of grid-space directions
    sampled over the camera's film in ``FRUSTUM_SAMPLES`` rows), widened by two samples'
    spacing; ``None`` for a view wider than ``WIDEST_AZIMUTH`` from its mean azimuth, or
    with a vertical direction."""
    horizontal = np.hypot(directions[:, 0], directions[:, 1])
    if not np.all(horizontal > 0):
        return None
    flat = directions[:, :2] / horizontal[:, None]
    axis = flat.mean(axis=0)
    if np.hypot(*axis) == 0:
        return None
    axis /= np.hypot(*axis)
    forward = flat @ axis
    if np.any(forward < math.cos(WIDEST_AZIMUTH)):
        return None
    tangents = (flat[:, 1] * axis[0] - flat[:, 0] * axis[1]) / forward
    slopes = np.abs(directions[:, 2]) / horizontal
    stretch = 1 / np.median(slopes) if np.median(slopes) > 0 else 1.0
    dz = directions[:, 2] * stretch
    sines = dz / np.sqrt(dz * dz + horizontal * horizontal)

    def widened(values):
        grid = values.reshape(FRUSTUM_SAMPLES, FRUSTUM_SAMPLES)
        spacing = max(np.abs(np.diff(grid, axis=0)).max(), np.abs(np.diff(grid, axis=1)).max())
        return values.min() - 2 * spacing, values.max() + 2 * spacing

    return HorizonTable(mip, viewpoint, axis, widened(tangents), widened(sines), stretch)


class PinholeView:
    """Where a sensor's rays come from and which way they go, when they share an origin
    (a pinhole camera: ``perspective``, not ``thinlens`` or ``orthographic``): its world
    position (float64) and a ``FRUSTUM_SAMPLES`` x ``FRUSTUM_SAMPLES`` grid of its rays'
    world directions over the film. ``key`` tells two views apart (a table is kept for
    one)."""

    def __init__(self, position, directions):
        self.position = position
        self.directions = directions
        self.key = position.tobytes() + directions.tobytes()

    @staticmethod
    def of(sensor):
        """The view of ``sensor``'s rays, or ``None`` where they do not pass through one
        point (within 1e-5 of the camera's distance from the origin and its near clip)."""
        if sensor.needs_aperture_sample():
            return None
        m = FRUSTUM_SAMPLES
        # Film positions made by Dr.Jit, not taken from NumPy: a NumPy buffer's alignment
        # would be compiled into the sampling kernel.
        film = dr.linspace(mi.Float, 0, 1, m)
        x, y = dr.meshgrid(film, film)
        rays, _ = sensor.sample_ray(mi.Float(sensor.shutter_open()), 0.5, mi.Point2f(x, y),
                                    mi.Point2f(0.5))
        if dr.width(rays.o) != m * m:  # a sensor of one ray (radiancemeter)
            return None
        origins = np.array(rays.o, dtype=np.float64).reshape(3, -1).T
        directions = np.array(rays.d, dtype=np.float64).reshape(3, -1).T
        directions /= np.linalg.norm(directions, axis=1)[:, None]
        position = np.array(sensor.world_transform().translation(), dtype=np.float64).ravel()
        rel = origins - position
        along = np.sum(rel * directions, axis=1)
        offset = np.linalg.norm(rel - along[:, None] * directions, axis=1)
        if not np.all(np.isfinite(offset)) or offset.max() > 1e-5 * (
                1 + np.abs(position).max() + np.abs(along).max()):
            return None
        return PinholeView(position, directions)

    def table(self, mip, grid_from_world):
        """The :class:`HorizonTable` of this view over ``mip``, whose grid space
        ``grid_from_world`` (a float64 4x4 NumPy matrix) maps world space to."""
        viewpoint = grid_from_world[:3, :3] @ self.position + grid_from_world[:3, 3]
        return camera_table(mip, viewpoint, self.directions @ grid_from_world[:3, :3].T)
