"""GeoTIFF height maps: real files written by GDAL, their no-data tags, georeferencing, the
error when the optional reader is missing, and files written by tifffile that are refused
(stacks of images) or cannot be read (missing, directories, not TIFFs).

The two files in ``tests/data`` were made with GDAL 3.6 by ``python3 tests/geotiff_data.py``
(the GDAL commands and what the files hold are in that script's docstring): a tiled LZW
int16 crop of the Jacksboro DEM with a no-data tag (EPSG:4326) and the same crop / 3 as
float32, deflate with the floating-point predictor (UTM zone 16N). Reading them needs no
GDAL.
"""

import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield import cli
from mi_heightfield.files import file_problem
from mi_heightfield.geotiff import GeoReferenceError, degree_lengths, georeference
from mi_heightfield.heightmap import (HeightMapError, as_height_grid, load_height_file,
                                      read_height_file)

from conftest import logged_warnings
from geotiff_data import (DEGREES_PER_PIXEL, FLOAT32_FILE, FLOAT32_NODATA, INT16_FILE,
                          INT16_NODATA, corners, float32_heights, int16_heights, voids)

FILES = [(INT16_FILE, int16_heights, INT16_NODATA), (FLOAT32_FILE, float32_heights,
                                                       FLOAT32_NODATA)]
VOID_COUNT = 8
#: From gdalinfo of the float32 file: its pixel size in metres and its centre.
UTM_PIXEL = (76.476537561035784, 89.451970963005436)
UTM_CENTRE = ((746223.224 + 750505.910) / 2, (4054907.743 + 4051329.664) / 2)


@pytest.mark.parametrize('path, heights, nodata', FILES)
def test_the_no_data_tag_needs_a_fill_policy(path, heights, nodata):
    with pytest.raises(HeightMapError, match=rf"{re.escape(path.name)} \(GDAL no-data tag "
                       rf"{re.escape(repr(float(nodata)))}\): "
                       rf"{VOID_COUNT} invalid samples .*first at \(row, col\) = \(0, 55\); "
                       r"pass nodata_fill='min' or 'nearest'"):
        load_height_file(path)


@pytest.mark.parametrize('path, heights, nodata', FILES)
def test_samples_rows_as_stored_voids_filled(path, heights, nodata):
    expected = heights()
    grid = load_height_file(path, nodata_fill='nearest')
    np.testing.assert_array_equal(grid[~voids()], expected[~voids()])
    np.testing.assert_array_equal(grid, as_height_grid(expected, nodata=nodata,
                                                       nodata_fill='nearest'))


def test_keep_ignores_the_tag():
    kept = load_height_file(INT16_FILE, nodata_fill='keep')
    np.testing.assert_array_equal(kept, int16_heights())
    assert (kept[voids()] == INT16_NODATA).all()


def test_an_explicit_nodata_overrides_the_tag_not_the_sentinel_check():
    """As GDAL's -srcnodata: the file's tag is not used, and its -32768 voids are refused,
    not taken as pits 32 km deep."""
    with pytest.raises(HeightMapError, match=re.escape(
            f"{INT16_FILE} (nodata=-9999.0, not its GDAL no-data tag -32768): 8 samples "
            f"equal -32768, the conventional int16 no-data value; only samples equal to "
            f"nodata=-9999.0 are declared missing: pass nodata=-32768 instead")):
        load_height_file(INT16_FILE, nodata=-9999.0, nodata_fill='nearest')
    np.testing.assert_array_equal(load_height_file(INT16_FILE, nodata=-32768.0,
                                                   nodata_fill='nearest'),
                                  load_height_file(INT16_FILE, nodata_fill='nearest'))


def scene_xml(folder, path, parameters):
    xml = folder / 'scene.xml'
    xml.write_text(f'<scene version="3.0.0"><shape type="heightfield" id="dem">'
                   f'<string name="filename" value="{path}"/>{parameters}</shape></scene>')
    return xml


@pytest.mark.parametrize('path, heights, nodata', FILES)
def test_through_load_dict_and_xml(tmp_path, path, heights, nodata):
    expected = load_height_file(path, nodata_fill='min')
    field = mi.load_dict({'type': 'heightfield', 'filename': str(path), 'nodata_fill': 'min'})
    np.testing.assert_array_equal(mi.traverse(field)['data'].numpy(), expected)
    scene = mi.load_file(str(scene_xml(tmp_path, path,
                                       '<string name="nodata_fill" value="min"/>')))
    np.testing.assert_array_equal(mi.traverse(scene)['dem.data'].numpy(), expected)
    with pytest.raises(Exception, match=r"invalid samples .*nodata_fill='min' or 'nearest'"):
        mi.load_file(str(scene_xml(tmp_path, path, '')))


def test_geographic_raster_in_metres():
    ground = georeference(INT16_FILE)
    west, north, east, south = corners()
    latitude = (north + south) / 2
    east_m, north_m = degree_lengths(latitude)
    assert ground.centre == pytest.approx(((west + east) / 2, latitude), abs=1e-12)
    assert ground.size == pytest.approx((55 * DEGREES_PER_PIXEL * east_m,
                                         39 * DEGREES_PER_PIXEL * north_m), rel=1e-12)
    assert ground.units == 'metre' and ground.crs.startswith('EPSG:4326')
    assert ground.flip_normals  # north-up: row 0 at +y is a mirror


def test_projected_raster_in_its_units():
    ground = georeference(FLOAT32_FILE)
    assert ground.size == pytest.approx((55 * UTM_PIXEL[0], 39 * UTM_PIXEL[1]), rel=1e-12)
    assert ground.centre == pytest.approx(UTM_CENTRE, abs=1e-3)
    assert ground.units == 'metre' and ground.crs == 'EPSG:32616'
    np.testing.assert_allclose(np.array(ground.to_world.matrix), np.diag(
        [ground.size[0] / 2, -ground.size[1] / 2, 1, 1]), rtol=1e-7)


@pytest.mark.parametrize('path, heights, nodata', FILES)
def test_georeferenced_field_north_up_normals_up(path, heights, nodata):
    """Vertical rays at samples of a georeferenced field (2x exaggerated, in kilometres)
    meet their heights where the map puts them: row 0 north, column 0 west, normals up."""
    ground, exaggeration = georeference(path), 2.0
    field = mi.load_dict({'type': 'heightfield', 'filename': str(path), 'nodata_fill': 'min',
                          'georeference': True, 'scale': exaggeration,
                          'to_world': mi.ScalarTransform4f().scale(1e-3)})
    grid = load_height_file(path, nodata_fill='min')
    rows, cols = grid.shape
    r, c = np.meshgrid([0, 7, 20, rows - 1], [0, 9, 30, cols - 1], indexing='ij')
    x = (-ground.size[0] / 2 + c * ground.size[0] / (cols - 1)) * 1e-3
    y = (ground.size[1] / 2 - r * ground.size[1] / (rows - 1)) * 1e-3
    count = x.size
    ray = mi.Ray3f(mi.Point3f(x.ravel(), y.ravel(), np.full(count, 10.0)),
                   mi.Vector3f(np.zeros(count), np.zeros(count), -np.ones(count)))
    si = field.compute_surface_interaction(ray, field.ray_intersect_preliminary(ray))
    np.testing.assert_allclose(10.0 - si.t.numpy(), exaggeration * 1e-3 * grid[r, c].ravel(),
                               rtol=1e-5)
    assert (si.n.z.numpy() > 0).all() and (si.sh_frame.n.z.numpy() > 0).all()


def test_georeference_needs_a_geotiff(tmp_path):
    import tifffile
    with pytest.raises(Exception, match="'georeference' places a GeoTIFF"):
        mi.load_dict({'type': 'heightfield', 'data': mi.TensorXf(np.zeros((2, 2), np.float32)),
                      'georeference': True})
    plain = tmp_path / 'plain.tif'
    tifffile.imwrite(plain, np.arange(12, dtype=np.float32).reshape(3, 4))
    with pytest.raises(Exception, match=r'plain\.tif has no georeferencing \(no ModelPixelScale '
                                        r'.* no GeoTransform in a side-car plain\.tif\.aux\.xml, '
                                        r'no world file such as plain\.tfw\); place it with '
                                        r'to_world'):
        mi.load_dict({'type': 'heightfield', 'filename': str(plain), 'georeference': True})
    with pytest.raises(GeoReferenceError, match='has no georeferencing'):
        georeference(plain)
    np.testing.assert_array_equal(load_height_file(plain), np.arange(12).reshape(3, 4))


def test_bands_are_channels(tmp_path):
    import tifffile
    bands = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    tifffile.imwrite(tmp_path / 'rgb.tif', bands)
    with pytest.raises(HeightMapError, match=r"has 3 channels \(1, 2, 3\); pass channel="):
        load_height_file(tmp_path / 'rgb.tif')
    np.testing.assert_array_equal(load_height_file(tmp_path / 'rgb.tif', channel='2'),
                                  bands[..., 1])


@pytest.mark.parametrize('missing', ['tifffile', 'imagecodecs'])
def test_missing_reader_names_the_extra(monkeypatch, missing):
    monkeypatch.setitem(sys.modules, missing, None)  # import raises ImportError
    message = (rf"{INT16_FILE.name}: reading GeoTIFF needs the optional packages tifffile "
               rf"and imagecodecs .*install them with pip install 'mi-heightfield\[geotiff\]'")
    with pytest.raises(HeightMapError, match=message):
        load_height_file(INT16_FILE)
    with pytest.raises(Exception, match=message):
        mi.load_dict({'type': 'heightfield', 'filename': str(INT16_FILE)})
    with pytest.raises(ImportError, match=r"pip install 'mi-heightfield\[geotiff\]'"):
        georeference(INT16_FILE)


def test_trace_command_previews_a_geotiff(tmp_path, capsys):
    output = tmp_path / 'dem.png'
    arguments = ['trace', '--input', str(INT16_FILE), '--width', '64', '-o', str(output)]
    assert cli.main(arguments) == 1
    assert capsys.readouterr().err.startswith(
        f"mi-heightfield: {INT16_FILE} (GDAL no-data tag -32768.0): 8 invalid")
    assert cli.main([*arguments, '--nodata-fill', 'nearest']) == 0 and output.exists()
    assert "HeightField[40x56 samples, scale=3.0" in capsys.readouterr().out


def write_geotiff(path, geokeys, pixels=None, **tags):
    """A GeoTIFF of ``pixels`` (bands x rows x columns are stored planar; default: 5 x 7
    float32) with these GeoKeys ({key: value}: an int is a short, a float a double, a str
    ASCII) and model tags (pixel_scale, tiepoint, transformation: tuples of doubles),
    written by tifffile."""
    import tifffile
    directory, doubles, ascii = [1, 1, 0, len(geokeys)], [], ''
    for key, value in sorted(geokeys.items()):
        if isinstance(value, str):  # GeoAsciiParamsTag: '|'-terminated strings
            directory += [key, 34737, len(value) + 1, len(ascii)]
            ascii += value + '|'
        elif isinstance(value, float):  # GeoDoubleParamsTag
            directory += [key, 34736, 1, len(doubles)]
            doubles.append(value)
        else:
            directory += [key, 0, 1, value]
    codes = {'pixel_scale': 33550, 'tiepoint': 33922, 'transformation': 34264}
    extratags = [(34735, 'H', len(directory), directory, True)]
    if doubles:
        extratags.append((34736, 'd', len(doubles), doubles, True))
    if ascii:
        extratags.append((34737, 's', 0, ascii, True))
    extratags += [(codes[name], 'd', len(value), value, True) for name, value in tags.items()]
    if pixels is None:
        pixels = np.arange(35, dtype=np.float32).reshape(5, 7)
    tifffile.imwrite(path, pixels, extratags=extratags, photometric='minisblack',
                     planarconfig='separate')


# GTModelTypeGeoKey projected, GTRasterTypeGeoKey point, UTM 16N, metres.
POINT_KEYS = {1024: 1, 1025: 2, 3072: 32616, 3076: 9001}


def test_pixel_is_point_and_model_transformation(tmp_path):
    """PixelIsPoint: the tie point is a sample, not a pixel's corner; a ModelTransformation
    without rotation says the same as pixel scale and tie point; with one, it is refused."""
    write_geotiff(tmp_path / 'point.tif', POINT_KEYS, pixel_scale=(10.0, 20.0, 0.0),
                  tiepoint=(0.0, 0.0, 0.0, 1000.0, 5000.0, 0.0))
    ground = georeference(tmp_path / 'point.tif')
    assert ground.centre == (1000.0 + 3 * 10.0, 5000.0 - 2 * 20.0)
    assert ground.size == (60.0, 80.0) and ground.units == 'metre' and ground.flip_normals
    write_geotiff(tmp_path / 'matrix.tif', POINT_KEYS, transformation=(
        10.0, 0, 0, 1000.0, 0, -20.0, 0, 5000.0, 0, 0, 0, 0, 0, 0, 0, 1))
    same = georeference(tmp_path / 'matrix.tif')
    assert (same.centre, same.size, same.flip_normals) == (ground.centre, ground.size, True)
    np.testing.assert_array_equal(same.matrix, ground.matrix)
    write_geotiff(tmp_path / 'rotated.tif', POINT_KEYS, transformation=(
        10.0, 1.0, 0, 1000.0, 1.0, -20.0, 0, 5000.0, 0, 0, 0, 0, 0, 0, 0, 1))
    with pytest.raises(GeoReferenceError, match=r'rotated\.tif: the raster is rotated or '
                                                r'sheared'):
        georeference(tmp_path / 'rotated.tif')


@pytest.mark.parametrize('geokeys, crs, units', [
    ({3072: 32616, 3076: 9001}, 'EPSG:32616', 'metre'),
    ({3072: 32616}, 'EPSG:32616', 'metre'),  # no unit key (GeoTIFF 1.1): the code's own
    ({3072: 2264}, 'EPSG:2264', 'US survey foot'),  # a State Plane: its code's unit
    ({3072: 27700}, 'EPSG:27700', 'metre'),
    ({3072: 24370}, 'EPSG:24370', 'Indian yard'),  # Kalianpur 1880 / India zone 0
    ({3072: 29371}, 'EPSG:29371', 'German legal metre'),  # a South West African grid
    ({3072: 2314}, 'EPSG:2314', "Clarke's foot"),  # Trinidad Grid (ftCla)
    ({3072: 32616, 3076: 9094}, 'EPSG:32616', 'Gold Coast foot'),  # EPSG's name of the key's
    ({3072: 32616, 3076: 9999}, 'EPSG:32616', 'EPSG unit 9999'),  # no unit of EPSG's
    ({3072: 30000}, 'EPSG:30000', "the CRS's units"),  # a code that is no projected CRS
    ({3072: 32616, 3076: 9002}, 'EPSG:32616', 'foot'),
    ({3072: 32767, 3073: 'Local grid', 3076: 32767, 3077: 0.25},
     'a user-defined CRS (Local grid)', 'a user-defined unit of 0.25 m'),
    ({1026: 'Survey grid', 3076: 9001}, 'a user-defined CRS (Survey grid)', 'metre'),
    ({3072: 32767}, 'a user-defined CRS', "the CRS's units"),
])
def test_the_crs_and_its_units_are_named_as_the_file_gives_them(tmp_path, geokeys, crs, units):
    # GTModelTypeGeoKey projected, GTRasterTypeGeoKey point; the keys that name the CRS.
    write_geotiff(tmp_path / 'crs.tif', {1024: 1, 1025: 2, **geokeys},
                  pixel_scale=(10.0, 20.0, 0.0), tiepoint=(0.0, 0.0, 0.0, 1000.0, 5000.0, 0.0))
    ground = georeference(tmp_path / 'crs.tif')
    assert (ground.crs, ground.units, ground.size) == (crs, units, (60.0, 80.0))


def test_a_user_defined_geographic_crs_is_named_by_its_citation(tmp_path):
    write_geotiff(tmp_path / 'geographic.tif', {1024: 2, 1025: 1, 2048: 32767,
                                                2049: 'Custom datum'},
                  pixel_scale=(0.01, 0.01, 0.0), tiepoint=(0.0, 0.0, 0.0, 10.0, 45.0, 0.0))
    ground = georeference(tmp_path / 'geographic.tif')
    assert ground.crs == 'a user-defined CRS (Custom datum) (degrees, here in metres)'
    assert ground.units == 'metre'


def test_georeferenced_bands_stored_planar(tmp_path):
    """A 3-band raster stored band after band (bands x rows x columns) is georeferenced by
    its rows and columns, and its bands are channels."""
    bands = np.arange(3 * 5 * 7, dtype=np.float32).reshape(3, 5, 7)
    write_geotiff(tmp_path / 'planar.tif', POINT_KEYS, pixels=bands,
                  pixel_scale=(10.0, 20.0, 0.0), tiepoint=(0.0, 0.0, 0.0, 1000.0, 5000.0, 0.0))
    assert georeference(tmp_path / 'planar.tif').size == (60.0, 80.0)
    np.testing.assert_array_equal(load_height_file(tmp_path / 'planar.tif', channel='3'),
                                  bands[2])


STACK = np.stack([np.full((9, 11), height, np.float32) for height in (1, 2, 3)])


def write_imagej_stack(path):
    import tifffile
    tifffile.imwrite(path, STACK, imagej=True)


def write_appended_pages(path):
    import tifffile
    for index, page in enumerate(STACK):
        tifffile.imwrite(path, page, append=index > 0)


def write_volume(path):
    """A 3-D image in one page (tiles of 3 x 16 x 16 samples)."""
    import tifffile
    tifffile.imwrite(path, np.zeros((3, 16, 32), np.float32), tile=(3, 16, 16),
                     photometric='minisblack')


@pytest.mark.parametrize('write, found, select', [
    (write_imagej_stack, r'3 images \(TIFF pages\)', ', key=<its index>'),
    (write_appended_pages, r'3 images \(TIFF pages\)', ', key=<its index>'),
    (write_volume, 'a 3-D image of 3 slices', r'\)\[<its index>\]')],
    ids=['imagej', 'pages', 'volume'])
def test_several_images_are_refused(tmp_path, write, found, select):
    """A stack is not read as the field of its first image."""
    path = tmp_path / 'stack.tif'
    write(path)
    message = (rf"{re.escape(str(path))} holds {found}; a height map is a single 2-D image "
               rf".*write the one holding the heights to a file of its own, e\.g\. "
               rf".*tifffile\.imread\('{re.escape(str(path))}'{select}")
    with pytest.raises(HeightMapError, match=message):
        load_height_file(path)
    with pytest.raises(HeightMapError, match=message):
        georeference(path)


def test_a_refused_stack_is_not_called_corrupt(tmp_path):
    write_appended_pages(tmp_path / 'stack.tif')
    with pytest.raises(HeightMapError) as error:
        load_height_file(tmp_path / 'stack.tif')
    assert str(error.value).startswith(f"{tmp_path / 'stack.tif'} holds 3 images")
    assert 'corrupt' not in str(error.value)


def test_overviews_and_masks_are_not_images(tmp_path):
    """A COG's reduced-resolution copies and a transparency mask follow its image."""
    import tifffile
    path = tmp_path / 'cog.tif'
    tifffile.imwrite(path, STACK[1])
    tifffile.imwrite(path, STACK[2, ::2, ::2], append=True, subfiletype=1)  # reduced image
    tifffile.imwrite(path, np.ones((9, 11), bool), append=True, subfiletype=4,
                     photometric='mask')
    np.testing.assert_array_equal(load_height_file(path), STACK[1])


def write_text(path):
    path.write_text('hello\n')


def write_truncated(path):
    path.write_bytes(INT16_FILE.read_bytes()[:8])


@pytest.mark.parametrize('write', [None, write_text, write_truncated],
                         ids=['missing', 'text', 'truncated'])
def test_unreadable_georeference_names_the_file(tmp_path, write):
    """georeference reports a missing file, or one that is not a TIFF, as loading it as a
    height map does."""
    path = tmp_path / 'x.tif'
    if write:
        write(path)
    with pytest.raises(HeightMapError) as loading:
        load_height_file(path)
    with pytest.raises(HeightMapError) as error:
        georeference(path)
    assert str(error.value) == str(loading.value)
    assert str(path) in str(error.value) and not isinstance(error.value, GeoReferenceError)


def test_trace_names_an_input_that_is_not_a_tiff(tmp_path, capsys):
    text = tmp_path / 'text.tif'
    write_text(text)
    assert cli.main(['trace', '--input', str(text), '-o', str(tmp_path / 'out.png')]) == 1
    assert re.fullmatch(rf"mi-heightfield: cannot read {re.escape(str(text))}"
                        rf": not a TIFF file.*; the file may be corrupt or not a valid \.tif "
                        rf"file", capsys.readouterr().err.splitlines()[-1])


def test_trace_reports_an_unreadable_input_once(tmp_path, capsys):
    text = tmp_path / 'text.tif'
    write_text(text)
    assert cli.main(['trace', '--input', str(text), '-o', str(tmp_path / 'out.png')]) == 1
    assert len(capsys.readouterr().err.splitlines()) == 1


def test_a_directory_or_a_pipe_is_not_a_file(tmp_path):
    """Named as what it is; a pipe is not opened (reading it would wait for a writer)."""
    folder, pipe = tmp_path / 'dir.tif', tmp_path / 'pipe.tif'
    folder.mkdir()
    os.mkfifo(pipe)
    for path, what in [(folder, 'a directory, not a file'),
                       (pipe, r'not a regular file \(a pipe, socket or device\)')]:
        with pytest.raises(HeightMapError, match=rf"{re.escape(str(path))} is {what}; check "
                                                 rf"the path"):
            georeference(path)
    assert file_problem(tmp_path / 'missing.tif').endswith('does not exist; check the path')
    assert file_problem(INT16_FILE) is None


def test_a_directory_is_not_a_height_map(tmp_path):
    folder = tmp_path / 'dir.exr'
    folder.mkdir()
    message = re.escape(f"{folder} is a directory, not a file; check the path")
    with pytest.raises(HeightMapError, match=message):
        load_height_file(folder)
    with pytest.raises(Exception, match=message):
        mi.load_dict({'type': 'heightfield', 'filename': str(folder)})


@pytest.mark.parametrize('latitude, east, north', [
    (0, 111319.49, 110574.28), (45, 78846.84, 111131.78), (60, 55800.00, 111412.29),
    (75, 28902.01, 111618.38)])
def test_degree_lengths_are_the_ellipsoids(latitude, east, north):
    """WGS 84's lengths of a degree (the usual tables; a sphere's are up to 0.9% off)."""
    assert degree_lengths(latitude) == pytest.approx((east, north), abs=0.01)


def test_a_raster_of_one_row_is_placed_on_no_ground(tmp_path):
    """georeference refuses what a field cannot be, as loading does (it placed a 1 x 500
    raster as a ground 0 m high)."""
    import tifffile
    path = tmp_path / 'row.tif'
    tifffile.imwrite(path, np.zeros((1, 500), np.float32))
    with pytest.raises(HeightMapError, match=r'row.tif: got 1 x 500 samples; at least 2x2'):
        georeference(path)


def _masked_heights():
    """An int16 grid of 20 x 30 heights from 300 up and the mask of its valid samples, 8 of
    them invalid from (row, col) = (3, 10) on."""
    heights = (np.arange(20 * 30).reshape(20, 30) % 97 + 300).astype(np.int16)
    valid = np.ones(heights.shape, bool)
    valid[3:5, 10:14] = False
    return heights, valid


def _masked_samples_missing(path, heights, valid):
    """The heights of the file ``path`` (of :func:`_masked_heights`) with its masked samples
    filled from their nearest neighbours, once loading it unfilled was refused, naming
    them."""
    with pytest.raises(HeightMapError, match=r"masked.tif: 8 invalid samples \(masked out by "
                                             r"the file's mask\), first at \(row, col\) = "
                                             r"\(3, 10\)"):
        load_height_file(path)
    filled = load_height_file(path, nodata_fill='nearest')
    np.testing.assert_array_equal(filled[valid], heights[valid].astype(np.float32))
    return filled


def test_samples_outside_an_internal_mask_are_missing(tmp_path):
    """GDAL's per-dataset mask (a 1-bit page after the image) marks samples invalid: they
    are missing like no-data (they were read as heights, 0 here), named as masked (they were
    called NaN/Inf), whatever they hold (an int16 sentinel under the mask is no sentinel)."""
    import tifffile
    path = tmp_path / 'masked.tif'
    heights, valid = _masked_heights()
    stored = np.where(valid, heights, 0).astype(np.int16)
    stored[4, 13] = -32768
    tifffile.imwrite(path, stored)
    tifffile.imwrite(path, valid, append=True, subfiletype=4)
    filled = _masked_samples_missing(path, heights, valid)
    assert set(np.unique(filled[~valid])) <= set(heights[valid].astype(np.float32))
    np.testing.assert_array_equal(load_height_file(path, nodata_fill='keep'), stored)


def test_samples_outside_a_side_car_mask_are_missing(tmp_path):
    """GDAL writes a mask that is not internal to ``<file>.msk`` and reads it as the file's
    mask; its 8 masked samples had been read as heights (0 here). One mask per band of a
    3-band file is refused, naming the command that writes one band with its mask."""
    import tifffile
    path = tmp_path / 'masked.tif'
    heights, valid = _masked_heights()
    tifffile.imwrite(path, np.where(valid, heights, 0).astype(np.int16))
    tifffile.imwrite(f'{path}.msk', valid.astype(np.uint8) * 255)
    filled = _masked_samples_missing(path, heights, valid)
    assert filled.min() >= 300
    assert load_height_file(path, nodata_fill='keep').min() == 0
    tifffile.imwrite(path, np.stack([heights] * 3), planarconfig='separate',
                     photometric='minisblack')
    tifffile.imwrite(f'{path}.msk', np.stack([valid] * 3).astype(np.uint8) * 255,
                     planarconfig='separate', photometric='minisblack')
    with pytest.raises(HeightMapError, match=re.escape(
            f"{path}: its side-car mask file {path}.msk holds (3, 20, 30) samples, not one "
            f"mask of 20 x 30 (per-band masks, which this reader does not read); write the "
            f"band with its mask inside the file: gdal_translate --config "
            f"GDAL_TIFF_INTERNAL_MASK YES -b <band> -mask mask,<band> {path} masked.tif")):
        load_height_file(path, channel='1')
    Path(f'{path}.msk').write_text('hello\n')
    with pytest.raises(HeightMapError, match=rf"cannot read {re.escape(str(path))}\.msk: "):
        load_height_file(path, channel='1')


def test_a_raster_too_large_is_refused_before_it_is_decoded(tmp_path, monkeypatch):
    """A 1 kB file whose header declares 50000 x 50000 samples (decoding them took 38 s and
    10 GB before the refusal)."""
    import tifffile
    path = tmp_path / 'huge.tif'
    tifffile.imwrite(path, np.zeros((16, 16), np.float32), tile=(16, 16))
    with tifffile.TiffFile(path, mode='r+b') as tif:
        tif.pages[0].tags['ImageWidth'].overwrite(50000)
        tif.pages[0].tags['ImageLength'].overwrite(50000)

    def decode(*args, **kwargs):
        raise AssertionError("the samples were decoded")
    monkeypatch.setattr(tifffile.TiffPage, 'asarray', decode)
    message = r'huge\.tif: 50000 x 50000 = 2500000000 samples .* is too large'
    with pytest.raises(HeightMapError, match=message):
        load_height_file(path)
    with pytest.raises(Exception, match=message):
        mi.load_dict({'type': 'heightfield', 'filename': str(path)})


def test_the_check_before_a_frame_sequence_reads_a_tiffs_header_as_its_reader_does(
        tmp_path, monkeypatch):
    """check_height_file, which frame sequences run on every file before the first frame,
    had passed any file beginning as a TIFF: a stack, a raster declaring 50000 x 50000
    samples or a GDAL_METADATA tag that cannot be read stopped the sequence once the frames
    before it were rendered. They are refused by their headers, the samples not decoded."""
    import tifffile
    from mi_heightfield.heightmap import check_height_file
    heights = np.arange(20, dtype=np.int16).reshape(4, 5)
    tifffile.imwrite(tmp_path / 'stack.tif', np.stack([heights, heights]))
    tifffile.imwrite(tmp_path / 'scaled.tif', heights,
                     extratags=[gdal_metadata((0, 'scale', 'a & b'))])
    tifffile.imwrite(tmp_path / 'huge.tif', np.zeros((16, 16), np.float32), tile=(16, 16))
    with tifffile.TiffFile(tmp_path / 'huge.tif', mode='r+b') as tif:
        tif.pages[0].tags['ImageWidth'].overwrite(50000)
        tif.pages[0].tags['ImageLength'].overwrite(50000)
    tifffile.imwrite(tmp_path / 'good.tif', heights)

    def decode(*args, **kwargs):
        raise AssertionError("the samples were decoded")
    monkeypatch.setattr(tifffile.TiffPage, 'asarray', decode)
    for name, message in (('stack', 'holds 2 images'),
                          ('scaled', 'its GDAL_METADATA tag cannot be read'),
                          ('huge', '50000 x 50000 = 2500000000 samples')):
        with pytest.raises(HeightMapError, match=rf"{name}\.tif:? {message}"):
            check_height_file(tmp_path / f'{name}.tif')
    assert check_height_file(tmp_path / 'good.tif') == tmp_path / 'good.tif'


UTM_KEYS = {1024: 1, 1025: 1, 3072: 32616, 3076: 9001}
GEOGRAPHIC_KEYS = {1024: 2, 1025: 1, 2048: 4326}
TIE = (0.0, 0.0, 0.0, 500000.0, 4000000.0, 0.0)


@pytest.mark.parametrize('tags, message', [
    ({'pixel_scale': (0.0, 30.0, 0.0), 'tiepoint': TIE},
     r'by its ModelPixelScale and ModelTiepoint, a pixel is 0\.0 x -30\.0 .*needs non-zero'),
    ({'pixel_scale': (np.inf, 30.0, 0.0), 'tiepoint': TIE}, r'by its .*a pixel is inf x .*finite'),
    ({'transformation': (np.nan, 0, 0, 5e5, 0, -30.0, 0, 4e6, 0, 0, 1, 0, 0, 0, 0, 1)},
     r'by its ModelTransformation, a pixel is nan x -30\.0 .*needs finite'),
    ({'pixel_scale': (30.0,), 'tiepoint': TIE},
     r'its ModelPixelScale tag holds 1 number\(s\), where georeferencing needs 2'),
    ({'tiepoint': TIE + (20.0, 10.0, 0.0, 500600.0, 3999700.0, 0.0)},
     r'is georeferenced by 2 control points .*not support: warp it to a north-up grid'),
], ids=['zero', 'inf', 'nan-matrix', 'one-scale', 'control-points'])
def test_a_broken_geotransform_is_refused_naming_the_tags(tmp_path, tags, message):
    """Not a ground of size 0, inf or NaN blamed later on to_world, nor a bare TypeError."""
    path = tmp_path / 'broken.tif'
    write_geotiff(path, UTM_KEYS, **tags)
    with pytest.raises(GeoReferenceError, match=rf'{re.escape(str(path))}:? {message}'):
        georeference(path)
    with pytest.raises(Exception, match=message):
        mi.load_dict({'type': 'heightfield', 'filename': str(path), 'georeference': True})


def geographic_ground(path, keys, unit=1.0, north=40.0, step=1 / 3600, rows=5):
    """The GeoReference of a ``rows`` x 7 raster of ``step`` degrees from 105 W, ``north``,
    written in the angular unit of ``unit`` degrees."""
    write_geotiff(path, keys, pixels=np.zeros((rows, 7), np.float32),
                  pixel_scale=(step / unit, step / unit, 0.0),
                  tiepoint=(0.0, 0.0, 0.0, -105.0 / unit, north / unit, 0.0))
    return georeference(path)


@pytest.mark.parametrize('code, unit, name', [
    (9101, 180 / np.pi, 'radians'), (9104, 1 / 3600, 'arc-seconds'), (9105, 0.9, 'grads')])
def test_angular_units_are_converted(tmp_path, code, unit, name):
    degrees = geographic_ground(tmp_path / 'degrees.tif', GEOGRAPHIC_KEYS)
    other = geographic_ground(tmp_path / 'other.tif', {**GEOGRAPHIC_KEYS, 2054: code}, unit)
    assert other.size == pytest.approx(degrees.size, rel=1e-9)
    assert other.centre == pytest.approx(tuple(c / unit for c in degrees.centre), rel=1e-12)
    assert other.crs == f'EPSG:4326 ({name}, here in metres)'


def test_without_a_unit_key_a_geographic_crs_is_read_in_its_codes_unit(tmp_path):
    """GeoTIFF 1.1 keys: NTF (Paris), EPSG:4807, is in grads, as GDAL reads such a file."""
    keyed = geographic_ground(tmp_path / 'keyed.tif', {**GEOGRAPHIC_KEYS, 2048: 4807, 2054: 9105},
                              0.9)
    by_code = geographic_ground(tmp_path / 'code.tif', {**GEOGRAPHIC_KEYS, 2048: 4807}, 0.9)
    assert (by_code.size, by_code.centre, by_code.crs) == (keyed.size, keyed.centre, keyed.crs)
    assert by_code.crs == 'EPSG:4807 (grads, here in metres)'
    degrees = geographic_ground(tmp_path / 'degrees.tif', {**GEOGRAPHIC_KEYS, 2048: 4269})
    assert by_code.size == pytest.approx(degrees.size, rel=1e-9)


def test_an_angular_unit_that_is_not_a_multiple_of_degrees_is_refused(tmp_path):
    with pytest.raises(GeoReferenceError, match=r'its angular unit \(GeogAngularUnitsGeoKey\) '
                       r'is EPSG unit 9110, which georeference does not convert .*gdalwarp'):
        geographic_ground(tmp_path / 'dms.tif', {**GEOGRAPHIC_KEYS, 2054: 9110})


def test_without_a_model_type_a_geographic_crs_is_geographic(tmp_path):
    """As GDAL reads it: degrees, not metres, with a geographic CRS and no projected one."""
    typed = geographic_ground(tmp_path / 'typed.tif', GEOGRAPHIC_KEYS)
    untyped = geographic_ground(tmp_path / 'untyped.tif', {1025: 1, 2048: 4326})
    assert (untyped.size, untyped.crs) == (typed.size, typed.crs)
    assert typed.size[0] > 100  # metres, not 0.0017 "metres"
    projected = geographic_ground(tmp_path / 'projected.tif', {1025: 1, 2048: 4326, 3072: 32616})
    assert projected.crs == 'EPSG:32616' and projected.size[0] == pytest.approx(6 / 3600)


@pytest.mark.parametrize('keys, message', [
    ({1024: 3, 1025: 1}, r"its CRS is geocentric \(GTModelTypeGeoKey 3.*gdalwarp -t_srs"),
    ({1024: 9, 1025: 1}, r"unknown GTModelTypeGeoKey 9 \(GeoTIFF defines 1 projected"),
    ({**UTM_KEYS, 1025: 9}, r"unknown GTRasterTypeGeoKey 9 \(GeoTIFF defines 1 PixelIsArea"),
])
def test_unknown_or_geocentric_models_are_refused(tmp_path, keys, message):
    write_geotiff(tmp_path / 'model.tif', keys, pixel_scale=(30.0, 30.0, 0.0), tiepoint=TIE)
    with pytest.raises(GeoReferenceError, match=message):
        georeference(tmp_path / 'model.tif')


def test_latitudes_beyond_the_poles_are_refused(tmp_path):
    with pytest.raises(GeoReferenceError, match=r"rows lie at latitudes 119\.99.* to 120 "
                                                r"degrees in EPSG:4326, beyond the poles"):
        geographic_ground(tmp_path / 'north.tif', GEOGRAPHIC_KEYS, north=120.0)
    assert geographic_ground(tmp_path / 'pole.tif', GEOGRAPHIC_KEYS, north=90.0).size[1] > 0


def test_a_raster_spanning_many_latitudes_is_flattened_with_a_warning(tmp_path):
    """Measured at its centre: 0 to 40 degrees north spans 20 degrees either side."""
    with logged_warnings() as warnings:
        geographic_ground(tmp_path / 'small.tif', GEOGRAPHIC_KEYS, step=2.0, rows=6)
    assert warnings == []
    with logged_warnings() as warnings:
        geographic_ground(tmp_path / 'large.tif', GEOGRAPHIC_KEYS, step=8.0, rows=6)
    lengths = [degree_lengths(latitude)[0] for latitude in (36.0, 16.0, -4.0)]
    off = max(abs(lengths[0] / lengths[1] - 1), abs(lengths[2] / lengths[1] - 1))
    assert len(warnings) == 1 and re.search(
        rf"large\.tif: georeference lays a raster spanning 40 degrees of latitude flat .*"
        rf"east-west size is {off:.0%} off at its edges: .*reproject it", warnings[0])


def test_a_thumbnail_before_the_image_is_not_the_image(tmp_path):
    """A reduced-resolution first page (NewSubfileType bit 0) is skipped, and the full
    image's georeferencing is read."""
    import tifffile
    path = tmp_path / 'thumbnail.tif'
    heights = np.arange(12 * 16, dtype=np.float32).reshape(12, 16)
    tifffile.imwrite(path, heights[::4, ::4], subfiletype=1)
    write_geotiff(tmp_path / 'image.tif', UTM_KEYS, pixels=heights,
                  pixel_scale=(30.0, 30.0, 0.0), tiepoint=TIE)
    with tifffile.TiffFile(tmp_path / 'image.tif') as image:
        page = image.pages[0]
        tifffile.imwrite(path, heights, append=True, photometric='minisblack', extratags=[
            (tag.code, tag.dtype, tag.count, tag.value, True) for tag in page.tags.values()
            if tag.code in (33550, 33922, 34735)])
    np.testing.assert_array_equal(load_height_file(path), heights)
    assert georeference(path).size == (15 * 30.0, 11 * 30.0)


@pytest.mark.parametrize('tag', ['', 'none'])
def test_a_no_data_tag_that_is_no_number_is_named_unless_nodata_is_given(tmp_path, tag):
    """The file was impossible to load ("could not convert string to float ... corrupt"),
    even with an explicit nodata."""
    import tifffile
    path = tmp_path / 'tagged.tif'
    heights = np.arange(20, dtype=np.float32).reshape(4, 5)
    heights[1, 2] = -9999
    tifffile.imwrite(path, heights, extratags=[(42113, 's', 0, tag, True)])
    with pytest.raises(HeightMapError, match=(
            rf"tagged\.tif: its GDAL no-data tag is {tag!r}, not a number; give the no-data "
            r"value with nodata=<value> .*fix the tag \(GDAL_NODATA\): gdal_edit\.py "
            r"-a_nodata")):
        load_height_file(path)
    filled = load_height_file(path, nodata=-9999, nodata_fill='min')
    assert filled[1, 2] == 0 and filled[0, 0] == 0 and filled.max() == 19
    assert load_height_file(path, nodata_fill='keep')[1, 2] == -9999


def gdal_metadata(*items):
    """GDAL's GDAL_METADATA tag (42112) holding ``items``, (band index from 0, role, value)."""
    xml = ''.join(f'<Item name="{role.upper()}" sample="{sample}" role="{role}">{value}</Item>'
                  for sample, role, value in items)
    return 42112, 's', 0, f'<GDALMetadata>{xml}</GDALMetadata>', True


def write_scaled(path, stored, scale, offset, nodata=None, side_car=False):
    """``stored`` (rows x columns) as ``gdal_translate -a_scale <scale> -a_offset <offset>
    [-a_nodata <nodata>]`` writes it (GDAL 3.6): the scale and offset as items of the
    GDAL_METADATA tag and the no-data value as the GDAL_NODATA tag, or with ``side_car``
    (``-co PROFILE=GeoTIFF``) all three in ``<path>.aux.xml``, in GDAL's notation."""
    import tifffile
    if side_car:
        fields = (f'<NoDataValue>{float(nodata):.14E}</NoDataValue>' if nodata is not None
                  else '') + f'<Offset>{offset:.16g}</Offset><Scale>{scale:.16g}</Scale>'
        Path(f'{path}.aux.xml').write_text(
            f'<PAMDataset><PAMRasterBand band="1">{fields}</PAMRasterBand></PAMDataset>')
        tifffile.imwrite(path, stored)
        return
    tags = [gdal_metadata((0, 'offset', f'{offset:.18g}'), (0, 'scale', f'{scale:.18g}'))]
    if nodata is not None:
        tags.append((42113, 's', 0, f'{float(nodata):.18g}', True))
    tifffile.imwrite(path, stored, extratags=tags)


def unscaled(stored, scale, offset):
    """GDAL's unscaled reading of ``stored``: stored x scale + offset in float64 (GDAL's
    ``ReadAsArray() * GetScale() + GetOffset()``), kept as float32 heights."""
    return (stored.astype(np.float64) * scale + offset).astype(np.float32)


@pytest.mark.parametrize('side_car', [False, True], ids=['tags', 'side-car'])
@pytest.mark.parametrize('dtype, scale, offset, nodata', [
    (np.int16, 0.1, 300.0, -32768), (np.uint16, 0.5, -100.0, 0)], ids=['int16', 'uint16'])
def test_a_band_with_a_scale_and_offset_is_read_as_gdal_unscales_it(
        tmp_path, dtype, scale, offset, nodata, side_car):
    """GDAL reads a band with a scale and an offset as stored x scale + offset (int16
    decimetres with scale 0.1 and offset 300: stored 200 is 320 m); such a file had been
    refused. Its no-data value is a stored value: uint16's stored 200 is a height of 0,
    not the void its no-data value 0 marks (which would read as -100), and the field's
    no-data value for later heights is the void's height."""
    path = tmp_path / 'scaled.tif'
    stored = (np.arange(20).reshape(4, 5) * 7 + 200).astype(dtype)
    stored[1, 2] = nodata
    write_scaled(path, stored, scale, offset, nodata, side_car)
    named = "side-car scaled.tif.aux.xml's NoDataValue" if side_car else "GDAL no-data tag"
    with pytest.raises(HeightMapError, match=re.escape(
            f"{path} ({named} {float(nodata)!r}): 1 invalid samples "
            f"(nodata={float(nodata)!r}), first at (row, col) = (1, 2)")):
        load_height_file(path)
    heights, valid = unscaled(stored, scale, offset), stored != nodata
    read = read_height_file(path, nodata_fill='min')
    np.testing.assert_array_equal(read.heights[valid], heights[valid])
    assert read.heights[1, 2] == heights[valid].min()
    assert read.nodata == nodata * scale + offset
    np.testing.assert_array_equal(load_height_file(path, nodata_fill='keep'), heights)
    write_scaled(path, stored, scale, offset, side_car=side_car)  # without a no-data value
    assert read_height_file(path, nodata=float(nodata), nodata_fill='min').heights[1, 2] == \
        heights[valid].min()


def test_each_band_is_read_through_its_own_scale_and_offset(tmp_path):
    """A scale of band 2 had refused the file, its band 1 read too. The GDAL_METADATA tag's
    factors are read over the side-car's, band by band, as GDAL does: band 1 takes the
    tag's scale 2 and offset 0 (not the side-car's offset 7), band 2, of which the tag says
    nothing, the side-car's scale 0.5."""
    import tifffile
    path = tmp_path / 'bands.tif'
    stored = np.stack([np.arange(20, dtype=np.int16).reshape(4, 5) + 300] * 2)
    stored[1] += 5

    def write(*items):
        tifffile.imwrite(path, stored, photometric='minisblack', planarconfig='separate',
                         extratags=[gdal_metadata(*items)])
    write((1, 'scale', '2'), (1, 'offset', '10'))
    np.testing.assert_array_equal(load_height_file(path, channel='1'), stored[0])
    np.testing.assert_array_equal(load_height_file(path, channel='2'),
                                  unscaled(stored[1], 2, 10))
    write((0, 'scale', '2'))
    Path(f'{path}.aux.xml').write_text(
        '<PAMDataset><PAMRasterBand band="1"><Offset>7</Offset></PAMRasterBand>'
        '<PAMRasterBand band="2"><Scale>0.5</Scale></PAMRasterBand></PAMDataset>')
    np.testing.assert_array_equal(load_height_file(path, channel='1'),
                                  unscaled(stored[0], 2, 0))
    np.testing.assert_array_equal(load_height_file(path, channel='2'),
                                  unscaled(stored[1], 0.5, 0))


def test_scales_that_give_no_heights_are_refused(tmp_path):
    """A scale of 1 and an offset of 0 change nothing; a scale that is not finite, a tag
    that cannot be read (it had been taken for a corrupt image file) and heights beyond
    float32 once scaled are named, not passed on as Inf."""
    import tifffile
    path = tmp_path / 'scaled.tif'
    stored = np.arange(1790, 1810, dtype=np.int16).reshape(4, 5)
    tifffile.imwrite(path, stored, extratags=[gdal_metadata((0, 'scale', '1'),
                                                            (0, 'offset', '0'))])
    np.testing.assert_array_equal(load_height_file(path), stored)
    tifffile.imwrite(path, stored, extratags=[gdal_metadata((0, 'scale', 'inf'))])
    with pytest.raises(HeightMapError, match=re.escape(
            f"{path}: its GDAL_METADATA tag gives band 1 the scale inf and offset 0.0, "
            f"through which its stored values are no heights; fix them: gdal_edit.py "
            f"-scale <scale> -offset <offset> {path}")):
        load_height_file(path)
    tifffile.imwrite(path, stored, extratags=[gdal_metadata((0, 'scale', 'a & b'))])
    with pytest.raises(HeightMapError, match=re.escape(
            f"{path}: its GDAL_METADATA tag cannot be read (not well-formed")):
        load_height_file(path)
    tifffile.imwrite(path, stored, extratags=[gdal_metadata((0, 'scale', '1e36'))])
    with pytest.raises(HeightMapError, match=r"scaled\.tif: 20 samples \(e\.g\. 1\.79e\+39\) "
                                             r"lie beyond float32's range"):
        load_height_file(path, nodata_fill='nearest')


def test_a_side_car_aux_xml_gives_each_band_its_no_data_value(tmp_path):
    """GDAL keeps what a file's tags do not hold (``-co PROFILE=GeoTIFF``, a file opened
    read-only) in ``<file>.aux.xml`` and reads a band's NoDataValue there over the tag:
    its no-data value of 0 had been a height of 0 (a pit 300 m deep here). Each band takes
    its own (the two bands' had been refused as differing text, ``0`` against GDAL's
    ``0.00000000000000E+00``), else the tag's, and the messages name the side-car, not the
    tag."""
    import tifffile
    path, side_car = tmp_path / 'dem.tif', tmp_path / 'dem.tif.aux.xml'
    heights = np.arange(300, 320, dtype=np.int16).reshape(4, 5)
    heights[1, 2] = 0
    heights[2, 3] = -1
    tifffile.imwrite(path, heights, extratags=[(42113, 's', 0, '-32768', True)])

    def pam(*bands):
        side_car.write_text('<PAMDataset>' + ''.join(
            f'<PAMRasterBand band="{band}">{fields}</PAMRasterBand>'
            for band, fields in enumerate(bands, 1)) + '</PAMDataset>')
    pam('<NoDataValue>0.00000000000000E+00</NoDataValue>')
    with pytest.raises(HeightMapError, match=r"dem\.tif \(side-car dem\.tif\.aux\.xml's "
                                             r"NoDataValue 0\.0\): 1 invalid samples "
                                             r"\(nodata=0\.0\), first at \(row, col\) = "
                                             r"\(1, 2\)"):
        load_height_file(path)
    assert load_height_file(path, nodata_fill='min')[1, 2] == -1
    pam('<NoDataValue>none</NoDataValue>')
    with pytest.raises(HeightMapError, match=re.escape(
            f"{path}: its side-car dem.tif.aux.xml's NoDataValue is 'none', not a number; "
            f"give the no-data value with nodata=<value> (or nodata_fill='keep' if the file "
            f"has no voids), or fix or remove it in {side_car}")):
        load_height_file(path)
    bands = np.stack([heights] * 3)
    bands[2, 0, 0] = -32768
    tifffile.imwrite(path, bands, planarconfig='separate', photometric='minisblack',
                     extratags=[(42113, 's', 0, '-32768', True)])
    pam('<NoDataValue>0</NoDataValue>', '<NoDataValue>-1.00000000000000E+00</NoDataValue>')
    assert load_height_file(path, channel='1', nodata_fill='min')[1, 2] == -1
    assert load_height_file(path, channel='2', nodata_fill='min')[2, 3] == 0
    with pytest.raises(HeightMapError, match=r"dem\.tif \(side-car dem\.tif\.aux\.xml's "
                                             r"NoDataValue of band 2 -1\.0\): 1 invalid"):
        load_height_file(path, channel='2')
    with pytest.raises(HeightMapError, match=r"dem\.tif \(GDAL no-data tag -32768\.0\): "
                                             r"1 invalid samples"):  # band 3: the tag's
        load_height_file(path, channel='3')
    side_car.write_text('<PAMDataset><Metadata>')
    with pytest.raises(HeightMapError, match=r"cannot read .*dem\.tif\.aux\.xml: "):
        load_height_file(path, channel='1')
    # Values that are no numbers name the side-car, not the image file, as unreadable.
    for fields in ('<Scale>0,5</Scale>', ''):
        side_car.write_text(f'<PAMDataset><PAMRasterBand band="{2 if fields else "two"}">'
                            f'{fields}</PAMRasterBand></PAMDataset>')
        with pytest.raises(HeightMapError, match=r"cannot read .*dem\.tif\.aux\.xml: "):
            load_height_file(path, channel='1')


def test_an_update_holding_the_files_no_data_tag_value_is_refused(tmp_path):
    """The tag is the field's nodata as an explicit one is: an update is not filled, so
    its -500s would have become pits (-500 is no conventional sentinel to be refused)."""
    import tifffile
    path = tmp_path / 'tagged.tif'
    heights = np.arange(20, dtype=np.float32).reshape(4, 5)
    heights[1, 2] = -500
    tifffile.imwrite(path, heights, extratags=[(42113, 's', 0, '-500', True)])
    field = mi.load_dict({'type': 'heightfield', 'filename': str(path),
                          'nodata_fill': 'nearest'})
    assert field.mipmap.height_range[0] == 0  # filled at the load
    params = mi.traverse(field)
    params['data'] = mi.TensorXf(heights)
    with pytest.raises(ValueError, match=r"'data' holds 1 sample equal to the field's "
                                         r"'nodata' \(-500\)"):
        params.update()
    params['data'] = mi.TensorXf(np.maximum(heights, 0))
    params.update()
    assert field.mipmap.height_range == (0, 19)


def test_an_update_of_a_scaled_field_takes_heights_and_refuses_its_voids_height(tmp_path):
    """A field read through a scale and an offset holds heights, and so does an update:
    the field's no-data value for it is the stored one's height (-32768 x 0.1 + 300 =
    -2976.8, what a void reads as through them), not the stored -32768, which no height
    of the update holds by being a void."""
    path = tmp_path / 'scaled.tif'
    stored = (np.arange(20).reshape(4, 5) * 7 + 200).astype(np.int16)
    stored[1, 2] = -32768
    write_scaled(path, stored, 0.1, 300.0, -32768)
    field = mi.load_dict({'type': 'heightfield', 'filename': str(path),
                          'nodata_fill': 'nearest'})
    heights = unscaled(stored, 0.1, 300.0)
    params = mi.traverse(field)
    params['data'] = mi.TensorXf(heights)
    with pytest.raises(ValueError, match=r"'data' holds 1 sample equal to the field's "
                                         r"'nodata' \(-2976\.8\)"):
        params.update()
    heights[1, 2] = 400.0
    params['data'] = mi.TensorXf(heights)
    params.update()
    assert field.mipmap.height_range == (320.0, float(heights.max()))


#: The SRS GDAL 3.6 writes into a side-car .aux.xml for EPSG:32616 and EPSG:4326+5773
#: (``gdal_translate -co PROFILE=BASELINE -a_srs ...``).
UTM_WKT = (
    'PROJCS["WGS 84 / UTM zone 16N",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",'
    '6378137,298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM['
    '"Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY['
    '"EPSG","9122"]],AUTHORITY["EPSG","4326"]],PROJECTION["Transverse_Mercator"],PARAMETER['
    '"latitude_of_origin",0],PARAMETER["central_meridian",-87],PARAMETER["scale_factor",'
    '0.9996],PARAMETER["false_easting",500000],PARAMETER["false_northing",0],UNIT["metre",1,'
    'AUTHORITY["EPSG","9001"]],AXIS["Easting",EAST],AXIS["Northing",NORTH],AUTHORITY["EPSG",'
    '"32616"]]')
COMPOUND_WKT = (
    'COMPD_CS["WGS 84 + EGM96 height",GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",'
    '6378137,298.257223563,AUTHORITY["EPSG","7030"]],AUTHORITY["EPSG","6326"]],PRIMEM['
    '"Greenwich",0,AUTHORITY["EPSG","8901"]],UNIT["degree",0.0174532925199433,AUTHORITY['
    '"EPSG","9122"]],AXIS["Latitude",NORTH],AXIS["Longitude",EAST],AUTHORITY["EPSG","4326"]],'
    'VERT_CS["EGM96 height",VERT_DATUM["EGM96 geoid",2005,AUTHORITY["EPSG","5171"]],UNIT['
    '"metre",1,AUTHORITY["EPSG","9001"]],AXIS["Gravity-related height",UP],AUTHORITY["EPSG",'
    '"5773"]]]')

#: The same kinds of CRS as PROJ 9 writes them in WKT 2 (``pyproj.CRS.to_wkt()``, without their
#: USAGE and all members of a datum ensemble but the first): EPSG:32616 (WKT2_2019), EPSG:4326
#: (WKT2_2015, a GEODCRS of ellipsoidal axes), UTM zone 16N on the International ellipsoid with
#: a datum shift to WGS 84 (a BOUNDCRS: ``+towgs84``) and the geocentric EPSG:4978.
UTM_WKT2 = (
    'PROJCRS["WGS 84 / UTM zone 16N",BASEGEOGCRS["WGS 84",ENSEMBLE["World Geodetic System 1'
    '984 ensemble",MEMBER["World Geodetic System 1984 (Transit)"],ELLIPSOID["WGS 84",637813'
    '7,298.257223563,LENGTHUNIT["metre",1]],ENSEMBLEACCURACY[2.0]],PRIMEM["Greenwich",0,ANG'
    'LEUNIT["degree",0.0174532925199433]],ID["EPSG",4326]],CONVERSION["UTM zone 16N",METHOD'
    '["Transverse Mercator",ID["EPSG",9807]],PARAMETER["Latitude of natural origin",0,ANGLE'
    'UNIT["degree",0.0174532925199433],ID["EPSG",8801]],PARAMETER["Longitude of natural ori'
    'gin",-87,ANGLEUNIT["degree",0.0174532925199433],ID["EPSG",8802]],PARAMETER["Scale fact'
    'or at natural origin",0.9996,SCALEUNIT["unity",1],ID["EPSG",8805]],PARAMETER["False ea'
    'sting",500000,LENGTHUNIT["metre",1],ID["EPSG",8806]],PARAMETER["False northing",0,LENG'
    'THUNIT["metre",1],ID["EPSG",8807]]],CS[Cartesian,2],AXIS["(E)",east,ORDER[1],LENGTHUNI'
    'T["metre",1]],AXIS["(N)",north,ORDER[2],LENGTHUNIT["metre",1]],ID["EPSG",32616]]')
GEOGRAPHIC_WKT2_2015 = (
    'GEODCRS["WGS 84",DATUM["World Geodetic System 1984",ELLIPSOID["WGS 84",6378137,298.257'
    '223563,LENGTHUNIT["metre",1]]],PRIMEM["Greenwich",0,ANGLEUNIT["degree",0.0174532925199'
    '433]],CS[ellipsoidal,2],AXIS["geodetic latitude (Lat)",north,ORDER[1],ANGLEUNIT["degre'
    'e",0.0174532925199433]],AXIS["geodetic longitude (Lon)",east,ORDER[2],ANGLEUNIT["degre'
    'e",0.0174532925199433]],ID["EPSG",4326]]')
BOUND_WKT2 = (
    'BOUNDCRS[SOURCECRS[PROJCRS["unknown",BASEGEOGCRS["unknown",DATUM["Unknown based on Int'
    'ernational 1924 (Hayford 1909, 1910) ellipsoid using towgs84=-87,-98,-121",ELLIPSOID["'
    'International 1924 (Hayford 1909, 1910)",6378388,297,LENGTHUNIT["metre",1,ID["EPSG",90'
    '01]]]],PRIMEM["Greenwich",0,ANGLEUNIT["degree",0.0174532925199433],ID["EPSG",8901]]],C'
    'ONVERSION["UTM zone 16N",METHOD["Transverse Mercator",ID["EPSG",9807]],PARAMETER["Lati'
    'tude of natural origin",0,ANGLEUNIT["degree",0.0174532925199433],ID["EPSG",8801]],PARA'
    'METER["Longitude of natural origin",-87,ANGLEUNIT["degree",0.0174532925199433],ID["EPS'
    'G",8802]],PARAMETER["Scale factor at natural origin",0.9996,SCALEUNIT["unity",1],ID["E'
    'PSG",8805]],PARAMETER["False easting",500000,LENGTHUNIT["metre",1],ID["EPSG",8806]],PA'
    'RAMETER["False northing",0,LENGTHUNIT["metre",1],ID["EPSG",8807]],ID["EPSG",16016]],CS'
    '[Cartesian,2],AXIS["(E)",east,ORDER[1],LENGTHUNIT["metre",1,ID["EPSG",9001]]],AXIS["(N'
    ')",north,ORDER[2],LENGTHUNIT["metre",1,ID["EPSG",9001]]]]],TARGETCRS[GEOGCRS["WGS 84",'
    'DATUM["World Geodetic System 1984",ELLIPSOID["WGS 84",6378137,298.257223563,LENGTHUNIT'
    '["metre",1]]],PRIMEM["Greenwich",0,ANGLEUNIT["degree",0.0174532925199433]],CS[ellipsoi'
    'dal,2],AXIS["latitude",north,ORDER[1],ANGLEUNIT["degree",0.0174532925199433]],AXIS["lo'
    'ngitude",east,ORDER[2],ANGLEUNIT["degree",0.0174532925199433]],ID["EPSG",4326]]],ABRID'
    'GEDTRANSFORMATION["Transformation from unknown to WGS84",METHOD["Geocentric translatio'
    'ns (geog2D domain)",ID["EPSG",9603]],PARAMETER["X-axis translation",-87,ID["EPSG",8605'
    ']],PARAMETER["Y-axis translation",-98,ID["EPSG",8606]],PARAMETER["Z-axis translation",'
    '-121,ID["EPSG",8607]]]]')
GEOCENTRIC_WKT2 = (
    'GEODCRS["WGS 84",ENSEMBLE["World Geodetic System 1984 ensemble",MEMBER["World Geodetic'
    ' System 1984 (Transit)"],ELLIPSOID["WGS 84",6378137,298.257223563,LENGTHUNIT["metre",1'
    ']],ENSEMBLEACCURACY[2.0]],PRIMEM["Greenwich",0,ANGLEUNIT["degree",0.0174532925199433]]'
    ',CS[Cartesian,3],AXIS["(X)",geocentricX,ORDER[1],LENGTHUNIT["metre",1]],AXIS["(Y)",geo'
    'centricY,ORDER[2],LENGTHUNIT["metre",1]],AXIS["(Z)",geocentricZ,ORDER[3],LENGTHUNIT["m'
    'etre",1]],ID["EPSG",4978]]')


def write_world_file(path, dx, dy, x, y, rotation=(0.0, 0.0)):
    """The world file ``path``: pixel sizes ``dx``, ``dy`` (negative north-up), the
    rotation terms, and the CRS coordinates ``x``, ``y`` of the first pixel's centre."""
    path.write_text('\n'.join(f'{value!r}' for value in (dx, rotation[0], rotation[1], dy,
                                                         x, y)) + '\n')


def write_side_car(path, geotransform=None, srs=None):
    """``<path>.aux.xml`` holding GDAL's GeoTransform (x0, dx, rx, y0, ry, dy: from the first
    pixel's corner) and SRS, as GDAL writes them."""
    fields = '' if srs is None else f'<SRS>{srs}</SRS>'
    if geotransform is not None:
        fields += f"<GeoTransform>{', '.join(f'{v:.16e}' for v in geotransform)}</GeoTransform>"
    Path(f'{path}.aux.xml').write_text(f'<PAMDataset>{fields}</PAMDataset>')


def test_a_world_file_places_the_first_sample_at_its_coordinates(tmp_path):
    """A world file gives the first pixel's centre, its sample, whatever the raster type
    (GDAL 3.6: a 7 x 5 PixelIsPoint file with a .tfw of 7 m pixels and first centre
    (700003.5, 3999996.5) has the geotransform (700000, 7, 0, 4000000, 0, -7)): the file
    had had "no GeoTIFF keys" to place it by. Its GeoKeys give the CRS; GDAL's other names
    (.tifw, .wld, in either case) are read too."""
    path = tmp_path / 'dem.tif'
    write_geotiff(path, POINT_KEYS)  # keys, no model tags
    for name in ('dem.tfw', 'dem.TFW', 'dem.tifw', 'dem.wld'):
        write_world_file(tmp_path / name, 7.0, -7.0, 700003.5, 3999996.5)
        ground = georeference(path)
        assert ground.centre == (700003.5 + 3 * 7.0, 3999996.5 - 2 * 7.0)
        assert (ground.size, ground.crs, ground.units) == ((42.0, 28.0), 'EPSG:32616', 'metre')
        assert ground.flip_normals
        (tmp_path / name).unlink()


def test_georeferencing_is_read_from_the_side_car_then_the_tags_then_the_world_file(
        tmp_path):
    """GDAL 3.6's order: a side-car's GeoTransform (corner-based) over the file's own tags,
    and those over a world file (which GDAL then ignores); the side-car's SRS over the
    GeoKeys."""
    path = tmp_path / 'dem.tif'
    write_geotiff(path, UTM_KEYS, pixel_scale=(30.0, 30.0, 0.0), tiepoint=TIE)
    write_world_file(tmp_path / 'dem.tfw', 7.0, -7.0, 700003.5, 3999996.5)
    tags = georeference(path)
    assert tags.centre == (500000.0 + 3.5 * 30, 4000000.0 - 2.5 * 30)
    write_side_car(path, (6e5, 10.0, 0.0, 4e6, 0.0, -10.0))
    side_car = georeference(path)
    assert (side_car.centre, side_car.size) == ((6e5 + 3.5 * 10, 4e6 - 2.5 * 10), (60.0, 40.0))
    assert side_car.crs == 'EPSG:32616'  # the GeoKeys'
    write_side_car(path, srs=UTM_WKT.replace('"32616"', '"32617"'))
    srs = georeference(path)
    assert (srs.crs, srs.centre) == ('EPSG:32617', tags.centre)  # the tags' grid


def test_a_side_car_alone_georeferences_a_baseline_tiff(tmp_path):
    """``-co PROFILE=BASELINE`` writes no GeoTIFF tags: the GeoTransform and the SRS (WKT)
    are in the side-car. Checked against GDAL 3.6's GetGeoTransform for the files it writes
    so (a compound CRS's horizontal part is the ground's)."""
    import tifffile
    path = tmp_path / 'baseline.tif'
    tifffile.imwrite(path, np.zeros((4, 5), np.float32))
    write_side_car(path, (5e5, 30.0, 0.0, 4e6, 0.0, -30.0), UTM_WKT)
    ground = georeference(path)
    assert (ground.centre, ground.size) == ((500075.0, 3999940.0), (120.0, 90.0))
    assert (ground.crs, ground.units) == ('EPSG:32616', 'metre')
    write_side_car(path, (-84.0, 0.2, 0.0, 37.0, 0.0, -0.25), COMPOUND_WKT)
    ground = georeference(path)
    east, north = degree_lengths(36.5)
    assert ground.centre == (-83.5, 36.5)
    assert ground.size == pytest.approx((4 * 0.2 * east, 3 * 0.25 * north), rel=1e-12)
    write_side_car(path, (5e5, 30.0, 0.0, 4e6, 0.0, -30.0),
                   UTM_WKT.replace('UNIT["metre",1,AUTHORITY["EPSG","9001"]]',
                                   'UNIT["US survey foot",0.304800609601219]'))
    assert georeference(path).units == 'US survey foot'
    write_side_car(path, (5e5, 30.0, 0.0, 4e6, 0.0, -30.0),
                   'GEOCCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.2]]]')
    with pytest.raises(GeoReferenceError, match=r"baseline\.tif: its side-car baseline\.tif"
                                                r"\.aux\.xml gives it a CRS of kind GEOCCS "
                                                r"\(WGS 84\), neither projected nor geographic"):
        georeference(path)


def test_a_side_car_srs_in_wkt_2_is_read_as_its_wkt_1(tmp_path):
    """GDAL writes a side-car's SRS in WKT 2 where WKT 1 cannot express the CRS, and PROJ's
    WKT 2 has its own keywords: the CRS is read as from WKT 1. A projected CRS's code and
    unit; a WKT2_2015 geographic CRS (GEODCRS, ellipsoidal axes; it had been refused as of
    another kind); a CRS bound to a datum shift (BOUNDCRS, as PROJ writes one with
    ``+towgs84``: its source CRS's coordinates; it had been refused). A geocentric GEODCRS
    is refused as GEOCCS is."""
    import tifffile
    path = tmp_path / 'wkt2.tif'
    tifffile.imwrite(path, np.zeros((4, 5), np.float32))
    utm, geographic = (5e5, 30.0, 0.0, 4e6, 0.0, -30.0), (-84.0, 0.2, 0.0, 37.0, 0.0, -0.25)
    def read(geotransform, srs):
        write_side_car(path, geotransform, srs)
        ground = georeference(path)
        return ground.matrix.tolist(), ground.flip_normals, ground.units, ground.centre, \
            ground.size, ground.crs
    assert read(utm, UTM_WKT2) == read(utm, UTM_WKT)
    assert read(geographic, GEOGRAPHIC_WKT2_2015) == read(geographic, COMPOUND_WKT)
    assert read(utm, BOUND_WKT2) == (*read(utm, UTM_WKT)[:5], 'a user-defined CRS (unknown)')
    write_side_car(path, utm, GEOCENTRIC_WKT2)
    with pytest.raises(GeoReferenceError, match=r"a CRS of kind GEODCRS \(WGS 84\), neither "
                                                r"projected nor geographic"):
        georeference(path)


#: GDAL 3.6's SRS for a GeoTIFF whose user-defined projected CRS has no projection (the
#: citation "Survey grid"), as ``gdal_translate -co PROFILE=BASELINE`` writes it into the
#: copy's side-car, and the same CRS as PROJ 9 writes it in WKT 2.
LOCAL_WKT = ('LOCAL_CS["Survey grid",UNIT["metre",1,AUTHORITY["EPSG","9001"]],AXIS["Easting",'
             'EAST],AXIS["Northing",NORTH]]')
LOCAL_WKT2 = ('ENGCRS["Survey grid",EDATUM["Unknown engineering datum"],CS[Cartesian,2],AXIS['
              '"easting",east,ORDER[1],LENGTHUNIT["metre",1]],AXIS["northing",north,ORDER[2],'
              'LENGTHUNIT["metre",1]]]')


def test_a_side_car_local_crs_places_the_raster_as_the_geokeys_it_came_from(tmp_path):
    """A user-defined projected CRS without a projection (a survey's local grid) is placed
    by its GeoKeys; GDAL reads it as a local CRS (``LOCAL_CS``), and that is what a copy
    written with ``-co PROFILE=BASELINE`` keeps in its side-car: the copy lies where the
    original does (it had been refused as a CRS of another kind, with the advice to
    reproject a grid that names no datum to reproject from). A local CRS of other than
    Cartesian axes is refused."""
    import tifffile
    original, copy = tmp_path / 'survey.tif', tmp_path / 'copy.tif'
    write_geotiff(original, {1024: 1, 1025: 1, 1026: 'Survey grid', 3076: 9001},
                  pixel_scale=(10.0, 20.0, 0.0), tiepoint=(0.0, 0.0, 0.0, 1000.0, 5000.0, 0.0))
    tifffile.imwrite(copy, np.zeros((5, 7), np.float32))
    geotransform = (1000.0, 10.0, 0.0, 5000.0, 0.0, -20.0)  # as GDAL reads the original
    ground = georeference(original)
    for srs in (LOCAL_WKT, LOCAL_WKT2):
        write_side_car(copy, geotransform, srs)
        placed = georeference(copy)
        assert (placed.crs, placed.units, placed.centre, placed.size) == (
            'a user-defined CRS (Survey grid)', 'metre', ground.centre, ground.size)
        np.testing.assert_array_equal(placed.matrix, ground.matrix)
    write_side_car(copy, geotransform, LOCAL_WKT2.replace('CS[Cartesian,2]', 'CS[polar,2]'))
    with pytest.raises(GeoReferenceError, match=r"a CRS of kind ENGCRS \(Survey grid\), "
                                                r"neither projected nor geographic"):
        georeference(copy)


def test_georeferencing_without_a_crs_or_rotated_is_refused(tmp_path):
    """A world file names no CRS: without GeoKeys or a side-car's SRS, metres or degrees
    are not known, and the file is refused with the command that names its CRS (which
    GDAL then writes into the file, grid and all). Rotation terms are refused as the
    tags' are; a world file that holds no six numbers is named as unreadable."""
    import tifffile
    path = tmp_path / 'plain.tif'
    tifffile.imwrite(path, np.zeros((4, 5), np.float32))
    write_world_file(tmp_path / 'plain.tfw', 30.0, -30.0, 500015.0, 3999985.0)
    with pytest.raises(GeoReferenceError, match=re.escape(
            f"{path}: its georeferencing (world file plain.tfw) names no CRS, and neither "
            f"GeoKeys nor a side-car plain.tif.aux.xml do, so whether its coordinates are "
            f"metres or degrees is not known; give it its CRS: gdal_edit.py -a_srs "
            f"EPSG:<code> {path}, or place it with to_world instead of georeference")):
        georeference(path)
    write_geotiff(path, UTM_KEYS)
    write_world_file(tmp_path / 'plain.tfw', 30.0, -30.0, 500015.0, 3999985.0, (0.5, 0.0))
    with pytest.raises(GeoReferenceError, match=r"plain\.tif: the raster is rotated or "
                                                r"sheared in its CRS \(by its world file "
                                                r"plain\.tfw\)"):
        georeference(path)
    write_side_car(path, (5e5, 30.0, 0.0, 4e6, 0.0, 0.0))
    with pytest.raises(GeoReferenceError, match=r"by its side-car plain\.tif\.aux\.xml's "
                                                r"GeoTransform, a pixel is 30\.0 x 0\.0 .*"
                                                r"needs non-zero"):
        georeference(path)
    Path(f'{path}.aux.xml').unlink()
    (tmp_path / 'plain.tfw').write_text('30\n0\n0\n-30\n')
    with pytest.raises(HeightMapError, match=r"cannot read .*plain\.tfw: 4 numbers, where a "
                                             r"world file holds six"):
        georeference(path)


def test_model_tags_without_crs_keys_are_refused(tmp_path):
    """Model tags and no GeoKey naming a CRS: metres had been assumed ("the CRS's units")."""
    write_geotiff(tmp_path / 'bare.tif', {}, pixel_scale=(30.0, 30.0, 0.0), tiepoint=TIE)
    with pytest.raises(GeoReferenceError, match=r"bare\.tif: its georeferencing \(ModelPixelScale "
                                                r"and ModelTiepoint\) names no CRS"):
        georeference(tmp_path / 'bare.tif')


#: GTModelTypeGeoKey geographic, GTRasterTypeGeoKey point, WGS 84.
GEOGRAPHIC_POINT_KEYS = {1024: 2, 1025: 2, 2048: 4326}


def write_tiles(folder, heights, keys, step, corner, rows=2, columns=2, cuts=None):
    """``heights`` cut into ``rows x columns`` GeoTIFF tiles that share their border samples
    (PixelIsPoint: each tile's tie point is its first sample), the sample spacing ``step``
    (x, y) and the first sample at ``corner`` (x, y) in the CRS: their paths, row-major.
    ``cuts``: the sample rows and columns to cut at (from 0 to the last), else even ones."""
    cuts = cuts or [np.linspace(0, n - 1, k + 1).round().astype(int)
                    for n, k in zip(heights.shape, (rows, columns))]
    rows, columns = (len(cut) - 1 for cut in cuts)
    paths = []
    for i in range(rows):
        for j in range(columns):
            r0, r1, c0, c1 = cuts[0][i], cuts[0][i + 1], cuts[1][j], cuts[1][j + 1]
            path = folder / f'tile_{i}_{j}.tif'
            write_geotiff(path, keys, np.ascontiguousarray(heights[r0:r1 + 1, c0:c1 + 1]),
                          pixel_scale=(step[0], step[1], 0.0),
                          tiepoint=(0.0, 0.0, 0.0, corner[0] + c0 * step[0],
                                    corner[1] - r0 * step[1], 0.0))
            paths.append(path)
    return paths


# 2 x 2 tiles of one size, and 3 x 3 cut as gdal_retile.py -overlap 1 cuts a raster: tiles
# of 3 x 5 cells, those of the last row and column of 2.
@pytest.mark.parametrize('cuts', [None, [[0, 3, 6, 8], [0, 5, 10, 12]]])
def test_tiles_given_one_ground_origin_lie_as_on_the_ground(tmp_path, cuts):
    """Projected GeoTIFF tiles of one grid, each georeferenced with the same
    ``ground_origin``: a vertical ray at any sample of the whole grid meets its height
    (the tiles meet at their shared samples), and the tiles are traced as one merged field
    (one lattice, :mod:`mi_heightfield.merged_grid`). Without the origin each tile would lie
    at the world origin."""
    from mi_heightfield.scene import SceneGeometry
    heights = np.random.default_rng(4).uniform(0, 50, (9, 13)).astype(np.float32)
    step, corner = (30.0, 40.0), (500000.0, 4200000.0)
    paths = write_tiles(tmp_path, heights, POINT_KEYS, step, corner, cuts=cuts)
    origin = (500150.0, 4199900.0)
    tiles = {path.stem: {'type': 'heightfield', 'filename': str(path), 'georeference': True,
                         'ground_origin': [*origin, 0.0], 'leaf': 'triangles'}
             for path in paths}
    geometry = SceneGeometry(mi.load_dict({'type': 'scene', **tiles}))
    table, = geometry.tables
    assert table.merged is not None
    r, c = np.meshgrid(np.arange(9), np.arange(13), indexing='ij')
    x = corner[0] + c * step[0] - origin[0]
    y = corner[1] - r * step[1] - origin[1]
    # Just inside the grid's outer samples (rays exactly on the outer border may miss).
    x, y = np.clip(x, x.min() + 1e-3, x.max() - 1e-3), np.clip(y, y.min() + 1e-3, y.max() - 1e-3)
    count = x.size
    ray = mi.Ray3f(mi.Point3f(x.ravel(), y.ravel(), np.full(count, 100.0)),
                   mi.Vector3f(np.zeros(count), np.zeros(count), -np.ones(count)))
    t = geometry.ray_intersect_preliminary(ray).t.numpy()
    np.testing.assert_allclose(100.0 - t, heights.ravel(), atol=0.05)
    shifted = georeference(paths[3], origin)
    alone = georeference(paths[3])
    np.testing.assert_allclose(shifted.matrix[:2, 3], np.subtract(alone.centre, origin))
    np.testing.assert_array_equal(shifted.matrix[:3, :3], alone.matrix[:3, :3])
    assert shifted.centre == origin and not alone.matrix[:2, 3].any()


def test_geographic_tiles_are_measured_at_the_ground_origins_latitude(tmp_path):
    """Geographic tiles given one ground origin measure their degrees with the lengths of a
    degree there, so that their shared samples meet in metres too."""
    heights = np.zeros((9, 13), dtype=np.float32)
    step, corner = (0.01, 0.01), (10.0, 46.0)
    paths = write_tiles(tmp_path, heights, GEOGRAPHIC_POINT_KEYS, step, corner)
    origin = (10.05, 45.95)
    east, north = degree_lengths(origin[1])
    for path in paths:
        ground = georeference(path, origin)
        alone = georeference(path)
        lon, lat = alone.centre
        np.testing.assert_allclose(ground.matrix[:2, 3], [(lon - origin[0]) * east,
                                                          (lat - origin[1]) * north])
        half = np.diag(ground.matrix)[:2]
        rows, cols = 5, 7
        np.testing.assert_allclose(np.abs(half), [(cols - 1) / 2 * step[0] * east,
                                                  (rows - 1) / 2 * step[1] * north])
    # The last column of tile (0, 0) and the first of tile (0, 1): one longitude.
    left, right = georeference(paths[0], origin), georeference(paths[1], origin)
    assert left.matrix[0, 3] + left.matrix[0, 0] == pytest.approx(
        right.matrix[0, 3] - right.matrix[0, 0], abs=1e-6)


@pytest.mark.parametrize('origin, message', [
    ([1.0, 2.0, 0.0], r"'ground_origin' places a georeferenced GeoTIFF; set 'georeference'"),
])
def test_a_ground_origin_needs_a_georeference(origin, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict({'type': 'heightfield', 'data': mi.TensorXf(np.zeros((3, 3))),
                      'ground_origin': origin})


@pytest.mark.parametrize('origin, message', [
    (3.0, r"'ground_origin' must be a point, the CRS coordinates \(x, y\) of the world "
          r"origin; write <point name=\"ground_origin\""),
    ([1.0, 2.0, 5.0], r"'ground_origin' must be finite CRS coordinates \(x, y\) with z 0, "
                      r"got \(1, 2, 5\)"),
    ([float('nan'), 2.0, 0.0], r"'ground_origin' must be finite"),
])
def test_a_ground_origin_is_a_finite_point_on_the_ground(tmp_path, origin, message):
    path = write_tiles(tmp_path, np.zeros((5, 5), np.float32), POINT_KEYS, (1.0, 1.0),
                       (0.0, 0.0), 1, 1)[0]
    with pytest.raises(Exception, match=message):
        mi.load_dict({'type': 'heightfield', 'filename': str(path), 'georeference': True,
                      'ground_origin': origin})


def test_a_ground_origin_in_a_scene_file(tmp_path):
    path = write_tiles(tmp_path, np.arange(25, dtype=np.float32).reshape(5, 5), POINT_KEYS,
                       (10.0, 10.0), (1000.0, 2000.0), 1, 1)[0]
    (tmp_path / 'scene.xml').write_text(
        f'<scene version="3.0.0"><shape type="heightfield" id="field">'
        f'<string name="filename" value="{path}"/><boolean name="georeference" value="true"/>'
        f'<point name="ground_origin" x="1000" y="2000" z="0"/></shape></scene>')
    scene = mi.load_file(str(tmp_path / 'scene.xml'))
    box = scene.shapes()[0].bbox()
    # The first sample (north-west corner) at the origin, the grid east and south of it.
    np.testing.assert_allclose([box.min.x, box.max.x, box.min.y, box.max.y],
                               [0.0, 40.0, -40.0, 0.0], atol=1e-3)


def test_a_tile_far_from_its_ground_origins_latitude_is_flattened_with_a_warning(tmp_path):
    """A small tile measured with the lengths of a degree 16 degrees south of it: its rows
    lie that far from where its degrees are measured."""
    path = write_tiles(tmp_path, np.zeros((5, 5), np.float32), GEOGRAPHIC_POINT_KEYS,
                       (0.01, 0.01), (10.0, 46.0), 1, 1)[0]
    with logged_warnings() as warnings:
        georeference(path, (10.0, 45.99))
    assert warnings == []
    with logged_warnings() as warnings:
        georeference(path, (10.0, 30.0))
    assert len(warnings) == 1 and re.search(
        r"tile_0_0\.tif: georeference lays a raster whose rows lie up to 16 degrees of "
        r"latitude from its ground origin's \(30\) flat", warnings[0])


def test_fields_placed_by_ground_origins_in_two_crss_are_warned_of(tmp_path):
    """Tiles of one CRS given one origin load quietly; with a tile of another CRS among
    them (its origin then in other coordinates), the package's loader names both CRSs and
    their fields."""
    from mi_heightfield.loading import load_dict
    heights = np.zeros((5, 9), np.float32)
    projected = write_tiles(tmp_path, heights, POINT_KEYS, (10.0, 10.0), (1000.0, 2000.0),
                            1, 2)
    (tmp_path / 'geographic').mkdir()
    geographic = write_tiles(tmp_path / 'geographic', heights, GEOGRAPHIC_POINT_KEYS,
                             (0.01, 0.01), (10.0, 46.0), 1, 1)

    def tile(path, origin):
        return {'type': 'heightfield', 'filename': str(path), 'georeference': True,
                'ground_origin': [*origin, 0.0]}

    one_crs = {f'utm_{i}': tile(path, (1000.0, 2000.0)) for i, path in enumerate(projected)}
    with logged_warnings() as warnings:
        load_dict({'type': 'scene', **one_crs})
    assert not any('CRSs' in warning for warning in warnings)
    with logged_warnings() as warnings:
        load_dict({'type': 'scene', **one_crs, 'lonlat': tile(geographic[0], (10.0, 46.0))})
    mixed = [warning for warning in warnings if 'CRSs' in warning]
    assert len(mixed) == 1 and re.search(
        r"the fields placed by 'ground_origin' lie in 2 CRSs \(EPSG:32616: utm_0, utm_1; "
        r"EPSG:4326 \(degrees, here in metres\): lonlat\).*reproject", mixed[0])


def test_geotiff_tiles_that_do_not_share_border_samples_are_warned_of(tmp_path):
    """Two GeoTIFF tiles of 8 x 8 samples, the second's first column one pixel after the
    first's last (as DEM tiles of N x N pixels come): the package's loader warns of the
    crack between them."""
    from mi_heightfield.loading import load_dict
    heights = np.random.default_rng(1).uniform(10, 20, (8, 16)).astype(np.float32)
    shapes = {}
    for column in range(2):
        path = tmp_path / f'tile_{column}.tif'
        write_geotiff(path, POINT_KEYS, np.ascontiguousarray(heights[:, 8 * column:8 * column + 8]),
                      pixel_scale=(30.0, 30.0, 0.0),
                      tiepoint=(0.0, 0.0, 0.0, 1000.0 + 240.0 * column, 2000.0, 0.0))
        shapes[f'tile_{column}'] = {'type': 'heightfield', 'filename': str(path),
                                    'georeference': True, 'ground_origin': [1000.0, 2000.0, 0.0]}
    with logged_warnings() as warnings:
        load_dict({'type': 'scene', **shapes})
    cracked = [warning for warning in warnings if 'one cell apart' in warning]
    assert len(cracked) == 1 and re.search(
        r"1 pair of fields lie side by side one cell apart \(tile_0 and tile_1 \(30 apart\)\)"
        r".*gdalbuildvrt", cracked[0])


def test_georeferenced_tiles_without_a_ground_origin_are_warned_of_as_stacked(tmp_path):
    """Tiles georeferenced without a ground origin are each centred on the world origin: the
    loader warns, naming them; with one origin, or read as one field, it does not."""
    from mi_heightfield.loading import load_dict
    paths = write_tiles(tmp_path, np.zeros((5, 9), np.float32), POINT_KEYS, (10.0, 10.0),
                        (1000.0, 2000.0), 1, 2)

    def stacked(**extra):
        with logged_warnings() as warnings:
            load_dict({'type': 'scene', **{
                f'tile_{index}': {'type': 'heightfield', 'filename': str(path),
                                  'georeference': True, **extra}
                for index, path in enumerate(paths)}})
        return [warning for warning in warnings if 'on top of one another' in warning]

    warned = stacked()
    assert len(warned) == 1 and re.search(
        r"2 fields are georeferenced without a 'ground_origin' \(tile_0, tile_1\): each is "
        r"centred on the world origin", warned[0])
    assert stacked(ground_origin=[1000.0, 2000.0, 0.0]) == []
    with logged_warnings() as warnings:
        load_dict({'type': 'scene', 'dem': {'type': 'heightfield', 'georeference': True,
                                            'filename': str(tmp_path / 'tile_*.tif')}})
    assert not any('on top of one another' in warning for warning in warnings)


@pytest.mark.parametrize('keys, units', [
    ({4099: 9002}, 'foot'),                      # VerticalUnitsGeoKey
    ({4096: 6360}, 'US survey foot'),            # VerticalCSTypeGeoKey: NAVD88 height (ftUS)
    ({4096: 6360, 4099: 9001}, 'US survey foot'),  # the vertical CRS's, as GDAL reads it
    ({4096: 5703}, 'metre'),                     # NAVD88 height
    ({4096: 32767, 4099: 9003}, 'US survey foot'),  # a user-defined vertical CRS's key
    ({4096: 32767}, None), ({}, None),
])
def test_the_heights_unit_is_read_from_the_vertical_geokeys(tmp_path, keys, units):
    write_geotiff(tmp_path / 'dem.tif', {**POINT_KEYS, **keys}, pixel_scale=(10.0, 10.0, 0.0),
                  tiepoint=(0.0, 0.0, 0.0, 500000.0, 4000000.0, 0.0))
    ground = georeference(tmp_path / 'dem.tif')
    assert ground.height_units == units
    metres = {'foot': 0.3048, 'US survey foot': 1200 / 3937, 'metre': 1.0}.get(units)
    assert ground.true_relief_scale == (None if metres is None else pytest.approx(metres,
                                                                                rel=1e-15))


def test_heights_in_feet_over_metres_warn_without_a_scale_and_trace_draws_true_relief(
        tmp_path, capsys):
    path = tmp_path / 'feet.tif'
    write_geotiff(path, {**POINT_KEYS, 4096: 6360}, pixel_scale=(10.0, 10.0, 0.0),
                  tiepoint=(0.0, 0.0, 0.0, 500000.0, 4000000.0, 0.0))
    field = {'type': 'heightfield', 'filename': str(path), 'georeference': True}
    with logged_warnings() as warnings:
        mi.load_dict(field)
    assert len(warnings) == 1 and re.search(
        r"feet\.tif: its heights are in US survey foot and its ground in metre, so at scale 1 "
        r"its relief is drawn 3\.281x as high as it is; for the true relief give "
        r"scale=0\.30480061", warnings[0])
    with logged_warnings() as warnings:
        mi.load_dict({**field, 'scale': 2 * 1200 / 3937})  # an exaggeration of 2
    assert warnings == []
    assert cli.main(['trace', '--input', str(path), '--width', '16', '-o',
                     str(tmp_path / 'feet.png'), '--exaggeration', '2']) == 0
    out = capsys.readouterr().out
    assert 'metre in EPSG:32616, heights in US survey foot' in out
    scale = float(re.search(r'scale=([\d.]+)', out).group(1))
    assert scale == pytest.approx(2 * 1200 / 3937, rel=1e-7)  # float32
