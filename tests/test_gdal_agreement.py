"""The GeoTIFF reader against GDAL's own reading of the files GDAL writes.

GDAL's command-line tools (``gdal-bin``, which the README's test command installs) write the
test DEM (``geotiff_data.INT16_FILE``: int16, EPSG:4326, voids under the no-data tag) in
the ways DEMs come: the GeoTIFF profiles, cloud-optimised, BigTIFF, each compression and
predictor, PixelIsPoint, scaled and offset bands, per-dataset masks instead of a no-data
value, other sample types, a world file, GeoTIFF 1.1's keys (which leave the units to the
CRS's code: also in UTM, State Plane feet, Indian yards and grads), vertical CRSs (heights
in metres, and in US survey feet, also by a side-car), and warped into other CRSs (Web
Mercator, UTM, NAD27 UTM, State Plane in US survey feet, polar stereographic, ESRI's
Albers, a Transverse Mercator with a datum shift, NTF (Paris) in grads); SRTM tiles, by
GDAL's SRTMHGT driver. Each file is then read twice: by GDAL (``gdalinfo -json``, and ``gdal_translate`` of its band and
mask band into plain float64 and byte TIFFs) and by the package. The heights of the valid
samples, the voids, the CRS and its unit, the heights' unit, and the ground's centre and
size must be GDAL's.
Tiles cut from the DEM with ``gdal_translate -srcwin`` and read as one field (a ``filename``
pattern) must be the raster ``gdalbuildvrt`` mosaics from them; tiles that repeat their
neighbours' border, each a field of its own, must merge and meet the rays the raster meets.
"""

import json
import re
import shutil
import zipfile

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield.geotiff import degree_lengths, georeference
from mi_heightfield.heightmap import read_height_file
from mi_heightfield.loading import load_dict
from mi_heightfield.mosaic import mosaic_georeference
from mi_heightfield.scene import SceneGeometry

from geotiff_data import INT16_FILE, run_gdal as gdal
from test_geotiff import GEOGRAPHIC_POINT_KEYS, POINT_KEYS, write_geotiff

pytestmark = pytest.mark.skipif(shutil.which('gdal_translate') is None,
                                reason="needs GDAL's command-line tools: apt-get install gdal-bin")

#: ``gdal_translate`` options of each variant (a string: ``gdalwarp -t_srs`` to that CRS; a
#: tuple: that CRS and the options after it).
VARIANTS = {
    'as written': [],
    'baseline profile': ['-co', 'PROFILE=BASELINE'],
    'geotiff profile': ['-co', 'PROFILE=GeoTIFF'],
    'cog': ['-of', 'COG'],
    'bigtiff zstd': ['-co', 'BIGTIFF=YES', '-co', 'COMPRESS=ZSTD', '-co', 'PREDICTOR=2'],
    'lerc': ['-co', 'COMPRESS=LERC_DEFLATE', '-co', 'MAX_Z_ERROR=0'],
    'lzma': ['-co', 'COMPRESS=LZMA'],
    'packbits': ['-co', 'COMPRESS=PACKBITS'],
    'deflate strips': ['-co', 'COMPRESS=DEFLATE', '-co', 'PREDICTOR=2'],
    'pixel is point': ['-mo', 'AREA_OR_POINT=Point'],
    'scaled': ['-a_scale', '0.1', '-a_offset', '300'],
    'scaled baseline': ['-a_scale', '0.1', '-a_offset', '300', '-co', 'PROFILE=BASELINE'],
    'internal mask': ['-mask', '1', '-a_nodata', 'none', '--config', 'GDAL_TIFF_INTERNAL_MASK',
                      'YES'],
    'external mask': ['-mask', '1', '-a_nodata', 'none', '--config', 'GDAL_TIFF_INTERNAL_MASK',
                      'NO'],
    'uint16': ['-ot', 'UInt16', '-a_nodata', '0', '-scale', '0', '2000', '1', '60000'],
    'byte': ['-ot', 'Byte', '-a_nodata', '255', '-scale', '-32768', '1000', '0', '254'],
    'int32 world file': ['-ot', 'Int32', '-co', 'TFW=YES', '-co', 'PROFILE=BASELINE'],
    'float64': ['-ot', 'Float64'],
    'geotiff 1.1 keys': ['-co', 'GEOTIFF_VERSION=1.1'],
    'with a vertical crs': ['-a_srs', 'EPSG:4326+5773'],
    'web mercator': 'EPSG:3857',
    'utm': 'EPSG:32616',
    'utm with geotiff 1.1 keys': ('EPSG:32616', '-co', 'GEOTIFF_VERSION=1.1'),
    'nad27 utm': 'EPSG:26716',
    'state plane feet': 'EPSG:2264',
    'state plane feet with geotiff 1.1 keys': ('EPSG:2264', '-co', 'GEOTIFF_VERSION=1.1'),
    'indian yards with geotiff 1.1 keys': ('EPSG:24370', '-co', 'GEOTIFF_VERSION=1.1'),
    'heights in us survey feet': 'EPSG:32616+6360',
    'heights in us survey feet, baseline': ('EPSG:32616+6360', '-co', 'PROFILE=BASELINE'),
    'paris grads': 'EPSG:4807',
    'paris grads with geotiff 1.1 keys': ('EPSG:4807', '-co', 'GEOTIFF_VERSION=1.1'),
    'polar stereographic': 'EPSG:3413',
    'esri albers': 'ESRI:102008',
    'transverse mercator with a datum shift': '+proj=tmerc +lat_0=36 +lon_0=-84 +k=1 +x_0=0 '
                                              '+y_0=0 +ellps=airy +towgs84=446,-125,542 '
                                              '+units=m',
}


def written(folder, name, options):
    """The test DEM written by GDAL as variant ``name``: its path."""
    path = folder / (re.sub(r'\W', '_', name) + '.tif')
    if isinstance(options, (str, tuple)):
        crs, *more = (options,) if isinstance(options, str) else options
        gdal('gdalwarp', '-q', '-r', 'near', '-t_srs', crs, *more, INT16_FILE, path)
    else:
        gdal('gdal_translate', '-q', *options, INT16_FILE, path)
    return path


def as_gdal_reads(path, folder):
    """``(heights, valid, info)`` as GDAL reads ``path``: its first band's values through
    their scale and offset (float64), True where neither the no-data value nor the mask
    marks a void, and ``gdalinfo -json``'s report."""
    import tifffile
    info = json.loads(gdal('gdalinfo', '-json', path))
    band = info['bands'][0]
    values, mask = folder / 'values.tif', folder / 'mask.tif'
    gdal('gdal_translate', '-q', '-b', '1', '-ot', 'Float64', path, values)
    gdal('gdal_translate', '-q', '-b', 'mask,1', path, mask)
    stored = tifffile.imread(values)
    valid = tifffile.imread(mask) > 0
    if band.get('noDataValue') is not None:
        valid &= stored != float(band['noDataValue'])
    return stored * band.get('scale', 1.0) + band.get('offset', 0.0), valid, info


def ground_of(info):
    """``(centre, size)`` of the ground as GDAL's geotransform places it: the raster's centre
    and the distance between its outer sample centres (a geographic CRS's in metres, by the
    lengths of a degree at the centre's latitude, its coordinates in the CRS's angular unit)."""
    x0, dx, _, y0, _, dy = info['geoTransform']
    cols, rows = info['size']
    centre = (x0 + dx * cols / 2, y0 + dy * rows / 2)
    size = (abs(dx) * (cols - 1), abs(dy) * (rows - 1))
    # GDAL's WKT 2; a compound CRS's horizontal part first
    wkt = info['coordinateSystem']['wkt']
    if re.match(r'(COMPOUNDCRS\["[^"]*",\s*)?GEOGCRS', wkt):
        radians = re.search(r'CS\[ellipsoidal,2\].*?ANGLEUNIT\["[^"]+",([^\]]+)\]', wkt, re.S)
        degrees = float(radians.group(1)) * 180 / np.pi  # per unit
        east, north = degree_lengths(centre[1] * degrees)
        size = (size[0] * degrees * east, size[1] * degrees * north)
    return centre, size


@pytest.mark.parametrize('name', VARIANTS)
def test_a_file_gdal_writes_is_read_as_gdal_reads_it(tmp_path, name):
    assert_read_as_gdal_reads(written(tmp_path, name, VARIANTS[name]), tmp_path)


def assert_read_as_gdal_reads(path, folder):
    """The heights of the valid samples, the voids, the ground and the CRS of the file
    ``path`` as the package reads them are GDAL's."""
    heights, valid, info = as_gdal_reads(path, folder)
    ours = read_height_file(path, nodata_fill='min').heights
    assert ours.shape == heights.shape and (~valid).sum() >= 8
    # float32 heights: the scaled bands' values x scale + offset as GDAL's, to their rounding
    np.testing.assert_array_equal(ours[valid], heights[valid].astype(np.float32))
    assert np.all(ours[~valid] == ours[valid].min())  # every void GDAL sees, and no other
    centre, size = ground_of(info)
    ground = georeference(path)
    assert ground.centre == pytest.approx(centre, rel=1e-12, abs=1e-9)
    assert ground.size == pytest.approx(size, rel=1e-12)
    wkt = info['coordinateSystem']['wkt']
    # The unit of the coordinates (a geographic CRS's degrees become metres)
    unit = re.search(r'CS\[Cartesian,2\].*?LENGTHUNIT\["([^"]+)"', wkt, re.S)
    assert ground.units == (unit.group(1) if unit else 'metre')
    # The heights' unit: the band's unit type (from a vertical CRS, a side-car, a tag)
    assert ground.height_units == info['bands'][0].get('unit')
    # The CRS by its EPSG code; a compound one's by its horizontal part's, else by its name
    code = re.search(r'ID\["EPSG",(\d+)\]\],\s*VERTCRS' if wkt.startswith('COMPOUNDCRS')
                     else r'ID\["EPSG",(\d+)\]\]$', wkt)
    assert ground.crs.startswith(f'EPSG:{code.group(1)}' if code else 'a user-defined CRS (')


@pytest.mark.parametrize('unit, metres', [('ft', 0.3048), ('m', 1.0), ('furlong', None)])
def test_a_band_unit_gdal_edit_gives_is_the_heights_unit(tmp_path, unit, metres):
    """``gdal_edit.py -units`` writes the band's unit into the GDAL_METADATA tag, which GDAL
    reads before a vertical CRS's unit: the heights' unit, and their ratio to the ground's
    metres (None for a unit of no known length)."""
    path = written(tmp_path, 'feet', VARIANTS['heights in us survey feet'])
    gdal('gdal_edit.py', '-units', unit, path)
    assert_read_as_gdal_reads(path, tmp_path)
    ground = georeference(path)
    assert ground.height_units == unit and ground.true_relief_scale == metres


#: The edges of the pixels of SRTM tile N36W085 at 3 arc-seconds: west, south, east, north.
SRTM_BOUNDS = (-85 - 1 / 2400, 36 - 1 / 2400, -84 + 1 / 2400, 37 + 1 / 2400)


@pytest.mark.parametrize('name', ['N36W085.hgt', 'N36W085.SRTMGL3.hgt.zip'])
def test_an_srtm_tile_gdal_writes_is_read_as_gdal_reads_it(tmp_path, name):
    """The test DEM laid into the 3-arc-second tile that holds it (its other samples voids)
    and written by GDAL's SRTMHGT driver; zipped as NASA serves SRTMGL3's tiles."""
    gdal('gdalwarp', '-q', '-r', 'near', '-te', *SRTM_BOUNDS, '-ts', 1201, 1201, '-dstnodata',
         -32768, INT16_FILE, tmp_path / 'tile.tif')
    gdal('gdal_translate', '-q', '-of', 'SRTMHGT', tmp_path / 'tile.tif',
         tmp_path / 'N36W085.hgt')
    if name.endswith('.zip'):
        with zipfile.ZipFile(tmp_path / name, 'w', zipfile.ZIP_DEFLATED) as archive:
            archive.write(tmp_path / 'N36W085.hgt', 'N36W085.hgt')
    assert_read_as_gdal_reads(tmp_path / name, tmp_path)


def test_srtm_tiles_read_as_one_field_are_the_mosaic_gdalbuildvrt_makes(tmp_path):
    """Two tiles side by side, written by GDAL's SRTMHGT driver from one raster: they share
    the column on their common meridian, and merge into GDAL's mosaic of them."""
    rng = np.random.default_rng(7)
    heights = rng.integers(-50, 3000, (1201, 2401)).astype(np.int16)
    write_geotiff(tmp_path / 'raster.tif', GEOGRAPHIC_POINT_KEYS, heights,
                  pixel_scale=(1 / 1200, 1 / 1200, 0.0), tiepoint=(0, 0, 0, -85.0, 37.0, 0))
    for name, column in (('N36W085.hgt', 0), ('N36W084.hgt', 1200)):
        gdal('gdal_translate', '-q', '-of', 'SRTMHGT', '-srcwin', column, 0, 1201, 1201,
             tmp_path / 'raster.tif', tmp_path / name)
    tiles = sorted(tmp_path.glob('*.hgt'))
    gdal('gdalbuildvrt', '-q', tmp_path / 'mosaic.vrt', *tiles)
    gdal('gdal_translate', '-q', tmp_path / 'mosaic.vrt', tmp_path / 'mosaic.tif')
    pattern = str(tmp_path / 'N36W08?.hgt')
    field = mi.load_dict({'type': 'heightfield', 'filename': pattern, 'georeference': True})
    np.testing.assert_array_equal(np.array(mi.traverse(field)['data']), heights)
    ours, theirs = mosaic_georeference(pattern), georeference(tmp_path / 'mosaic.tif')
    assert [*ours.centre, *ours.size] == pytest.approx([*theirs.centre, *theirs.size],
                                                        rel=1e-12)
    assert ours.crs == theirs.crs == 'EPSG:4326 (degrees, here in metres)'
    assert read_height_file(tmp_path / 'mosaic.tif').heights.tobytes() == heights.astype(
        np.float32).tobytes()


def test_tiles_read_as_one_field_are_the_mosaic_gdalbuildvrt_makes(tmp_path):
    """2 x 3 tiles that do not share their borders (as DEM tiles of N x N pixels come), the
    last column and row narrower, against ``gdalbuildvrt`` and ``gdal_translate``: the same
    samples, and the same ground."""
    cols, rows = json.loads(gdal('gdalinfo', '-json', INT16_FILE))['size']
    edges_x, edges_y = (0, 20, 40, cols), (0, 24, rows)
    for i, (x0, x1) in enumerate(zip(edges_x, edges_x[1:])):
        for j, (y0, y1) in enumerate(zip(edges_y, edges_y[1:])):
            gdal('gdal_translate', '-q', '-srcwin', x0, y0, x1 - x0, y1 - y0, INT16_FILE,
                 tmp_path / f'tile_{j}_{i}.tif')
    tiles = sorted(tmp_path.glob('tile_*.tif'))
    gdal('gdalbuildvrt', '-q', tmp_path / 'mosaic.vrt', *tiles)
    gdal('gdal_translate', '-q', tmp_path / 'mosaic.vrt', tmp_path / 'mosaic.tif')
    pattern = str(tmp_path / 'tile_*.tif')
    fields = [mi.load_dict({'type': 'heightfield', 'filename': name, 'georeference': True,
                            'nodata_fill': 'min'})
              for name in (pattern, str(tmp_path / 'mosaic.tif'))]
    mosaic, whole = (np.array(mi.traverse(field)['data']) for field in fields)
    np.testing.assert_array_equal(mosaic, whole)
    ours, theirs = mosaic_georeference(pattern), georeference(tmp_path / 'mosaic.tif')
    assert (ours.centre, ours.size, ours.crs) == (theirs.centre, theirs.size, theirs.crs)
    np.testing.assert_array_equal(ours.matrix, theirs.matrix)


# A projected raster of 90 m pixels, and a geographic one of 3 arc-seconds.
@pytest.mark.parametrize('keys, pixel, corner', [
    (POINT_KEYS, 90.0, (500000.0, 4000000.0)),
    (GEOGRAPHIC_POINT_KEYS, 1 / 1200, (-84.4, 36.7))])
def test_tiles_cut_with_a_shared_border_merge_and_meet_the_rays_the_raster_meets(
        tmp_path, keys, pixel, corner):
    """A raster cut into tiles of 16 x 16 pixels that repeat their neighbour's first row and
    column (as ``gdal_retile.py -ps 16 16 -overlap 1`` cuts it; here ``gdal_translate
    -srcwin``, so that GDAL georeferences each tile), the last column 3 pixels wide and the
    last row 12 high, each a field of its own placed by one ``ground_origin``: the tiles
    merge into one field, and vertical rays meet them where they meet the raster."""
    heights = np.random.default_rng(5).uniform(300, 800, (42, 48)).astype(np.float32)
    raster = tmp_path / 'raster.tif'
    write_geotiff(raster, keys, heights, pixel_scale=(pixel, pixel, 0.0),
                  tiepoint=(0.0, 0.0, 0.0, *corner, 0.0))
    tiles = []
    for y in range(0, 41, 15):
        for x in range(0, 47, 15):
            tiles.append(tmp_path / f'tile_{y}_{x}.tif')
            gdal('gdal_translate', '-q', '-srcwin', x, y, min(16, 48 - x), min(16, 42 - y),
                 raster, tiles[-1])
    origin = [*georeference(raster).centre, 0.0]
    tiled = load_dict({'type': 'scene', **{path.stem: {
        'type': 'heightfield', 'filename': str(path), 'georeference': True,
        'ground_origin': origin} for path in tiles}})
    whole = load_dict({'type': 'scene', 'raster': {'type': 'heightfield',
                                                   'filename': str(raster),
                                                   'georeference': True}})
    table, = SceneGeometry(tiled).tables
    assert table.merged is not None and len(table.fields) == 12
    box = whole.shapes()[0].bbox()
    rng = np.random.default_rng(6)
    x, y = (rng.uniform(lo, hi, 4000) for lo, hi in ((box.min.x, box.max.x),
                                                      (box.min.y, box.max.y)))
    ray = mi.Ray3f(mi.Point3f(x, y, np.full(x.size, 5000.0)), mi.Vector3f(0, 0, -1))
    t_tiles, t_whole = (SceneGeometry(scene).ray_intersect_preliminary(ray).t.numpy()
                        for scene in (tiled, whole))
    assert np.isfinite(t_whole).all()
    np.testing.assert_array_equal(t_tiles, t_whole)
