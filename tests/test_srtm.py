"""SRTM tiles (``.hgt``, ``.hgt.zip``, ``.hgt.gz``): their names, sizes, byte order, voids,
placement and mosaics, on tiles written here byte by byte as SRTM's are (GDAL's own reading
of the tiles its SRTMHGT driver writes is in ``test_gdal_agreement.py``)."""

import re
import zipfile

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield.geotiff import degree_lengths, georeference
from mi_heightfield.heightmap import HeightMapError, check_height_file, read_height_file
from mi_heightfield.scene import SceneGeometry
from mi_heightfield.srtm import tile_corner


def write_tile(path, heights):
    """An SRTM tile of ``heights`` (rows x cols): big-endian int16, no header."""
    np.asarray(heights, dtype='>i2').tofile(path)
    return path


def tile_heights(seed, rows=1201, cols=1201, top=4000):
    return np.random.default_rng(seed).integers(-100, top, (rows, cols)).astype(np.int16)


@pytest.mark.parametrize('name, corner', [
    ('N36W085.hgt', (36, -85)), ('s12e130.hgt', (-12, 130)), ('N00E000.hgt', (0, 0)),
    ('S90W180.hgt', (-90, -180)), ('N36W085.SRTMGL1.hgt.zip', (36, -85)),
])
def test_the_name_places_the_tile(name, corner):
    assert tile_corner(name) == corner


@pytest.mark.parametrize('name, message', [
    ('dem.hgt', r"dem\.hgt: an SRTM tile's name places it \(e\.g\. N36W085\.hgt.*'dem\.hgt' "
                r"does not begin so; rename it"),
    ('N36W85.hgt', r"does not begin so"),
    ('N95E000.hgt', r"latitude 95, longitude 0, where no tile lies"),
    ('N10E190.hgt', r"latitude 10, longitude 190, where no tile lies"),
])
def test_a_name_that_places_no_tile_is_refused(tmp_path, name, message):
    path = write_tile(tmp_path / name, np.zeros((1201, 1201)))
    with pytest.raises(HeightMapError, match=message):
        read_height_file(path)


def test_heights_are_big_endian_rows_north_first(tmp_path):
    heights = tile_heights(1)
    heights[0, :3] = [258, -1, 8848]
    path = write_tile(tmp_path / 'N27E086.hgt', heights)
    read = read_height_file(path).heights
    assert read.dtype == np.float32 and read.shape == (1201, 1201)
    np.testing.assert_array_equal(read, heights)
    assert list(read[0, :3]) == [258, -1, 8848]  # 0x0102 is 258, not 513


@pytest.mark.parametrize('rows, cols', [(1201, 1201), (3601, 3601), (3601, 1801)])
def test_the_size_tells_the_grid_and_the_name_its_place(tmp_path, rows, cols):
    path = write_tile(tmp_path / 'N51E010.hgt', np.zeros((rows, cols)))
    ground = georeference(path)
    assert ground.centre == pytest.approx((10.5, 51.5), rel=1e-15)
    east, north = degree_lengths(51.5)
    assert ground.size == pytest.approx((east, north), rel=1e-12)  # one degree each way
    assert ground.crs == 'EPSG:4326 (degrees, here in metres)' and ground.units == 'metre'
    assert ground.flip_normals  # the northern row first: a mirror, as for a north-up GeoTIFF


@pytest.mark.parametrize('nbytes', [0, 1000, 2 * 1201 * 1201 - 2, 2 * 1201 * 1201 + 1])
def test_a_file_of_another_size_is_refused_before_it_is_read(tmp_path, nbytes):
    path = tmp_path / 'N36W085.hgt'
    path.write_bytes(bytes(nbytes))
    message = (rf"N36W085\.hgt: {nbytes:,} bytes, where an SRTM tile of 2-byte samples is "
               r"1201 x 1201 \(2,884,802 bytes\), 3601 x 3601 .*1801 x 3601 .*fetch it again")
    with pytest.raises(HeightMapError, match=message):
        check_height_file(path)
    with pytest.raises(HeightMapError, match=message):
        read_height_file(path)


def test_voids_are_missing_samples(tmp_path):
    heights = tile_heights(2)
    heights[100, 200] = -32768
    path = write_tile(tmp_path / 'N36W085.hgt', heights)
    with pytest.raises(HeightMapError, match=r"N36W085\.hgt \(SRTM void value -32768\.0\): 1 "
                                             r"invalid samples.*\(100, 200\); pass nodata_fill"):
        read_height_file(path)
    filled = read_height_file(path, nodata_fill='min')
    assert filled.heights[100, 200] == np.delete(heights.ravel(), 100 * 1201 + 200).min()
    assert filled.nodata == -32768
    kept = read_height_file(path, nodata_fill='keep').heights
    assert kept[100, 200] == -32768


def test_a_zipped_tile_is_read_as_its_member(tmp_path):
    heights = tile_heights(3)
    write_tile(tmp_path / 'n36w085.hgt', heights)
    path = tmp_path / 'N36W085.SRTMGL1.hgt.zip'
    with zipfile.ZipFile(path, 'w', zipfile.ZIP_DEFLATED) as archive:
        archive.writestr('readme.txt', 'SRTMGL1')
        archive.write(tmp_path / 'n36w085.hgt', 'n36w085.hgt')  # the member in either case
    np.testing.assert_array_equal(read_height_file(path).heights, heights)
    assert georeference(path).centre == georeference(tmp_path / 'n36w085.hgt').centre
    check_height_file(path)


def zip_holding(path, member):
    """A zip file ``path`` that holds a 3-arc-second tile of zeros as ``member``."""
    with zipfile.ZipFile(path, 'w') as archive:
        archive.writestr(member, bytes(2 * 1201 * 1201))
    return path


def test_a_zip_without_the_tiles_member_is_refused(tmp_path):
    path = zip_holding(tmp_path / 'N36W085.hgt.zip', 'N37W085.hgt')
    with pytest.raises(HeightMapError, match=r"N36W085\.hgt\.zip: a zipped SRTM tile holds "
                                             r"N36W085\.hgt, and this one holds N37W085\.hgt; "
                                             r"unzip it"):
        read_height_file(path)


def test_tiles_of_a_pattern_merge_into_one_field_and_meet_vertical_rays_at_their_samples(
        tmp_path):
    """2 x 2 tiles that repeat each other's border samples, as SRTM's do: one field of
    2401 x 2401 samples, and a vertical ray over a sample meets it at its height, seams and
    corners included (heights of 20 m at most: a ray's position in float32 metres, 1e5 from
    the origin, is off by 0.008 m, which steeper cells would turn into more height)."""
    whole = tile_heights(4, 2401, 2401, top=-80)
    for row, north in ((0, 37), (1200, 36)):
        for col, west in ((0, 85), (1200, 84)):
            write_tile(tmp_path / f'N{north - 1:02d}W{west:03d}.hgt',
                       whole[row:row + 1201, col:col + 1201])
    scene = mi.load_dict({'type': 'scene', 'dem': {
        'type': 'heightfield', 'filename': str(tmp_path / '*.hgt'), 'georeference': True,
        'leaf': 'triangles'}})
    field = scene.shapes()[0]
    np.testing.assert_array_equal(np.array(mi.traverse(field)['data']), whole)
    assert field.ground.centre == (-84.0, 36.0)  # the mosaic's centre: the shared corner
    rng = np.random.default_rng(5)
    rows, cols = rng.integers(0, 2401, (2, 2000))
    rows[:3], cols[:3] = 1200, (0, 1200, 2400)  # on the seams and their crossing
    east, north = degree_lengths(36.0)
    x, y = (cols - 1200) / 1200 * east, (1200 - rows) / 1200 * north
    ray = mi.Ray3f(mi.Point3f(x, y, np.full(x.size, 1e4)), mi.Vector3f(0, 0, -1))
    t = SceneGeometry(scene).ray_intersect_preliminary(ray).t.numpy()
    np.testing.assert_allclose(1e4 - t, whole[rows, cols], atol=5e-3)


def test_trace_previews_a_tile_on_its_ground(tmp_path, capsys):
    """A tile is 100 km wide, its preview's camera 150 km away: beyond the clip planes of
    Mitsuba's default camera (10 km), which had left every ray short of it (0% hit)."""
    from mi_heightfield import cli
    from mi_heightfield.terrain import jacksboro_terrain
    path = write_tile(tmp_path / 'N36W084.hgt', jacksboro_terrain(1201))
    output = tmp_path / 'preview.png'
    assert cli.main(['trace', '--input', str(path), '--width', '64', '-o', str(output)]) == 0
    out = capsys.readouterr().out
    assert float(re.search(r'([\d.]+)% hit', out).group(1)) > 40
    # where it lies, and in which units (one degree by one at 36.5 N)
    assert ('on its ground: 89591.1 x 110968 metre in EPSG:4326 (degrees, here in metres), '
            'heights in m\n') in out
    assert output.is_file()


def test_a_corrupt_zip_is_named(tmp_path):
    path = tmp_path / 'N36W085.SRTMGL1.hgt.zip'
    path.write_bytes(b'PK\x03\x04 cut short')
    for read in (check_height_file, read_height_file):
        with pytest.raises(HeightMapError, match=r"cannot read .*N36W085\.SRTMGL1\.hgt\.zip: "
                                                 r"File is not a zip file"):
            read(path)


# The eastern tile first by name, or (in lower case) the western one.
@pytest.mark.parametrize('east_name', ['S17E179.hgt', 's17e179.hgt'])
def test_tiles_across_the_antimeridian_lie_side_by_side(tmp_path, east_name):
    """Fiji's tiles 179 E and 180 W: one field 2° wide centred on 180°, not 360° of voids
    (gdalbuildvrt's reading), whichever tile comes first; and as two fields placed by one
    ``ground_origin``, side by side."""
    whole = tile_heights(8, 1201, 2401, top=-80)
    folder = tmp_path / 'tiles'
    folder.mkdir()
    write_tile(folder / east_name, whole[:, :1201])
    write_tile(folder / 'S17W180.hgt', whole[:, 1200:])
    field = mi.load_dict({'type': 'heightfield', 'filename': str(folder / '*.hgt'),
                          'georeference': True})
    np.testing.assert_array_equal(np.array(mi.traverse(field)['data']), whole)
    assert np.remainder(field.ground.centre[0], 360) == pytest.approx(180, abs=1e-9)
    east, north = degree_lengths(-16.5)
    assert field.ground.size == pytest.approx((2 * east, north), rel=1e-12)
    tiles = [mi.load_dict({'type': 'heightfield', 'filename': str(path), 'georeference': True,
                           'ground_origin': [180.0, -16.5, 0.0]})
             for path in folder.glob('*.hgt')]
    boxes = sorted((tile.bbox().min.x, tile.bbox().max.x) for tile in tiles)
    assert boxes[0][1] == pytest.approx(boxes[1][0], abs=1e-2) == pytest.approx(0.0, abs=1e-2)
    assert boxes[1][1] - boxes[0][0] == pytest.approx(2 * east, rel=1e-6)


def test_another_zip_is_refused_with_the_advice_to_unzip_it(tmp_path):
    """NASADEM's ``NASADEM_HGT_n36w085.zip`` is not named as a tile is (GDAL reads it only
    through ``/vsizip/``): the member it holds is the height map."""
    path = zip_holding(tmp_path / 'NASADEM_HGT_n36w085.zip', 'n36w085.hgt')
    with pytest.raises(HeightMapError, match=r"unsupported file extension '\.zip'; supported "
                                             r"are .*\.hgt, \.hgt\.zip, \.hgt\.gz; unzip it and "
                                             r"give the height map it holds"):
        read_height_file(path)


def test_tiles_far_apart_are_refused_before_their_rectangle_is_allocated(tmp_path):
    """Two tiles 40° apart span a rectangle of 1201 x 49201 samples (236 MB as float32),
    nearly all held by no tile: refused by counting, not after filling it with voids."""
    import tracemalloc
    for name in ('N10E000.hgt', 'N10E040.hgt'):
        write_tile(tmp_path / name, tile_heights(9))
    tracemalloc.start()
    try:
        with pytest.raises(Exception, match=r"the tiles cover 2,884,802 of the 1201 x 49201 "
                                            r"samples .*no tile holds the other 56,205,599, "
                                            r"first at \(row, col\) = \(0, 1201\)"):
            mi.load_dict({'type': 'heightfield', 'filename': str(tmp_path / '*.hgt'),
                          'georeference': True})
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 50 * 2 ** 20


def test_a_gzipped_tile_is_read_as_its_data(tmp_path):
    """The AWS Terrain Tiles' ``skadi`` set serves ``N36W085.hgt.gz`` (GDAL 3.6 reads it
    through ``/vsigzip/``): the tile's size from the gzip trailer, before decompressing."""
    import gzip
    heights = tile_heights(10, 3601, 1801)
    plain = write_tile(tmp_path / 'N61W150.hgt', heights)
    path = tmp_path / 'N61W150.hgt.gz'
    path.write_bytes(gzip.compress(plain.read_bytes()))
    np.testing.assert_array_equal(read_height_file(path).heights, heights)
    assert georeference(path).size == georeference(plain).size
    check_height_file(path)
    path.write_bytes(gzip.compress(plain.read_bytes()[:-2]))  # a sample short
    with pytest.raises(HeightMapError, match=r"12,970,800 bytes, where an SRTM tile"):
        check_height_file(path)
