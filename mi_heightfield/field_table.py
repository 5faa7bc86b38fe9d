"""One traversal for all the height fields of a scene: a table of their mipmaps.

A scene of several fields (a terrain in tiles) traced field after field runs each field's
traversal loop in every packet with a lane that may meet the field's box, as long as that
field's slowest lane: a packet whose rays cross four tiles waits for four loops, each with
most lanes idle, and the kernels hold one copy of the traversal per field (64 tiles compiled
for 51 s). In a table, each lane walks the fields its own ray may meet, one after the
other, in one loop, so that a packet's lanes trace different fields at once and the kernels
hold the traversal once, whatever the number of fields.

The table holds its fields' tiled samples, maxima and minima one after the other in one
pool, of which each field's mipmap then holds a view (:func:`~mi_heightfield.mipmap.pooled`:
one copy of the values, read by the table and by the field's own queries and surface
interactions), and
per field its :class:`~mi_heightfield.traversal.GridConstants` with the starts in those
arrays, its float64 world-to-grid matrix, its culling box and its shape pointer: a lane
gathers them by its field's index. Every value is an array in memory, so a new table after an
update (of heights, scale or placement; :meth:`FieldTable.describes` tells a stale one)
compiles no kernel anew. A lane's answers are the bits the fields give queried one after the
other: the same traversal on the same grid-space ray, the nearer hit kept (where two fields
are hit as near, at a tile's border shared with its neighbour, the one its walk meets first).
(The ``search`` leaf samples a cell up to the nearest hit so far, so that its hits may move
within its own accuracy with the order in which the fields are met.)
A lane walks the fields in an order by its direction's octant (:func:`walking_orders`), in
which it crosses tiles, and ends its walk at the first box beyond its nearest hit. Fields
whose boxes tile a rectangle in cells (:func:`grid_layout`: a terrain in k x k tiles)
are walked cell by cell along the ray's path instead (:meth:`FieldTable._grid_walk`), so
that a lane tests only the boxes on its path, not those beside it on the octant's diagonal:
frames of 8 x 8 tiles 1.44x as fast, 4 x 4 1.18x, 2 x 2 1.07x. Tiles that are one field cut
apart (one size, one lattice, shared borders) are traced as that field instead
(:mod:`~mi_heightfield.merged_grid`; 8 x 8 tiles 1.28x as fast as the grid walk).

The surface interactions of the table's hits are one piece of code too
(:meth:`FieldTable.surface_interaction`): a hit carries its field's index, by which each lane
reads its field's sizes, samples, scale and placement, and gets the bits of the field's own
``compute_surface_interaction``. With one surface interaction instead of one per field, the
kernels of a frame of 8 x 8 tiles hold a quarter of the operations (the first 5,011 instead
of 19,884), compile in 2.3 instead of 14.4 s and run 1.15-1.21x as fast (4 x 4 tiles
1.05-1.06x, 2 x 2 1.00x). Where the fields' heights or scale carry derivatives, each field
computes its own, which attaches its hits to them.

A table holds at least :data:`LEAST_FIELDS` fields that share their leaf intersector and are
traced without a rescaled ``t`` (:func:`~mi_heightfield.shape.traversal_t_unit`): a scene has
a table for each leaf with that many, of all of them or, where they are a grid of tiles but
for one field over them, of the tiles (:meth:`FieldTable.groups`). Its other fields are
traced field by field beside its tables (:class:`~mi_heightfield.scene.SceneGeometry`). With
level of detail, each lane takes its field's own footprint (none for an exact field): 8 x 8
tiles of the 1024² DEM at a pixel's angle render 2.48x as fast as field by field, their
first pass compiled in 2.2 instead of 57 s.
"""

from dataclasses import dataclass, fields as dataclass_fields

import numpy as np
import drjit as dr
import mitsuba as mi

from .heightmap import MAX_SAMPLES
from .merged_grid import merged_grid
from .mipmap import pooled
from .shape import (CULL_BOX_WIDENING, CULL_ORIGIN_ROUNDING, CULL_T_WIDENING, box_may_meet,
                    culled_range, interaction_at, lod_footprint, origin_rounding,
                    preliminary_intersection)
from .surface import LaneGrids, object_geometry, smooth_normal
from .traversal import GridConstants, traverse, unpacked_cell


@dataclass
class TableHits:
    """Per-ray nearest hit over a table's fields (all Dr.Jit arrays, one entry per ray)."""
    hit: mi.Bool      # a field was hit within the ray's range
    t: mi.Float       # hit distance (the range's end where nothing was hit)
    field: mi.UInt32  # index of the hit field in the table
    cell_x: mi.Int32  # hit cell and in-cell coordinates, as TraversalResult has them
    cell_y: mi.Int32
    u: mi.Float
    v: mi.Float


#: The octants of a ray's direction: octant ``(d.x < 0) + 2 (d.y < 0) + 4 (d.z < 0)`` has
#: the signs ``OCTANT_SIGNS[octant]``, and ``signs . d = |d.x| + |d.y| + |d.z| > 0``.
OCTANT_SIGNS = np.array([[-1.0 if octant >> axis & 1 else 1.0 for axis in range(3)]
                         for octant in range(8)])


def walking_orders(lo, hi):
    """The order a lane walks the fields in, for each octant of its direction, from the
    boxes ``lo``, ``hi`` (``F x 3``, float64): ``(order, near, far)``, each ``8 x F``
    flattened, ``order`` the fields by ``near``, ``near`` and ``far`` the least and the
    largest of ``signs . p`` over each box's points ``p`` (widened for float32 rounding).

    Along a ray ``o + t d``, ``signs . p`` grows with ``t``: a box whose ``near`` lies
    beyond the ray's at ``tmax`` is met only after ``tmax`` (and so are those after it in
    the order), one whose ``far`` lies before the ray's at ``t = 0`` is behind the origin.
    Tiles that share their borders are crossed in this order too (a ray with positive
    x and y crosses each tile one row or column further than the one before), so that once
    a lane has found its hit, the walk ends at the next tile.
    """
    near = (np.minimum(OCTANT_SIGNS[:, None] * lo, OCTANT_SIGNS[:, None] * hi)).sum(axis=2)
    far = (np.maximum(OCTANT_SIGNS[:, None] * lo, OCTANT_SIGNS[:, None] * hi)).sum(axis=2)
    widening = CULL_BOX_WIDENING * (np.abs(near) + np.abs(far) + (far - near))
    order = np.argsort(near, axis=1, kind='stable')
    near = np.take_along_axis(near - widening, order, axis=1)
    far = np.take_along_axis(far + widening, order, axis=1)
    return order.ravel().astype(np.uint32), near.ravel(), far.ravel()


@dataclass
class GridLayout:
    """Boxes that tile a rectangle in ``columns x rows`` cells (a terrain cut into tiles):
    cell ``(i, j)`` spans ``x_edges[i] .. x_edges[i + 1]`` and ``y_edges[j] .. y_edges[j +
    1]`` and holds field ``fields[j * columns + i]``; every box lies within its cell widened
    by ``slack`` (world units)."""
    x_edges: np.ndarray
    y_edges: np.ndarray
    fields: np.ndarray
    slack: float
    uniform: bool  # cells of one size: the walk computes their edges instead of reading them

    @property
    def columns(self):
        return len(self.x_edges) - 1

    @property
    def rows(self):
        return len(self.y_edges) - 1


def _grid_edges(lo, hi, tolerance):
    """The cells' edges along one axis of boxes spanning ``lo .. hi`` there, and each box's
    cell, or None where the boxes do not fall into cells that share their borders (each box
    as wide as its cell, to ``tolerance``)."""
    starts = []
    for value in np.sort(lo):
        if not starts or value - starts[-1] > tolerance:
            starts.append(value)
    starts = np.array(starts)
    cell = np.clip(np.searchsorted(starts + tolerance, lo), 0, len(starts) - 1)
    ends = np.array([np.median(hi[cell == index]) for index in range(len(starts))])
    if (np.abs(lo - starts[cell]).max() > tolerance or np.abs(hi - ends[cell]).max() > tolerance
            or np.abs(ends[:-1] - starts[1:]).max(initial=0.0) > 2 * tolerance
            or (ends - starts).min() <= 4 * tolerance):
        return None
    return np.concatenate([[starts[0]], (ends[:-1] + starts[1:]) / 2, [ends[-1]]]), cell


def grid_layout(lo, hi, culled_lo, culled_hi):
    """The :class:`GridLayout` of the boxes ``lo``, ``hi`` (``F x 3``, float64: the fields'
    own), or None where they do not tile a rectangle in cells, one box to a cell (each as
    wide as its cell, to 1e-3 of the narrowest cell and the rounding of float32
    coordinates); its slack covers their culling boxes ``culled_lo``, ``culled_hi``."""
    rounding = 2.0 ** -20 * np.abs(np.concatenate([lo, hi])).max()
    axes = []
    for axis in (0, 1):
        width = (hi[:, axis] - lo[:, axis]).min()
        if not width > 0:
            return None
        found = _grid_edges(lo[:, axis], hi[:, axis], 1e-3 * width + rounding)
        if found is None:
            return None
        axes.append(found)
    (x_edges, i), (y_edges, j) = axes
    columns, rows = len(x_edges) - 1, len(y_edges) - 1
    # Cells of one size (to 1e-3 of it) are taken as exactly equal, the slack covering the rest.
    uniform = all(np.ptp(np.diff(edges)) <= 1e-3 * np.diff(edges).mean()
                  for edges in (x_edges, y_edges))
    if uniform:
        x_edges, y_edges = (np.linspace(edges[0], edges[-1], len(edges))
                            for edges in (x_edges, y_edges))
    cells = j * columns + i
    if columns * rows != len(lo) or len(np.unique(cells)) != len(lo):
        return None
    fields = np.empty(len(lo), dtype=np.uint32)
    fields[cells] = np.arange(len(lo))
    beyond = max(np.max(np.maximum(x_edges[i] - culled_lo[:, 0], culled_hi[:, 0] - x_edges[i + 1])),
                 np.max(np.maximum(y_edges[j] - culled_lo[:, 1], culled_hi[:, 1] - y_edges[j + 1])),
                 0.0)
    cell = min(np.diff(x_edges).min(), np.diff(y_edges).min())
    return GridLayout(x_edges, y_edges, fields, 2 * beyond + GRID_SLACK * cell, uniform)


def _table_members(group):
    """The fields of ``group`` (of one leaf) that a table traces (see
    :meth:`FieldTable.groups`), or an empty list."""
    if len(group) < LEAST_FIELDS or \
            sum(dr.width(field.mipmap.samples) for field in group) > MOST_SAMPLES:
        return []
    lo, hi = _exact_boxes(group)
    if len(group) > LEAST_FIELDS and grid_layout(lo, hi, lo, hi) is None:
        footprints = np.prod(hi[:, :2] - lo[:, :2], axis=1)
        rest = np.arange(len(group)) != np.argmax(footprints)
        if grid_layout(lo[rest], hi[rest], lo[rest], hi[rest]) is not None:
            return [field for field, kept in zip(group, rest) if kept]
    return group


def _exact_boxes(fields):
    """The world-space boxes of ``fields`` as they are now (``exact_bbox``), as ``(lo, hi)``,
    ``F x 3`` float64 each."""
    boxes = [field.exact_bbox() for field in fields]
    return tuple(np.array([getattr(box, side) for box in boxes], dtype=np.float64)
                 for side in ('min', 'max'))


#: The widening of a grid's cells, relative to their size, beyond the widening of the
#: boxes they hold (:class:`GridLayout`).
GRID_SLACK = 2.0 ** -12

#: Floats per place in :attr:`FieldTable.walk` (near, far, lo, hi).
WALK_VALUES = 8
#: The fewest fields traced as a table. Where every ray meets every field, the walk and
#: the values gathered per lane are a cost the packets' filling does not repay:
#: ``scenes/water.xml`` (a water surface over a sea floor) rendered 1.1-1.5x slower as a
#: table, 2 x 2 tiles about as fast, 4 x 4 tiles 1.1-1.2x faster (AMD EPYC, Zen 5).
LEAST_FIELDS = 4
#: The most samples a table holds, as stored (padded to the mipmaps' whole tiles): its
#: pool is addressed with 32-bit indices, as one field's samples are
#: (:data:`~mi_heightfield.heightmap.MAX_SAMPLES`).
MOST_SAMPLES = MAX_SAMPLES
#: Marks a table's hits in their ``mi.PreliminaryIntersection3f``'s ``shape_index``, whose
#: bits from TABLE_SHIFT up hold the table's number in the scene and whose bits below it the
#: hit field's index in the table; the indices of Embree's shapes never reach it.
TABLE_HIT, TABLE_SHIFT = 1 << 31, 24
FIELD_BITS = (1 << TABLE_SHIFT) - 1


def _constant_columns(mips, sample_starts, maxima_starts, minima_starts):
    """Each field's :class:`GridConstants` as columns (name: one value per field), its
    offsets into the pooled arrays that start it at the given places: what a lane reads of
    its field in the walk, and of its hit's field in a surface interaction."""
    columns = {name: [] for name in GridConstants.values(mips[0])}
    columns['sample_base'] = []
    for mip, samples, maxima, minima in zip(mips, sample_starts, maxima_starts,
                                            minima_starts):
        values = GridConstants.values(mip)
        # Offsets into the joined arrays; a minimum lies at its maximum's index minus the
        # shift in both.
        values['top_offset'] += maxima
        values['cell_offset'] += maxima
        values['minima_shift'] += maxima - minima
        values['sample_base'] = samples
        for name, value in values.items():
            columns[name].append(value)
    return columns


class FieldTable:
    """The mipmaps of ``fields`` (height-field shapes, one of the :meth:`groups`) as one, for
    :meth:`nearest` and :meth:`blocked` queries of world-space rays. A plain class, as
    :class:`~mi_heightfield.scene.SceneAnalysis` (which holds it): Dr.Jit would traverse a
    dataclass into the state of the symbolic loops around it."""

    def __init__(self, fields, number=0):
        self.fields = list(fields)
        # What its hits carry in shape_index above the field's index (TABLE_HIT).
        self.number = number
        self.marker = TABLE_HIT | number << TABLE_SHIFT
        self.versions = [field.geometry_version for field in self.fields]
        mips = [field.mipmap for field in self.fields]
        # Tiles of one lattice are walked as one merged field, whose samples are theirs.
        self.merged = merged_grid(self.fields)
        if self.merged is not None:  # it pooled the samples; the tiles keep their levels
            self.samples, sample_starts = self.merged.samples, self.merged.sample_starts
            maxima_starts = minima_starts = [0] * len(mips)
        else:
            # One array of a kind at a time: a build holds at most one kind's second copy.
            self.samples, sample_starts = pooled(mips, 'samples')
            self.maxima, maxima_starts = pooled(mips, 'maxima')
            self.minima, minima_starts = pooled(mips, 'minima')
        for field in self.fields:
            field.mipmap_moved()
        kinds = {f.name: f.type for f in dataclass_fields(GridConstants)}
        self.constants = {name: kinds[name](values) for name, values in _constant_columns(
            mips, sample_starts, maxima_starts, minima_starts).items()}
        if self.merged is None:
            self._hold_walk()
        self.shapes = mi.ShapePtr(self.fields)
        self._hold_placements()

    def _hold_walk(self):
        """What the walk over the fields one by one reads (:meth:`_walk`; a merged grid
        holds its own): each field's transform into its grid, the culling boxes' union and
        layout (a grid of tiles, else each octant's order) and the level-of-detail units."""
        # Applied by the same operator as a field applies its own (Transform4d @), whose
        # fused roundings differ from a plain sum's: the table then gives the fields' bits.
        self.grid_from_world = dr.zeros(mi.Transform4d, len(self.fields))
        self.grid_from_world.matrix = mi.Matrix4d(np.stack(
            [field.grid_from_world64 for field in self.fields], axis=-1))
        # Each field's culling box, float32: F x 3 corners, low and high.
        lo, hi = (np.array([np.array(field.culling_bounds[side].numpy(), dtype=np.float32)
                            .ravel() for field in self.fields]) for side in (0, 1))
        self.union = (dr.opaque(mi.Point3f, lo.min(axis=0).tolist()),
                      dr.opaque(mi.Point3f, hi.max(axis=0).tolist()))
        self.grid = grid_layout(*_exact_boxes(self.fields), lo.astype(np.float64),
                                hi.astype(np.float64))
        if self.grid is not None:
            self._hold_grid(lo, hi)
        else:
            self._hold_octant_walk(lo, hi)
        # Each field's level-of-detail units (Field.lod_units), where one of them has it.
        units = np.array([field.lod_units for field in self.fields], dtype=np.float32)
        self.lod = None if not units[:, 0].any() else tuple(mi.Float(column)
                                                            for column in units.T)
        self.count = dr.opaque(mi.UInt32, len(self.fields))
        self.leaf = self.fields[0].intersect_leaf

    def _hold_octant_walk(self, lo, hi):
        """What :meth:`_octant_walk` reads, from the fields' culling boxes ``lo``, ``hi``
        (``F x 3``, float32): each octant's order of the fields, and at each of its places
        the box's near and far ends along the octant's signs and its corners."""
        order, near, far = walking_orders(lo.astype(np.float64), hi.astype(np.float64))
        self.order = mi.UInt32(order)
        # 8 floats in a row (one cache line's gathers instead of nine arrays').
        self.walk = mi.Float(np.concatenate([near[:, None], far[:, None], lo[order],
                                             hi[order]], axis=1).astype(np.float32).ravel())
        # The widest box along any octant's signs: a box whose near end lies more than
        # this before a point lies wholly before it.
        self.widest = dr.opaque(mi.Float, float((far - near).max()))

    def _hold_grid(self, lo, hi):
        """What :meth:`_grid_walk` reads: the field of each cell, each field's culling box
        (``lo``, ``hi``, ``F x 3``, float32) and the grid's numbers: its edges, or for cells
        of one size its origin and pitch, opaque."""
        grid = self.grid
        self.grid_fields = mi.UInt32(grid.fields)
        self.boxes = (mi.Point3f(lo.T), mi.Point3f(hi.T))
        axes = (grid.x_edges, grid.y_edges)
        self.grid_values = {'count': [dr.opaque(mi.Int32, len(edges) - 1) for edges in axes],
                            'slack': dr.opaque(mi.Float, grid.slack)}
        if grid.uniform:
            self.grid_values['origin'] = [dr.opaque(mi.Float, edges[0]) for edges in axes]
            self.grid_values['pitch'] = [dr.opaque(mi.Float, (edges[-1] - edges[0])
                                                   / (len(edges) - 1)) for edges in axes]
        else:
            self.grid_values['edges'] = [mi.Float(edges.astype(np.float32)) for edges in axes]

    def _hold_placements(self):
        """What :meth:`surface_interaction` reads per field: its transform, scale, normal
        flips and kind of shading normal."""
        transforms, normal_signs, scales = zip(*(field.placement for field in self.fields))
        self.transforms = dr.zeros(mi.Transform4f, len(self.fields))
        for part in ('matrix', 'inverse_transpose'):
            setattr(self.transforms, part, mi.Matrix4f(np.concatenate(
                [np.array(getattr(transform, part)) for transform in transforms], axis=-1)))
        self.scales = mi.Float([scale[0] for scale in scales])
        self.flips = mi.Float([-1.0 if field.flip_normals else 1.0 for field in self.fields])
        self.normal_signs = mi.Float([sign[0] for sign in normal_signs])
        self.smooth = mi.Bool([field.normals == 'smooth' for field in self.fields])
        self.any_smooth = any(field.normals == 'smooth' for field in self.fields)

    @property
    def arrays(self):
        """The samples, maxima and minima the table's traversal reads: the pool of its
        fields' samples, and the pools of their levels or a merged grid's own
        (:mod:`~mi_heightfield.merged_grid`)."""
        held = self.merged if self.merged is not None else self
        return self.samples, held.maxima, held.minima

    @staticmethod
    def groups(fields):
        """The fields of ``fields`` that tables trace, one list per table.

        A table may hold fields traced without a rescaled ``t`` (with level of detail or
        without), of one leaf intersector, at least :data:`LEAST_FIELDS` and at most
        :data:`MOST_SAMPLES` samples: the fields of each leaf make one (the 1024² DEM in 4 x
        4 tiles under water in 4 x 4 tiles of another leaf: 1.29x as fast as with the water
        field by field; in 2 x 2 tiles 0.98x). Where they tile a
        rectangle but for the field of the widest footprint (a water surface over a
        terrain's tiles), the table holds the tiles alone, walked along their grid, and that
        field is traced on its own: 4 x 4 tiles of the 1024² DEM under a water surface of
        their leaf render 1.22-1.46x as fast so as in one table walked by octant, under one
        of another leaf 1.32-1.41x as fast as field by field (before, a scene's fields had
        to share one leaf for a table). The others are traced field by field
        (:class:`~mi_heightfield.scene.SceneGeometry`)."""
        kinds = {}
        for field in fields:
            if not field.rescales_t:
                kinds.setdefault(field.leaf_kind, []).append(field)
        return [members for group in kinds.values() if (members := _table_members(group))]

    def hits(self, pi):
        """Where the hits ``pi`` are on this table's fields (its :attr:`marker`)."""
        return (pi.shape_index & ~mi.UInt32(FIELD_BITS)) == self.marker

    def describes(self, fields):
        """Whether the table holds ``fields`` as they are now (no update since)."""
        return len(fields) == len(self.fields) and all(
            mine is theirs and version == theirs.geometry_version
            for mine, version, theirs in zip(self.fields, self.versions, fields))

    def _constants(self, index, active):
        return GridConstants(**{name: dr.gather(type(column), column, index, active)
                                for name, column in self.constants.items()})

    def _in_grid(self, index, ray, active):
        """``ray`` in field ``index``'s grid space, in float64 (as the field traces it)."""
        to_grid = dr.gather(mi.Transform4d, self.grid_from_world, index, active)
        return to_grid @ mi.Point3d(ray.o), to_grid @ mi.Vector3d(ray.d)

    def _walk(self, ray, tmax, active, any_hit):
        """Each lane's fields, those whose box it may meet within the nearest hit so far, in
        the order it meets them: a :class:`TableHits` (for ``any_hit``, only ``hit``: the
        lane stops at its first blocking field). Tiles of a grid are walked cell by cell
        (:meth:`_grid_walk`), other fields in the order of the direction's octant
        (:meth:`_octant_walk`)."""
        if self.merged is not None:
            hit, t, field, cell_x, cell_y, u, v = self.merged.trace(ray, tmax, active, any_hit)
            return TableHits(hit=hit, t=dr.select(hit, t, tmax), field=field, cell_x=cell_x,
                             cell_y=cell_y, u=u, v=v)
        ray = dr.detach(ray)
        rounding = origin_rounding(ray)
        # Where the ray leaves the union of the boxes: no box is met beyond it.
        union_lo, union_hi = culled_range(*self.union, ray, tmax)
        met = mi.Bool(active) & ~(union_lo > union_hi * CULL_T_WIDENING)
        leaves = union_hi * CULL_T_WIDENING
        zero = dr.zeros(mi.UInt32, dr.width(ray.o))
        found = (zero != 0, zero, mi.Int32(zero), mi.Int32(zero), mi.Float(zero),
                 mi.Float(zero))
        walk = self._grid_walk if self.grid is not None else self._octant_walk
        t, hit, field, cell_x, cell_y, u, v = walk(ray, mi.Float(tmax) + mi.Float(zero), met,
                                                   dr.select(met, union_lo, 0),
                                                   dr.select(met, leaves, 0), rounding, found,
                                                   any_hit)
        return TableHits(hit=hit, t=t, field=field, cell_x=cell_x, cell_y=cell_y, u=u, v=v)

    def _visit(self, index, ray, on, tmax, found, any_hit):
        """Field ``index``'s traversal of ``ray`` within ``tmax`` where ``on``, merged into
        the hit ``found`` so far (``(hit, field, cell_x, cell_y, u, v)``): ``(on, tmax,
        found)``, ``on`` off where the ray is blocked (``any_hit``)."""
        hit, field, cell_x, cell_y, u, v = found
        o, d = self._in_grid(index, ray, on)
        footprint = None
        if self.lod is not None:  # as the field's own, from its units (0: exact)
            angle, cell_width, height_unit = (dr.gather(mi.Float, units, index, on)
                                              for units in self.lod)
            footprint = lod_footprint(dr.norm(ray.d) * angle, cell_width, height_unit)
        result = traverse(self, self.leaf, o, d, 0.0, mi.Float64(tmax), on, any_hit=any_hit,
                          footprint=footprint, constants=self._constants(index, on))
        if any_hit:
            blocked = on & result.hit
            return on & ~blocked, tmax, (hit | blocked, field, cell_x, cell_y, u, v)
        nearer = on & result.hit & (result.t < tmax)
        return on, dr.select(nearer, result.t, tmax), (
            hit | nearer, dr.select(nearer, index, field),
            dr.select(nearer, result.cell_x, cell_x), dr.select(nearer, result.cell_y, cell_y),
            dr.select(nearer, result.u, u), dr.select(nearer, result.v, v))

    def _octant_walk(self, ray, tmax, met, _, leaves, rounding, found, any_hit):
        """The walk over the boxes in the order of the lane's octant (:func:`walking_orders`):
        ``(t, *found)``."""
        count = self.count
        octant = (mi.UInt32(ray.d.x < 0) + 2 * mi.UInt32(ray.d.y < 0)
                  + 4 * mi.UInt32(ray.d.z < 0))
        first = octant * count  # where the lane's order starts in self.order
        signs = [dr.select(c < 0, mi.Float(-1), mi.Float(1)) for c in ray.d]
        # The ray's o and d along its octant's signs (the rounding: in the origin's
        # magnitude, and in the distance travelled).
        along_o = signs[0] * ray.o.x + signs[1] * ray.o.y + signs[2] * ray.o.z
        along_d = dr.abs(ray.d.x) + dr.abs(ray.d.y) + dr.abs(ray.d.z)

        def field_at(position, active):
            return dr.gather(mi.UInt32, self.order, first + position, active)

        def near_at(position, active):
            return dr.gather(mi.Float, self.walk, (first + position) * WALK_VALUES, active)

        def beyond(near, tmax):
            # A box whose near end lies beyond the ray's nearest hit so far (or its exit).
            reach = dr.fma(along_d, dr.minimum(tmax, leaves), along_o)
            return near > reach + rounding + dr.abs(reach) * CULL_ORIGIN_ROUNDING

        # The walk starts at the first box that does not lie wholly behind the origin: a
        # binary search for the first near end within the widest box of the origin's.
        behind_key = along_o - rounding - self.widest * (1 + CULL_BOX_WIDENING)

        def searching(lo, hi):
            return lo < hi

        def halve(lo, hi):
            mid = (lo + hi) >> 1
            before = near_at(mid, lo < hi) < behind_key
            return dr.select(before, mid + 1, lo), dr.select(before, hi, mid)

        zero = dr.zeros(mi.UInt32, dr.width(ray.o))
        start, _ = dr.while_loop(state=(zero, dr.select(met, count, 0)), cond=searching,
                                 body=halve, label='heightfield_table_start')

        def skipped(position, tmax, on):
            left = on & (position < count)
            # One gather per value (Dr.Jit's packet gather, mi.Vector4f, compiled the
            # render anew after an update of a tile's scale).
            at = (first + position) * WALK_VALUES
            near, far, *box = (dr.gather(mi.Float, self.walk, at + i, left)
                               for i in range(WALK_VALUES))
            lo, hi = mi.Point3f(*box[:3]), mi.Point3f(*box[3:])
            # Not beyond the nearest hit, and either wholly behind the origin or missed.
            behind = far < along_o - rounding
            return left & ~beyond(near, tmax) & (behind | ~box_may_meet(lo, hi, ray, tmax))

        def next_position(position, tmax, on):
            return position + 1, tmax, on

        def unfinished(on, position, *_):
            return on & (position < count)

        def visit(on, position, tmax, *found):
            position, _, _ = dr.while_loop(state=(position, tmax, on), cond=skipped,
                                           body=next_position, label='heightfield_table_skip')
            on &= position < count
            on &= ~beyond(near_at(position, on), tmax)
            on, tmax, found = self._visit(field_at(position, on), ray, on, tmax, found, any_hit)
            return (on, position + 1, tmax, *found)

        _, _, t, *found = dr.while_loop(
            state=(met, start, tmax, *found), cond=unfinished, body=visit,
            label='heightfield_table',
            labels=('active', 'position', 'tmax', 'hit', 'field', 'cell_x', 'cell_y', 'u', 'v'))
        return (t, *found)

    def _grid_walk(self, ray, tmax, met, t_start, leaves, rounding, found, any_hit):
        """The walk over a grid of tiles (:class:`GridLayout`): the cells of the columns the
        ray's path crosses, column after column in the ray's x direction, and in each the
        cells of the rows the path crosses while in it, in its y direction, each cell
        widened so that a tile whose box the slab test may find met is visited; tiles the
        ray passes above or below are skipped by their box. ``(t, *found)``."""
        g = self.grid_values
        d_x, d_y = ray.d.x, ray.d.y
        step_x = dr.select(d_x < 0, mi.Int32(-1), mi.Int32(1))
        step_y = dr.select(d_y < 0, mi.Int32(-1), mi.Int32(1))
        t_end = dr.minimum(tmax, leaves)
        # The widening: the cells' own, the rounding in the origin's magnitude and along t.
        widening = g['slack'] + 4 * rounding + CULL_BOX_WIDENING * t_end * (
            dr.abs(d_x) + dr.abs(d_y))

        counts = g['count']
        if self.grid.uniform:
            def edge(axis, index):
                return g['origin'][axis] + mi.Float(index) * g['pitch'][axis]

            def cell_index(x, axis):
                return dr.clip(mi.Int32(dr.floor((x - g['origin'][axis]) / g['pitch'][axis])),
                               0, counts[axis] - 1)
        else:
            def edge(axis, index):
                return dr.gather(mi.Float, g['edges'][axis],
                                 mi.UInt32(dr.clip(index, 0, counts[axis])))

            def cell_index(x, axis):
                # The cell holding x (clamped to the grid): a binary search of the edges.
                def halving(lo, hi):
                    return hi - lo > 1

                def halve(lo, hi):
                    mid = (lo + hi) >> 1
                    below = edge(axis, mid) <= x
                    return dr.select(below, mid, lo), dr.select(below, hi, mid)
                zero = dr.zeros(mi.Int32, dr.width(x))
                lo, _ = dr.while_loop(state=(zero, zero + counts[axis]), cond=halving,
                                      body=halve, label='heightfield_grid_cell')
                return lo

        def span(o, d, t_lo, t_hi, axis):
            # The first and last cell (in the ray's direction along the axis) that the ray's
            # path between t_lo and t_hi crosses, widened.
            a, b = dr.fma(d, t_lo, o), dr.fma(d, t_hi, o)
            low = cell_index(dr.minimum(a, b) - widening, axis)
            high = cell_index(dr.maximum(a, b) + widening, axis)
            return dr.select(d < 0, high, low), dr.select(d < 0, low, high)

        inv_x = dr.rcp(d_x)

        def column(i):
            # Column i's rows, first and last, and when the ray enters the column (widened).
            t_a = (edge(0, i) - widening - ray.o.x) * inv_x
            t_b = (edge(0, i + 1) + widening - ray.o.x) * inv_x
            flat = d_x == 0
            t_lo = dr.select(flat, t_start, dr.maximum(dr.minimum(t_a, t_b), t_start))
            t_hi = dr.select(flat, t_end, dr.minimum(dr.maximum(t_a, t_b), t_end))
            first, last = span(ray.o.y, d_y, t_lo, t_hi, 1)
            return first, last, t_lo

        first_column, last_column = span(ray.o.x, d_x, t_start, t_end, 0)
        inv_y = dr.rcp(d_y)

        def row_entry(j):
            # When the ray enters row j (widened), in its y direction.
            border = edge(1, dr.select(d_y < 0, j + 1, j))
            return dr.select(d_y == 0, t_start,
                             (border - mi.Float(step_y) * widening - ray.o.y) * inv_y)

        def within(i, j, last, column_lo, tmax, on):
            # Still among the columns, and the column not beyond the nearest hit.
            return (on & (step_x * (last_column - i) >= 0)
                    & ~(column_lo > tmax * CULL_T_WIDENING))

        def advance(i, j, last, column_lo, tmax, on):
            # The next cell: the next row of the column, else the next column's first.
            row_beyond = row_entry(j + step_y) > tmax * CULL_T_WIDENING
            next_row = (j != last) & ~row_beyond
            following = i + step_x
            first, next_last, next_lo = column(following)
            return (dr.select(next_row, i, following), dr.select(next_row, j + step_y, first),
                    dr.select(next_row, last, next_last), dr.select(next_row, column_lo, next_lo),
                    tmax, on)

        def index_at(i, j, on):
            return dr.gather(mi.UInt32, self.grid_fields, mi.UInt32(j * counts[0] + i), on)

        def skipped(i, j, last, column_lo, tmax, on):
            live = within(i, j, last, column_lo, tmax, on)
            index = index_at(i, j, live)
            lo, hi = (dr.gather(mi.Point3f, corner, index, live) for corner in self.boxes)
            return live & ~box_may_meet(lo, hi, ray, tmax)

        def unfinished(on, i, j, last, column_lo, tmax, *_):
            return within(i, j, last, column_lo, tmax, on)

        def visit(on, i, j, last, column_lo, tmax, *found):
            i, j, last, column_lo, _, _ = dr.while_loop(
                state=(i, j, last, column_lo, tmax, on), cond=skipped, body=advance,
                label='heightfield_grid_skip')
            on = within(i, j, last, column_lo, tmax, on)
            on, tmax, found = self._visit(index_at(i, j, on), ray, on, tmax, found, any_hit)
            i, j, last, column_lo, _, _ = advance(i, j, last, column_lo, tmax, on)
            return (on, i, j, last, column_lo, tmax, *found)

        first_row, last_row, column_lo = column(first_column)
        _, _, _, _, _, t, *found = dr.while_loop(
            state=(met, first_column, first_row, last_row, column_lo, tmax, *found),
            cond=unfinished, body=visit, label='heightfield_grid',
            labels=('active', 'column', 'row', 'last_row', 'column_entry', 'tmax', 'hit',
                    'field', 'cell_x', 'cell_y', 'u', 'v'))
        return (t, *found)

    def nearest(self, ray, tmax, active=True):
        """The nearest hit of world-space ``ray`` on the table's fields before ``tmax``, as
        ``(hit, mi.PreliminaryIntersection3f)``: what each field's own
        ``ray_intersect_preliminary`` gives, where ``hit``, and the field's index in the
        table in its ``shape_index`` (with the table's :attr:`marker`), for
        :meth:`surface_interaction`."""
        found = self._walk(ray, tmax, active, any_hit=False)
        pi = preliminary_intersection(
            dr.select(found.hit, found.t, dr.inf), found.u, found.v, found.cell_x,
            found.cell_y, dr.gather(mi.Int32, self.constants['nx'], found.field, found.hit),
            dr.gather(mi.ShapePtr, self.shapes, found.field, found.hit))
        pi.shape_index = dr.select(found.hit, found.field | self.marker, 0)
        return found.hit, pi

    def interacts_for(self, ray):
        """Whether :meth:`surface_interaction` serves hits of ``ray``: where neither the
        fields' heights or scale nor the ray carry derivatives (each field's own surface
        interaction attaches the hits to them)."""
        return not dr.grad_enabled(ray) and not any(
            dr.grad_enabled(field.data) or dr.grad_enabled(field.scale) for field in self.fields)

    def surface_interaction(self, ray, pi, active):
        """The surface interactions of ``ray``'s hits ``pi`` (of :meth:`nearest`) where
        ``active``, for all the table's fields at once: each lane reads its field's sizes,
        samples, scale and placement by the index its hit carries. For rays it
        :meth:`interacts_for`, these are the bits each field's own
        ``compute_surface_interaction`` gives; a kernel then holds one surface interaction
        instead of one per field (64 tiles: a quarter of the operations in the kernels of a
        path-traced frame)."""
        active = mi.Bool(active) & dr.isfinite(pi.t)
        index = pi.shape_index & FIELD_BITS

        def per_field(name):
            column = self.constants[name]
            return dr.gather(type(column), column, index, active)
        nx = per_field('nx')
        grids = LaneGrids(self.samples, mi.Float(nx), mi.Float(per_field('ny')),
                          mi.UInt32(per_field('sample_tiles')), per_field('sample_base'))
        ix, iy = unpacked_cell(pi.prim_index, mi.UInt32(nx))
        u, v = pi.prim_uv.x, pi.prim_uv.y
        scale = dr.gather(mi.Float, self.scales, index, active)
        to_world = dr.gather(mi.Transform4f, self.transforms, index, active)
        geometry = object_geometry(grids, self.fields[0].leaf, scale, ix, iy, u, v, active)

        def shading_normal(n):
            if not self.any_smooth:
                return n
            n_object = smooth_normal(grids, scale, ix, iy, u, v, active)
            smooth = dr.gather(mi.Float, self.normal_signs, index, active) * dr.normalize(
                to_world @ mi.Normal3f(n_object))
            return dr.select(dr.gather(mi.Bool, self.smooth, index, active), smooth, n)
        return interaction_at(ray, pi, active, pi.t, geometry, to_world,
                              dr.gather(mi.Float, self.flips, index, active), shading_normal,
                              pi.shape)

    def blocked(self, ray, active=True):
        """Does a field of the table block world-space ``ray`` within its ``maxt``?"""
        return self._walk(ray, ray.maxt, active, any_hit=True).hit
