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
#: The gap, in cells, between the edges of two fields that tear a terrain apart: a crack of
#: one missing cell (tiles that do not share their border samples), and no gap at all (a
#: shared border, whose samples :func:`steps` compares). Open intervals.
CRACK_GAP = (0.5, 1.5)
SHARED_BORDER_GAP = (-0.1, 0.1)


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


def _side_by_side(grids, gaps):
    """For each window ``(low, high)`` of ``gaps`` (in cells), the pairs ``(i, j, axis,
    gap)`` of ``grids`` (:func:`_level_grids`) of the same cell size that face each other
    along more than a cell, the second beyond the first's edge along ``axis`` by ``gap``
    world units, strictly between ``low`` and ``high`` cells of the first's width along
    ``axis``.

    The grids are sorted by their near edge along each axis, so that each is compared only
    with the grids whose near edge lies within the windows of its far edge (a binary
    search; widened by a thousandth of a cell, then tested exactly), a block of about
    :data:`PAIRS_AT_ONCE` pairs at a time: 100 x 100 tiles take 0.2 s, where comparing
    every pair took 5 s."""
    lo, hi, pitch = (np.array([grid[part] for grid in grids]) for part in (1, 2, 3))
    low, high = min(gap[0] for gap in gaps) - 1e-3, max(gap[1] for gap in gaps) + 1e-3
    found = [[] for _ in gaps]
    for axis in (0, 1):
        other = 1 - axis
        order = np.argsort(lo[:, axis], kind='stable')
        near_edges = lo[order, axis]
        first = np.searchsorted(near_edges, hi[:, axis] + low * pitch[:, axis], 'left')
        counts = np.searchsorted(near_edges, hi[:, axis] + high * pitch[:, axis],
                                 'right') - first
        cuts = np.searchsorted(np.cumsum(counts),
                               np.arange(PAIRS_AT_ONCE, counts.sum(), PAIRS_AT_ONCE))
        for rows in np.split(np.arange(len(grids)), cuts):
            i = np.repeat(rows, counts[rows])
            within = np.arange(len(i)) - np.repeat(np.cumsum(counts[rows]) - counts[rows],
                                                   counts[rows])
            j = order[first[i] + within]
            same = np.all(np.abs(pitch[i] - pitch[j]) <= 1e-3 * pitch[i], axis=1)
            facing = (np.minimum(hi[i, other], hi[j, other])
                      - np.maximum(lo[i, other], lo[j, other]))
            gap = lo[j, axis] - hi[i, axis]  # the second beyond the first
            candidate = same & (facing > pitch[i, other]) & (i != j)
            for window, (least, most) in zip(found, gaps):
                near = candidate & (gap > least * pitch[i, axis]) & (gap < most * pitch[i, axis])
                window += [(int(a), int(b), axis, float(g))
                           for a, b, g in zip(i[near], j[near], gap[near])]
    return found


def torn_borders(fields):
    """Where ``fields``, meant as a terrain's tiles, tear apart, from one search for fields
    side by side (:func:`_side_by_side`): ``(cracks, steps)``, the pairs of field ids with
    the gap's width (:data:`CRACK_GAP`), and with the largest difference between the heights
    they give their shared border (:data:`SHARED_BORDER_GAP`), each sorted."""
    grids = _level_grids(fields)
    if len(grids) < 2:
        return [], []
    apart, sharing = _side_by_side(grids, (CRACK_GAP, SHARED_BORDER_GAP))

    def named(pairs):
        return [(grids[i][0].id(), grids[j][0].id(), size)
                for i, j, size in sorted((min(i, j), max(i, j), size) for i, j, size in pairs)]
    return named((i, j, gap) for i, j, _, gap in apart), named(_border_steps(grids, sharing))


def cracks(fields):
    """The pairs of ``fields`` (their ids, and the gap's width) that lie side by side with a
    gap of about one cell between them: level grids of the same cell size, one beyond the
    other's edge by half a cell to one and a half cells, facing each other along more than
    a cell (:func:`torn_borders`)."""
    return torn_borders(fields)[0]


def steps(fields):
    """The pairs of ``fields`` (their ids, and the largest difference, in world units) that
    share a border, side by side on one lattice of samples, but give its samples different
    heights: the surface steps there, and rays pass through the slit between the two edges.
    Level grids of the same cell size whose edges meet (to a tenth of a cell;
    :func:`torn_borders`)."""
    return torn_borders(fields)[1]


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


def _border_steps(grids, sharing):
    """The pairs ``(i, j, difference)`` of ``sharing`` (pairs of :func:`_side_by_side` whose
    edges meet) whose border samples differ in height by more than 1e-6 of their heights or
    cells."""
    if not sharing:
        return []
    i, j, axis = (np.array([pair[part] for pair in sharing]) for part in (0, 1, 2))
    lo, hi, pitch = (np.array([grid[part] for grid in grids]) for part in (1, 2, 3))
    other = 1 - axis
    start = np.maximum(lo[i, other], lo[j, other])
    end = np.minimum(hi[i, other], hi[j, other])
    step = pitch[i, other]
    counts = np.floor((end - start) / step + 1e-3).astype(np.int64) + 1
    starts = np.cumsum(counts) - counts  # each pair's first point
    pair_of = np.repeat(np.arange(len(i)), counts)
    along = start[pair_of] + step[pair_of] * (np.arange(len(pair_of)) - starts[pair_of])
    edge = hi[i, axis][pair_of]
    points = np.where((axis[pair_of] == 0)[:, None], np.stack([edge, along], axis=1),
                      np.stack([along, edge], axis=1))
    # Each field's points, of both sides of its pairs, in one gather.
    owner = np.concatenate([i[pair_of], j[pair_of]])
    z, on = np.empty(len(owner)), np.empty(len(owner), bool)
    by_owner = np.argsort(owner, kind='stable')
    for mine in np.split(by_owner, np.flatnonzero(np.diff(owner[by_owner])) + 1):
        z[mine], on[mine] = _border_heights(grids[owner[mine[0]]][0],
                                            points[mine % len(points)])
    (z_i, z_j), (on_i, on_j) = np.split(z, 2), np.split(on, 2)
    both = on_i & on_j
    difference = np.maximum.reduceat(np.where(both, np.abs(z_i - z_j), 0), starts)
    scale = np.maximum(np.maximum.reduceat(np.where(both, np.maximum(np.abs(z_i), np.abs(z_j)),
                                                    0), starts), pitch[i].max(axis=1))
    stepped = (np.add.reduceat(both, starts) > 0) & (difference > 1e-6 * scale)
    return [(int(a), int(b), float(d)) for a, b, d in
            zip(i[stepped], j[stepped], difference[stepped])]


def warn_of_torn_tiles(fields):
    """Log a warning where :func:`torn_borders` finds tiles that leave a gap of a cell
    between them, and one where it finds tiles whose shared border differs, each naming the
    first :data:`NAMED` pairs and the fix."""
    found_cracks, found_steps = torn_borders(fields)
    if found_cracks:
        _warn_of_cracks(found_cracks)
    if found_steps:
        _warn_of_steps(found_steps)


def _warn_of_steps(found):
    """Log the steps :func:`torn_borders` found (``found``), with the fix."""
    named = _listed([f"{a} and {b} (by up to {difference:.4g})" for a, b, difference in found],
                    '; ')
    mi.Log(mi.LogLevel.Warn,
           f"heightfield: {len(found)} pair{'s' if len(found) > 1 else ''} of fields share "
           f"a border but give its samples different heights ({named}): the surface steps "
           f"there and rays pass through the slit between the two edges, and such tiles "
           f"are traced one by one rather than as one field; give both tiles the same border "
           f"samples (cut them from one raster, each repeating its neighbour's first row and "
           f"column), or, where the tiles' voids were filled (nodata_fill), each from its own "
           f"samples, read GeoTIFF tiles as one field with a filename pattern and "
           f"georeference (filename='tiles/*.tif'), which fills the voids over all of them")


def _warn_of_cracks(found):
    """Log the cracks :func:`torn_borders` found (``found``), with the fix."""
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
