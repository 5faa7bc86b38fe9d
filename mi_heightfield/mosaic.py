"""GeoTIFF tiles of one DEM, or SRTM tiles (:mod:`mi_heightfield.srtm`), read as one height
field: a mosaic.

A DEM often comes in tiles, and tiles of N x N pixels, whose neighbour starts one pixel on,
leave a crack one cell wide between them when each is a field of its own
(:mod:`mi_heightfield.tile_checks`). A ``filename`` with a glob pattern (``*``, ``?`` or
``[...]``) and ``georeference`` names such tiles: they are read one by one as the field
would read each (``channel``, ``nodata``, a tile's voids by its no-data value and mask) and
laid on one grid by their georeferencing, as GDAL's ``gdalbuildvrt`` lays them. Samples two
tiles hold (tiles that repeat their neighbours' border) take the later tile's, by name,
unless it is a void there. The voids and the samples no tile holds (a tile missing from a
rectangle) are missing samples of the mosaic, filled or refused by ``nodata_fill`` over the
whole of it, as the raster ``gdalbuildvrt`` and ``gdal_translate`` make of the tiles is
(``'nearest'`` fills a void at a tile's border from the tile beside it as well). The tiles
must share a CRS, a pixel size and the unit of their heights where they name it, and lie on
one lattice of samples (to a millionth of a pixel). Geographic tiles across the antimeridian
(179 E beside 180 W) lie side by side, the short way round from the first tile.

The field is then one shape, one mipmap and one traversal: no crack, no table of tiles to
walk, one copy of the samples.
"""

import glob
from pathlib import Path

import numpy as np

from .geotiff import (GEOREFERENCED_SUFFIXES, GeoReferenceError, RasterGrid, georeference,
                      nearest_turn, placed_grid, raster_grid)
from .crs_units import metres_per_unit
from .heightmap import REFUSING_FILLS, HeightFile, HeightMapError, checked_grid_shape

#: The characters that make a ``filename`` a glob pattern of tiles.
PATTERN_CHARACTERS = '*?['
#: How far off the lattice of the first tile's samples (in pixels) a tile's may lie.
LATTICE_TOLERANCE = 1e-6


def is_pattern(name):
    """Whether the ``filename`` ``name`` is a glob pattern of tiles."""
    return any(character in str(name) for character in PATTERN_CHARACTERS)


def tile_paths(pattern):
    """The files the glob ``pattern`` (absolute, or relative to the working directory)
    matches, sorted by name; refused where it matches none, or a file that is neither a
    TIFF nor an SRTM tile."""
    paths = sorted(Path(path) for path in glob.glob(str(pattern)) if Path(path).is_file())
    if not paths:
        raise HeightMapError(f"{pattern}: the pattern matches no file; give the tiles' folder "
                             f"and a pattern such as 'tiles/*.tif'")
    others = [path.name for path in paths
              if not path.name.lower().endswith(GEOREFERENCED_SUFFIXES)]
    if others:
        raise HeightMapError(f"{pattern}: a mosaic is made of GeoTIFF or SRTM tiles, but the "
                             f"pattern also matches {', '.join(others[:3])}; narrow it to "
                             f"the .tif or .hgt files")
    return paths


def _other_units(units, others):
    """Whether two tiles' heights' units (as GDAL names them, or None) are surely not one:
    both named, and of other lengths (or, where a length is not known, other names)."""
    if units is None or others is None:
        return False
    lengths = [metres_per_unit(name) for name in (units, others)]
    if None in lengths:
        return units.strip().lower() != others.strip().lower()
    return not np.isclose(*lengths, rtol=1e-9, atol=0)


def mosaic_grid(paths):
    """``(grid, places)``: the :class:`~mi_heightfield.geotiff.RasterGrid` of the mosaic of
    the tiles ``paths`` and each tile's rectangle in it, ``(row, col, rows, cols)``."""
    grids = [raster_grid(path) for path in paths]
    first = grids[0]
    for path, grid in zip(paths, grids):
        if grid.crs.name != first.crs.name or grid.crs.angular != first.crs.angular:
            raise GeoReferenceError(
                f"{path}: its CRS is {grid.crs.name}, {paths[0].name}'s {first.crs.name}; the "
                f"tiles of a mosaic share one: reproject them (gdalwarp -t_srs)")
        if _other_units(grid.height_units, first.height_units):
            raise GeoReferenceError(
                f"{path}: its heights are in {grid.height_units}, {paths[0].name}'s in "
                f"{first.height_units}; the tiles of a mosaic share a unit of height: convert "
                f"them to one (gdal_calc.py --calc 'A*<factor>')")
        if not np.allclose([grid.dx, grid.dy], [first.dx, first.dy], rtol=1e-9, atol=0):
            raise GeoReferenceError(
                f"{path}: its pixels are {grid.dx!r} x {grid.dy!r}, {paths[0].name}'s "
                f"{first.dx!r} x {first.dy!r}; the tiles of a mosaic share a pixel size: "
                f"resample them to one (gdalwarp -tr)")
    x0, y0 = first.first_sample
    places = []
    for path, grid in zip(paths, grids):
        x, y = grid.first_sample
        if first.crs.angular is not None:  # across the antimeridian: beside the first tile
            x = nearest_turn(x, x0, first.crs.angular[1])
        place = np.array([(y - y0) / first.dy, (x - x0) / first.dx])
        if np.abs(place - np.round(place)).max() > LATTICE_TOLERANCE * max(1.0, *np.abs(place)):
            raise GeoReferenceError(
                f"{path}: its first sample lies {place[1]:.6g} columns and {place[0]:.6g} rows "
                f"from {paths[0].name}'s, off the lattice of its samples; the tiles of a "
                f"mosaic lie on one: resample them onto one grid (gdalwarp -tap -tr)")
        places.append(tuple(int(n) for n in np.round(place)))
    top, left = (min(place[axis] for place in places) for axis in (0, 1))
    places = [(row - top, col - left, grid.rows, grid.cols)
              for (row, col), grid in zip(places, grids)]
    rows = max(row + height for row, _, height, _ in places)
    cols = max(col + width for _, col, _, width in places)
    checked_grid_shape((rows, cols), f"the mosaic of {len(paths)} tiles")
    mosaic = RasterGrid(rows, cols, x0 + left * first.dx, y0 + top * first.dy, first.dx,
                        first.dy, 0.0, first.crs, first.height_units)
    return mosaic, places


def uncovered_samples(grid, places):
    """``(count, (row, col) of the first)`` of the samples of the mosaic ``grid`` that no
    tile covers (``places`` as :func:`mosaic_grid` gives them), counted over the
    rectangles the tiles' edges cut the mosaic into rather than sample by sample: tiles far
    apart make a rectangle of gigabytes."""
    rows = np.unique([0, grid.rows, *(r for r, _, _, _ in places),
                      *(r + n for r, _, n, _ in places)])
    cols = np.unique([0, grid.cols, *(c for _, c, _, _ in places),
                      *(c + m for _, c, _, m in places)])
    covered = np.zeros((len(rows) - 1, len(cols) - 1), dtype=bool)
    for row, col, height, width in places:
        covered[np.searchsorted(rows, row):np.searchsorted(rows, row + height),
                np.searchsorted(cols, col):np.searchsorted(cols, col + width)] = True
    areas = np.outer(np.diff(rows), np.diff(cols))
    count = int(areas[~covered].sum())
    if not count:
        return 0, None
    i, j = np.argwhere(~covered)[0]
    return count, (int(rows[i]), int(cols[j]))


def _refuse_uncovered(grid, places, pattern):
    """Refuse the mosaic ``grid`` of the tiles ``pattern`` matches where its tiles (at
    ``places``) leave samples uncovered, naming how many and the first."""
    count, first = uncovered_samples(grid, places)
    if count:
        raise HeightMapError(
            f"{pattern}: the tiles cover {grid.rows * grid.cols - count:,} of the "
            f"{grid.rows} x {grid.cols} samples of their mosaic's rectangle, and no tile holds "
            f"the other {count:,}, first at (row, col) = {first}; give the tiles missing from "
            f"the rectangle, or pass nodata_fill='min' or 'nearest' to fill it")


def read_mosaic(pattern, reading):
    """The :class:`~mi_heightfield.heightmap.HeightFile` of the tiles ``pattern`` matches,
    each read with ``reading`` (a :class:`~mi_heightfield.shape.HeightReading`) and laid
    on the mosaic's grid (:func:`mosaic_grid`), a tile's voids transparent (a later tile's
    void keeps an earlier tile's sample, as in ``gdalbuildvrt``); its missing samples, the
    tiles' voids among them, filled by ``reading.nodata_fill`` over the whole mosaic."""
    paths = tile_paths(pattern)
    grid, places = mosaic_grid(paths)
    if reading.nodata_fill in REFUSING_FILLS:  # before the whole rectangle is allocated
        _refuse_uncovered(grid, places, pattern)
    heights = np.full((grid.rows, grid.cols), np.nan, dtype=np.float32)
    nodata = None
    for path, (row, col, _, _) in zip(paths, places):
        tile = reading.read(path, fill=False)  # its voids NaN, filled over the whole mosaic
        region = heights[row:row + tile.heights.shape[0], col:col + tile.heights.shape[1]]
        np.copyto(region, tile.heights, where=~np.isnan(tile.heights))
        nodata = tile.nodata if nodata is None else nodata
    source = f"the mosaic of {len(paths)} tiles {pattern} (samples no tile holds are missing)"
    return HeightFile(reading.grid(heights, source=source, copy=False), nodata)


def mosaic_georeference(pattern, origin=None):
    """The :class:`~mi_heightfield.geotiff.GeoReference` of the mosaic of the tiles
    ``pattern`` matches, as :func:`~mi_heightfield.geotiff.georeference` places one file."""
    grid, _ = mosaic_grid(tile_paths(pattern))
    return placed_grid(grid, origin, pattern)


def ground_of(name, origin=None):
    """The :class:`~mi_heightfield.geotiff.GeoReference` of the file ``name``, or of the
    mosaic of the tiles it names where it is a pattern (:func:`is_pattern`)."""
    return (mosaic_georeference if is_pattern(name) else georeference)(name, origin)
