"""Warnings for height fields meant as the tiles of one terrain that will not meet.

A DEM in tiles is placed tile by tile, and these mistakes leave it torn without any error:

* tiles of two CRSs placed by one ``ground_origin`` (each origin is read in its own
  tile's CRS, see :func:`mi_heightfield.geotiff.georeference`), or georeferenced tiles
  without one, each centred on the world origin;
* tiles that do not share their border samples. Many DEMs come so (N x N pixels a tile,
  the next tile's first column one pixel on), and the surface of a field spans only its
  own samples, so that the cells between two such tiles are missing: a crack one sample
  wide, through which rays fall.

The package's loaders (:func:`mi_heightfield.loading.check_integrator`) log them, with the
fix; none stops the scene from loading, as fields may be placed so on purpose.
"""

import numpy as np
import mitsuba as mi

#: How many fields, or pairs of them, a warning names.
NAMED = 3
#: A cell's side counts as along a world axis where its other components are at most this
#: fraction of it (a quarter turn in float32 leaves 4e-8).
AXIS_TOLERANCE = 1e-6
#: Pairs of fields compared at once by :func:`cracks` (its arrays' size).
PAIRS_AT_ONCE = 2 ** 18


def warn_of_mixed_grounds(fields):
    """Log a warning where ``fields`` placed by a ``ground_origin`` name more than one CRS:
    each origin is then in its own CRS's coordinates, and such tiles meet only where every
    origin names the same point on the ground (one CRS's tiles, given one origin, meet at
    their shared samples by themselves)."""
    crss = {}
    for field in fields:
        if field.ground_origin is not None:
            crss.setdefault(field.ground.crs, []).append(field.id())
    if len(crss) > 1:
        named = '; '.join(f"{crs}: {', '.join(ids)}" for crs, ids in sorted(crss.items()))
        mi.Log(mi.LogLevel.Warn,
               f"heightfield: the fields placed by 'ground_origin' lie in {len(crss)} CRSs "
               f"({named}); each 'ground_origin' is read in its own field's CRS, so they "
               f"line up only if every one names the same point on the ground; reproject "
               f"the tiles into one CRS (gdalwarp -t_srs) to place them by one origin")


def warn_of_stacked_grounds(fields):
    """Log a warning where more than one field is georeferenced without a ``ground_origin``:
    each is then centred on the world origin, so that tiles of one DEM lie on top of one
    another instead of side by side."""
    centred = [field.id() for field in fields
               if field.ground is not None and field.ground_origin is None]
    if len(centred) > 1:
        named = _listed(centred, ', ')
        mi.Log(mi.LogLevel.Warn,
               f"heightfield: {len(centred)} fields are georeferenced without a "
               f"'ground_origin' ({named}): each is centred on the world origin, so tiles of "
               f"one DEM lie on top of one another; give them all one 'ground_origin' (the "
               f"CRS point the world origin lies at), or read GeoTIFF tiles as one field (a "
               f"'filename' pattern such as 'tiles/*.tif')")


def _listed(names, separator):
    """The first :data:`NAMED` of ``names`` joined by ``separator``, and how many more."""
    more = f" and {len(names) - NAMED} more" if len(names) > NAMED else ''
    return separator.join(names[:NAMED]) + more


def _level_grids(fields):
    """The fields whose grids lie level and along the world's x and y axes (turned by
    quarter turns or mirrored at most), each as ``(field, lo, hi, pitch)``: its world
    rectangle from its first to its last samples (x, y) and its cell's width along x and
    y."""
    def along_x_or_y(cell):  # to float32's rounding of a rotation
        size = np.abs(cell)
        return np.argmax(size) != 2 and np.sort(size)[:2].max() <= AXIS_TOLERANCE * size.max()

    grids = []
    for field in fields:
        to_world = np.linalg.inv(field.grid_from_world64)  # grid (cell units) -> world
        cell_x, cell_y = to_world[:3, 0], to_world[:3, 1]
        if not (along_x_or_y(cell_x) and along_x_or_y(cell_y)):
            continue  # tilted, or turned by another angle
        cell_x, cell_y = (np.where(np.abs(cell) == np.abs(cell).max(), cell, 0)
                          for cell in (cell_x, cell_y))
        corner = to_world[:2, 3]
        far = corner + field.mipmap.nx * cell_x[:2] + field.mipmap.ny * cell_y[:2]
        pitch = np.abs(cell_x[:2] + cell_y[:2])
        grids.append((field, np.minimum(corner, far), np.maximum(corner, far), pitch))
    return grids


def cracks(fields):
    """The pairs of ``fields`` (their ids, and the gap's width) that lie side by side with a
    gap of about one cell between them: level grids of the same cell size, one beyond the
    other's edge by half a cell to one and a half cells, facing each other along more than
    a cell. Compared a block of :data:`PAIRS_AT_ONCE` pairs at a time (1024 fields: 0.1 s)."""
    grids = _level_grids(fields)
    if len(grids) < 2:
        return []
    lo, hi, pitch = (np.array([grid[part] for grid in grids]) for part in (1, 2, 3))
    found = []
    rows = max(1, PAIRS_AT_ONCE // len(grids))
    for first in range(0, len(grids), rows):
        a = slice(first, first + rows)
        same = np.all(np.abs(pitch[a, None] - pitch[None]) <= 1e-3 * pitch[a, None], axis=2)
        for axis in (0, 1):
            other = 1 - axis
            facing = (np.minimum(hi[a, None, other], hi[None, :, other])
                      - np.maximum(lo[a, None, other], lo[None, :, other]))
            gap = lo[None, :, axis] - hi[a, None, axis]  # the second beyond the first
            cracked = (same & (facing > pitch[a, None, other]) & (gap > 0.5 * pitch[a, None, axis])
                       & (gap < 1.5 * pitch[a, None, axis]))
            for i, j in zip(*np.nonzero(cracked)):
                found.append((min(first + i, j), max(first + i, j), float(gap[i, j])))
    return [(grids[i][0].id(), grids[j][0].id(), gap) for i, j, gap in sorted(found)]


def warn_of_cracks(fields):
    """Log a warning where :func:`cracks` finds tiles that leave a gap of a cell between
    them, naming the first :data:`NAMED` and the fix."""
    found = cracks(fields)
    if not found:
        return
    named = _listed([f"{a} and {b} ({gap:.4g} apart)" for a, b, gap in found], '; ')
    mi.Log(mi.LogLevel.Warn,
           f"heightfield: {len(found)} pair{'s' if len(found) > 1 else ''} of fields lie "
           f"side by side one cell apart "
           f"({named}): tiles that do not share their border samples leave the cells "
           f"between them out, and rays fall through that crack; read GeoTIFF tiles as one "
           f"field (a 'filename' pattern such as 'tiles/*.tif' with 'georeference'), give "
           f"tiles that repeat their neighbours' first row and column (gdal_translate "
           f"-srcwin with one pixel more), or mosaic them into one raster (gdalbuildvrt, "
           f"then gdal_translate)")
