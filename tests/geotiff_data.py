"""The GeoTIFFs of ``tests/test_geotiff.py``: what they hold, and the GDAL commands that made them.

Both are a 40 x 56 crop (rows 150:190, columns 200:256) of the Jacksboro fault DEM shipped in
the package (:func:`mi_heightfield.terrain.jacksboro_dem`, 3 arc-seconds per pixel, row 0
north), with voids punched in it, written by GDAL's own GeoTIFF driver:

* ``dem_int16_lzw_tiled.tif``: the heights in metres as int16, in EPSG:4326 (longitude,
  latitude in degrees; the DEM's own grid), tiled 16 x 16 (so the 40 x 56 raster has partial
  tiles), LZW, no-data tag -32768 on the voids.
* ``dem_float32_deflate_pred3.tif``: the heights divided by 3 (fractions, so that every
  mantissa bit goes through the floating-point predictor), float32 in strips, deflate with
  ``PREDICTOR=3``, no-data tag -3.4028234663852886e+38 (GDAL's float convention) on the
  voids, georeferenced in UTM zone 16N (EPSG:32616, metres) by the crop's corners
  transformed with ``gdaltransform`` (the samples are not resampled: the grid is the
  geographic one, laid on the UTM corners).

The values go to GDAL as Arc/Info ASCII grids (exact: every float32 written with 9
significant digits). Remake the files from the repository's root with GDAL's command-line
tools (Debian: ``apt-get install gdal-bin``)::

    python3 tests/geotiff_data.py

which runs, in a temporary folder::

    gdal_translate -q -a_srs EPSG:4326 -ot Int16 -co TILED=YES -co BLOCKXSIZE=16 \\
        -co BLOCKYSIZE=16 -co COMPRESS=LZW int16.asc tests/data/dem_int16_lzw_tiled.tif
    gdaltransform -s_srs EPSG:4326 -t_srs EPSG:32616          # the two corners
    gdal_translate -q -a_srs EPSG:32616 -a_ullr ULX ULY LRX LRY -ot Float32 \\
        -co COMPRESS=DEFLATE -co PREDICTOR=3 float32.asc tests/data/dem_float32_deflate_pred3.tif
"""

import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

DATA = Path(__file__).resolve().parent / 'data'
INT16_FILE = DATA / 'dem_int16_lzw_tiled.tif'
FLOAT32_FILE = DATA / 'dem_float32_deflate_pred3.tif'

ROWS, COLS = slice(150, 190), slice(200, 256)
#: Voids: a 2 x 3 block and two single samples (one on the border), as (rows, cols).
VOIDS = (np.s_[10:12, 20:23], np.s_[30, 5], np.s_[0, 55])
INT16_NODATA = -32768
FLOAT32_NODATA = float(np.finfo(np.float32).min)  # -3.4028234663852886e+38
#: The DEM's grid (terrain.DEM_FILE): 1/1200 degree per pixel; its north-west corner.
DEGREES_PER_PIXEL = 1 / 1200
WEST, NORTH = -84.41375, 36.73291666666667
UTM = 'EPSG:32616'


def voids():
    """True at the voided samples of the 40 x 56 crop."""
    mask = np.zeros((ROWS.stop - ROWS.start, COLS.stop - COLS.start), bool)
    for void in VOIDS:
        mask[void] = True
    return mask


def int16_heights():
    """The int16 file's samples, rows as stored (row 0 north), -32768 at the voids."""
    from mi_heightfield.terrain import jacksboro_dem
    heights = jacksboro_dem()[ROWS, COLS].copy()
    heights[voids()] = INT16_NODATA
    return heights


def float32_heights():
    """The float32 file's samples: the int16 ones / 3, GDAL's float no-data at the voids."""
    heights = int16_heights().astype(np.float32) / np.float32(3)
    heights[voids()] = FLOAT32_NODATA
    return heights


def corners():
    """``(west, north, east, south)`` of the crop in degrees."""
    west = WEST + COLS.start * DEGREES_PER_PIXEL
    north = NORTH - ROWS.start * DEGREES_PER_PIXEL
    return (west, north, west + (COLS.stop - COLS.start) * DEGREES_PER_PIXEL,
            north - (ROWS.stop - ROWS.start) * DEGREES_PER_PIXEL)


def _write_ascii_grid(path, heights, west, south, nodata):
    rows, cols = heights.shape
    header = (f"ncols {cols}\nnrows {rows}\nxllcorner {west!r}\nyllcorner {south!r}\n"
              f"cellsize {DEGREES_PER_PIXEL!r}\nNODATA_value {nodata!r}\n")
    body = '\n'.join(' '.join(f'{value:.9g}' for value in row) for row in heights.tolist())
    path.write_text(header + body + '\n')


def run_gdal(*command, stdin=None):
    """Run one of GDAL's command-line tools (its arguments stringified): its standard output;
    a failure raises with its standard error."""
    command = [str(part) for part in command]
    print('+', ' '.join(command), file=sys.stderr)
    done = subprocess.run(command, capture_output=True, text=True, input=stdin)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({done.returncode}): {done.stderr}")
    return done.stdout


def main():
    west, north, east, south = corners()
    with tempfile.TemporaryDirectory() as folder:
        int16_source, float32_source = Path(folder, 'int16.asc'), Path(folder, 'float32.asc')
        _write_ascii_grid(int16_source, int16_heights(), west, south, INT16_NODATA)
        _write_ascii_grid(float32_source, float32_heights(), west, south, FLOAT32_NODATA)
        run_gdal('gdal_translate', '-q', '-a_srs', 'EPSG:4326', '-ot', 'Int16', '-co', 'TILED=YES',
             '-co', 'BLOCKXSIZE=16', '-co', 'BLOCKYSIZE=16', '-co', 'COMPRESS=LZW',
             str(int16_source), str(INT16_FILE))
        projected = run_gdal('gdaltransform', '-s_srs', 'EPSG:4326', '-t_srs', UTM,
                         stdin=f"{west!r} {north!r}\n{east!r} {south!r}\n")
        (ulx, uly, _), (lrx, lry, _) = (line.split() for line in projected.splitlines())
        run_gdal('gdal_translate', '-q', '-a_srs', UTM, '-a_ullr', ulx, uly, lrx, lry,
             '-ot', 'Float32', '-co', 'COMPRESS=DEFLATE', '-co', 'PREDICTOR=3',
             str(float32_source), str(FLOAT32_FILE))


if __name__ == '__main__':
    main()
