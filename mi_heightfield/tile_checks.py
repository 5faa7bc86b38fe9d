"""Warnings for height fields meant as the tiles of one terrain that will not meet.

A DEM in tiles is placed tile by tile, and these mistakes leave it torn without any error:

* tiles of two CRSs placed by one ``ground_origin`` (each origin is read in its own
  tile's CRS, see :func:`mi_heightfield.geotiff.georeference`), or georeferenced tiles
  without one, each centred on the world origin;
* tiles that do not share their border samples. Many DEMs come so (N x N pixels a tile,
  the next tile's first column one pixel on), and the surface of a field spans only its
  own samples, so that the cells between two such tiles are missing: a crack one sample
  wide, through which rays fall;
* tiles that share a border but give its samples different heights (each tile scaled or
  filtered on its own): the surface steps there, with a slit between the two edges.

The package's loaders (:func:`mi_heightfield.loading.check_integrator`) log them, with the
fix; none stops the scene from loading, as fields may be placed so on purpose.
"""

import numpy as np
import drjit as dr
import mitsuba as mi

from .mipmap import tiled_index

#: How many fields, or pairs of them, a warning names.
NAMED = 3
#: A cell's side counts as along a world axis where its other components are at most this
#: fraction of it (a quarter turn in float32 leaves 4e-8).
AXIS_TOLERANCE = 1e-6
#: Pairs of fields compared at once by :func:`_side_by_side` (its arrays' size).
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


def _side_by_side(grids, touching):
    """The pairs ``(i, j, axis)`` of ``grids`` (:func:`_level_grids`) of the same cell size
    that face each other along more than a cell, the second beyond the first's edge along
    ``axis`` by a gap that ``touching(gap, pitch)`` accepts (arrays of the pairs' gaps and
    cell widths along ``axis``). Compared a block of :data:`PAIRS_AT_ONCE` pairs at a time."""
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
            near = same & (facing > pitch[a, None, other]) & touching(gap, pitch[a, None, axis])
            found += [(first + i, j, axis, float(gap[i, j])) for i, j in zip(*np.nonzero(near))]
    return found


def cracks(fields):
    """The pairs of ``fields`` (their ids, and the gap's width) that lie side by side with a
    gap of about one cell between them: level grids of the same cell size, one beyond the
    other's edge by half a cell to one and a half cells, facing each other along more than
    a cell (1024 fields: 0.1 s)."""
    grids = _level_grids(fields)
    if len(grids) < 2:
        return []
    found = _side_by_side(grids, lambda gap, pitch: (gap > 0.5 * pitch) & (gap < 1.5 * pitch))
    pairs = sorted((min(i, j), max(i, j), gap) for i, j, _, gap in found)
    return [(grids[i][0].id(), grids[j][0].id(), gap) for i, j, gap in pairs]


def _border_heights(field, points):
    """World z of ``field``'s surface at its samples nearest the world ``points`` (``P x
    2``), and whether each point lies on one of its samples (to 1e-3 of a cell)."""
    mip, to_grid = field.mipmap, field.grid_from_world64
    grid = to_grid[:2, :2] @ points.T + to_grid[:2, 3:4]
    sample = np.rint(grid)
    on = (np.abs(grid - sample).max(axis=0) < 1e-3) & (sample[0] >= 0) & (sample[1] >= 0) \
        & (sample[0] <= mip.nx) & (sample[1] <= mip.ny)
    x, y = (np.clip(sample[axis], 0, size).astype(np.int64)
            for axis, size in ((0, mip.nx), (1, mip.ny)))
    index = mi.UInt32(tiled_index(x, y, mip.sample_tiles).astype(np.uint32))
    raw = dr.gather(mi.Float, mip.samples, index).numpy().astype(np.float64)
    world = np.linalg.inv(to_grid) @ np.stack([x, y, raw, np.ones_like(raw)])
    return world[2], on


def steps(fields):
    """The pairs of ``fields`` (their ids, and the largest difference, in world units) that
    share a border, side by side on one lattice of samples, but give its samples different
    heights: the surface steps there, and rays pass through the slit between the two edges.
    Level grids of the same cell size whose edges meet (to a tenth of a cell)."""
    grids = _level_grids(fields)
    if len(grids) < 2:
        return []
    found = []
    for i, j, axis, _ in _side_by_side(grids, lambda gap, pitch: np.abs(gap) < 0.1 * pitch):
        (a, lo_a, hi_a, pitch), (b, lo_b, hi_b, _) = grids[i], grids[j]
        other = 1 - axis
        start, end = max(lo_a[other], lo_b[other]), min(hi_a[other], hi_b[other])
        along = start + pitch[other] * np.arange(int(np.floor((end - start) / pitch[other]
                                                              + 1e-3)) + 1)
        points = np.empty((len(along), 2))
        points[:, axis], points[:, other] = hi_a[axis], along
        (za, on_a), (zb, on_b) = _border_heights(a, points), _border_heights(b, points)
        both = on_a & on_b
        if not both.any():
            continue
        difference = np.abs(za - zb)[both].max()
        scale = max(np.abs(za[both]).max(), np.abs(zb[both]).max(), pitch.max())
        if difference > 1e-6 * scale:
            found.append((min(i, j), max(i, j), float(difference)))
    return [(grids[i][0].id(), grids[j][0].id(), difference) for i, j, difference in sorted(found)]


def warn_of_steps(fields):
    """Log a warning where :func:`steps` finds tiles whose shared border differs, naming
    the first :data:`NAMED` and the fix."""
    found = steps(fields)
    if not found:
        return
    named = _listed([f"{a} and {b} (by up to {difference:.4g})" for a, b, difference in found],
                    '; ')
    mi.Log(mi.LogLevel.Warn,
           f"heightfield: {len(found)} pair{'s' if len(found) > 1 else ''} of fields share "
           f"a border but give its samples different heights ({named}): the surface steps "
           f"there and rays pass through the slit between the two edges, and such tiles "
           f"are traced one by one rather than as one field; give both tiles the same border "
           f"samples (cut them from one raster, each repeating its neighbour's first row and "
           f"column)")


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
