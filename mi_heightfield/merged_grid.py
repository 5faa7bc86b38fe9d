"""Tiles of one lattice traced as one field: a table's tiles merged into one mipmap.

A terrain cut into tiles that share their border samples is one height field on one
lattice of cells. A table of such tiles (:class:`~mi_heightfield.field_table.FieldTable`)
walks them tile by tile, each lane restarting its traversal from each tile's root; the
tiles merged into one field let it walk one hierarchy instead, whose upper levels span
the tiles, in one loop without restarts. A hit is then mapped back to its tile and that
tile's cell, with the same ``(u, v)`` in the cell, and each tile shades its own hits as
before.

Tiles merge where each is a grid of the same ``Tx x Ty`` cells but those of the last
column and row, which may hold another number (the rest of a raster cut into tiles of one
size, as ``gdal_retile.py -overlap 1`` cuts it), all of one grid-space frame but for whole
tiles' translations (the same cell size, orientation and height scale), of one leaf and
level of detail, filling a rectangle of ``columns x rows`` tiles, each giving its border
samples as its neighbour does. The merged grid holds its levels alone: its samples are its
tiles', pooled in the order of their places (:func:`~mi_heightfield.mipmap.pooled`), from
which it reads a cell's corners at its tile's cell (:meth:`MergedGrid.corners`), and the
tiles keep their own levels for their own queries. The merged levels add about 0.55 bytes
per sample.

The hits are those of one field on the merged grid: the same traversal in the merged
grid's frame, whose float64 ray differs from a tile's own by the rounding of a translation
by whole tiles, so that a hit agrees with the tile's own to rounding (not to the bit), and
a ray through a shared border finds the hit of either tile.
"""

import numpy as np
import drjit as dr
import mitsuba as mi

from .heightmap import MAX_SAMPLES
from .mipmap import MaxMipmap, pooled
from .shape import lod_footprint
from .surface import cell_corners
from .traversal import GridConstants, traverse

#: How far a tile's corner may lie from a whole cell of the first tile's grid, in cells,
#: and how far its frame's axes may differ from the first tile's (relative): the float64
#: rounding of the tiles' placements, far below a cell. Placements given in float32 (a
#: ``mi.ScalarTransform4f``) may lie farther off by their own rounding
#: (:data:`PLACEMENT_ROUNDING` of their world coordinates).
PLACEMENT_TOLERANCE = 1e-6
#: The relative rounding of world coordinates given in float32 (2^-24), with a margin.
PLACEMENT_ROUNDING = 2.0 ** -20
#: The most a placement's rounding may amount to, in cells, for the tiles to merge: beyond
#: it their lattice is not known to a tenth of a cell, and they are walked tile by tile.
LEAST_CERTAIN_CELL = 0.1


def _lattice_offsets(fields):
    """Each field's grid-space origin in the first field's grid space, as whole cells
    ``(F x 2, int)``, or None where a field's frame is not the first's translated by whole
    cells (another cell size, orientation or height scale, or a fraction of a cell beyond
    the rounding of the placements)."""
    first = fields[0].grid_from_world64
    worlds = [np.linalg.inv(field.grid_from_world64) for field in fields]
    # The rounding of the tiles' world placements, in the first tile's grid units.
    magnitude = max(np.abs(world[:3, 3]).max() for world in worlds)
    rounding = PLACEMENT_ROUNDING * magnitude * np.abs(first[:3, :3]).max(axis=1)
    if rounding[:2].max() > LEAST_CERTAIN_CELL:
        return None  # the placements cannot tell the tiles' cells apart
    height_span = max(1.0, *np.abs(fields[0].mipmap.height_range))  # raw height units
    offsets = []
    for world in worlds:
        to_first = first @ world
        offset = to_first[:3, 3]
        if np.abs(to_first[:3, :3] - np.eye(3)).max() > PLACEMENT_TOLERANCE or \
                abs(offset[2]) > PLACEMENT_TOLERANCE * height_span + rounding[2]:
            return None
        whole = np.round(offset[:2])
        off = np.abs(offset[:2] - whole)
        if np.any(off > PLACEMENT_TOLERANCE * np.maximum(1.0, np.abs(whole)) + rounding[:2]):
            return None
        offsets.append(whole.astype(np.int64))
    return np.array(offsets)


def _one_level_of_detail(fields):
    """Whether ``fields`` share one level of detail: one ``lod_angle``, and world units of
    a cell and of a height that differ by no more than their placements' rounding (a tile's
    cell width is computed from its own placement)."""
    angles, units = zip(*((f.lod_units[0], f.lod_units[1:]) for f in fields))
    units = np.array(units)
    return len(set(angles)) == 1 and np.all(
        np.abs(units - units[0]) <= PLACEMENT_TOLERANCE * np.abs(units[0]))


def _tile_places(fields):
    """``(columns, rows, column, row, origin, size, last_size)``: where each field lies in
    a rectangle of ``columns x rows`` tiles, ``origin`` the rectangle's corner in the first
    field's grid space (whole cells), ``size`` the cells ``(Tx, Ty)`` of a tile and
    ``last_size`` those of the last column's and the last row's tiles (a raster cut into
    tiles of one size leaves the rest in them); or None where the fields are not such
    tiles."""
    if len({f.leaf_kind for f in fields}) != 1 or not _one_level_of_detail(fields):
        return None
    offsets = _lattice_offsets(fields)
    if offsets is None:
        return None
    origin = offsets.min(axis=0)
    steps = offsets - origin
    sizes = np.array([(f.mipmap.nx, f.mipmap.ny) for f in fields])
    corner = np.flatnonzero((steps == 0).all(axis=1))
    if len(corner) != 1:
        return None
    size = sizes[corner[0]]
    if (steps % size).any():
        return None
    column, row = (steps // size).T
    columns, rows = int(column.max()) + 1, int(row.max()) + 1
    if columns * rows != len(fields) or len(set(zip(column, row))) != len(fields):
        return None
    last_size = []
    for axis, place, count in ((0, column, columns), (1, row, rows)):
        last = sizes[place == count - 1, axis]
        if (sizes[place < count - 1, axis] != size[axis]).any() or (last != last[0]).any():
            return None
        last_size.append(int(last[0]))
    return columns, rows, column, row, origin, tuple(int(n) for n in size), tuple(last_size)


def _merged_cells(places):
    """The merged grid's cells ``(width, height)`` of the tiles' ``places``
    (:func:`_tile_places`)."""
    columns, rows, _, _, _, size, last_size = places
    return tuple((count - 1) * n + last for count, n, last in zip((columns, rows), size,
                                                                  last_size))


def _merged_heights(fields, places):
    """The fields' heights as one row-major grid of samples, or None where two tiles give a
    shared border sample differently (bitwise)."""
    columns, rows, column, row, _, (nx, ny), _ = places
    width, height = _merged_cells(places)
    merged = np.full((height + 1, width + 1), np.nan, dtype=np.float32)
    for field, i, j in zip(fields, column, row):
        mip = field.mipmap
        tile = np.asarray(mip.heights.numpy()).reshape(mip.ny + 1, mip.nx + 1)
        window = merged[j * ny:j * ny + mip.ny + 1, i * nx:i * nx + mip.nx + 1]
        given = ~np.isnan(window)
        if not np.array_equal(window[given], tile[given]):
            return None
        window[...] = tile
    return merged


class MergedGrid:
    """The tiles ``fields`` (a table's, in its order) merged into one mipmap, or see
    :func:`merged_grid`: what :func:`~mi_heightfield.traversal.traverse` reads of a mipmap
    (its levels and :meth:`corners`), with the :class:`GridConstants` of the merged grid.
    Making it pools the tiles' samples (their mipmaps then view the pool). A plain class:
    the table that holds it is one too."""

    def __init__(self, fields, places, heights):
        columns, rows, column, row, origin, size, _ = places
        merged = MaxMipmap(mi.Float(heights.ravel()), *heights.shape)
        self.maxima, self.minima = merged.maxima, merged.minima
        self.constants = GridConstants.of(merged)  # the merged samples are dropped with it
        # The merged grid's frame: the first tile's, from the rectangle's corner.
        shift = np.eye(4)
        shift[:2, 3] = -origin
        self.grid_from_world = dr.opaque(mi.Transform4d(shift @ fields[0].grid_from_world64))
        # The table's index of the tile in each place of the rectangle, row-major.
        order = np.empty(columns * rows, dtype=np.int64)
        order[row * columns + column] = np.arange(len(fields))
        self.fields_at = mi.UInt32(order.astype(np.uint32))
        self.tile_size = tuple(dr.opaque(mi.Int32, n) for n in size)
        self.tile_scales = tuple(dr.opaque(mi.Float, 1 / n) for n in size)
        self.tile_counts = tuple(dr.opaque(mi.Int32, count) for count in (columns, rows))
        # The tiles' samples pooled in the order of their places (the table's one copy of
        # them), where corners() reads them; sample_starts gives each tile's start in the
        # table's order.
        mips = [fields[index].mipmap for index in order]
        self.samples, starts = pooled(mips, 'samples')
        self.sample_starts = [0] * len(fields)
        for index, start in zip(order, starts):
            self.sample_starts[index] = start
        # What corners() finds a tile's samples by: the stored sizes of a tile, of one of
        # the last column (of the first row) and of one of the last row, so of a row of
        # tiles; the width in tiles of 8 samples of a tile and of one of the last column.
        first, last_column = mips[0], mips[columns - 1]
        tile, column_end, row_end = (dr.width(mip.samples) for mip in (
            first, last_column, mips[(rows - 1) * columns]))
        row_size = (columns - 1) * tile + column_end
        assert starts == [j * row_size + i * (tile if j < rows - 1 else row_end)
                          for j in range(rows) for i in range(columns)]
        self.stored_sizes = tuple(dr.opaque(mi.UInt32, n) for n in (row_size, tile, row_end))
        self.sample_tiles = tuple(dr.opaque(mi.UInt32, mip.sample_tiles)
                                  for mip in (first, last_column))
        self.lod_units = fields[0].lod_units
        self.leaf = fields[0].intersect_leaf

    @property
    def nbytes(self):
        """Bytes the merged grid adds to its tiles': its levels (the samples are theirs)."""
        return 4 * (dr.width(self.maxima) + dr.width(self.minima))

    def tile_of(self, ix, iy):
        """``(column, row, cell_x, cell_y)``: the tile that holds merged cell ``(ix, iy)``,
        and the cell in that tile (the float quotient corrected where it rounds into a
        neighbour; the last column and row take the rest)."""
        (nx, ny), (columns, rows) = self.tile_size, self.tile_counts
        place = []
        for c, n, scale, count in ((ix, nx, self.tile_scales[0], columns),
                                   (iy, ny, self.tile_scales[1], rows)):
            c = mi.Int32(c)
            i = mi.Int32(dr.floor((mi.Float(c) + 0.5) * scale))
            i = dr.select(c < i * n, i - 1, dr.select(c >= (i + 1) * n, i + 1, i))
            place.append(dr.clip(i, 0, count - 1))
        i, j = place
        return i, j, mi.Int32(ix) - i * nx, mi.Int32(iy) - j * ny

    def corners(self, ix, iy, fetch=True):
        """Corner heights of merged cell ``(ix, iy)``, from its tile's samples in the pool:
        the rows of tiles before its own are whole rows, and the tiles before it in its
        row are tiles of the first columns' width, of its row's height."""
        i, j, x, y = self.tile_of(ix, iy)
        columns, rows = self.tile_counts
        row_size, tile, row_end = self.stored_sizes
        start = mi.UInt32(j) * row_size + mi.UInt32(i) * dr.select(j == rows - 1, row_end, tile)
        width = dr.select(i == columns - 1, self.sample_tiles[1], self.sample_tiles[0])
        return cell_corners(self.samples, width, x, y, fetch, start)

    def trace(self, ray, tmax, active, any_hit):
        """The merged field's traversal of world-space ``ray`` within ``tmax``, its hit
        mapped to its tile: ``(hit, t, tile's index in the table, cell_x, cell_y, u, v)``
        with the cell the tile's own."""
        ray = dr.detach(ray)
        o = self.grid_from_world @ mi.Point3d(ray.o)
        d = self.grid_from_world @ mi.Vector3d(ray.d)
        angle, cell_width, height_unit = self.lod_units
        footprint = None
        if angle > 0:  # as each tile's own (shape.trace)
            footprint = lod_footprint(dr.norm(ray.d) * angle, dr.opaque(mi.Float, cell_width),
                                      dr.opaque(mi.Float, height_unit))
        result = traverse(self, self.leaf, o, d, 0.0, mi.Float64(tmax), active,
                          footprint=footprint, any_hit=any_hit, constants=self.constants)
        i, j, cell_x, cell_y = self.tile_of(result.cell_x, result.cell_y)
        tile = dr.gather(mi.UInt32, self.fields_at, mi.UInt32(j * self.tile_counts[0] + i),
                         result.hit)
        return result.hit, result.t, tile, cell_x, cell_y, result.u, result.v


def merged_grid(fields):
    """The :class:`MergedGrid` of ``fields``, or None where they are not tiles of one
    lattice that merge (see the module docstring) or would hold more samples than one
    field may."""
    if len(fields) < 2:
        return None
    places = _tile_places(fields)
    if places is None:
        return None
    width, height = _merged_cells(places)
    if (width + 1) * (height + 1) > MAX_SAMPLES:
        return None
    heights = _merged_heights(fields, places)
    return None if heights is None else MergedGrid(fields, places, heights)
