"""GeoTIFF tiles read as one field: a ``filename`` pattern with ``georeference``."""

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield.loading import load_dict
from mi_heightfield.scene import SceneGeometry
from mi_heightfield.tile_checks import cracks

from conftest import logged_warnings
from test_geotiff import GEOGRAPHIC_POINT_KEYS, POINT_KEYS, write_geotiff, write_tiles

SPACING = 30.0  # metres between samples
CORNER = (1000.0, 2000.0)  # CRS coordinates of the first (north-west) sample


def write_blocks(folder, heights, rows=2, columns=3, skip=(), keys=POINT_KEYS, step=SPACING,
                 corner=CORNER):
    """``heights`` cut into ``rows x columns`` GeoTIFF tiles that do *not* share their border
    samples (as DEM tiles of N x N pixels come), but those in ``skip`` ((row, column)s),
    named ``block_{row}_{column}.tif``, the first sample at CRS coordinates ``corner``."""
    height, width = heights.shape[0] // rows, heights.shape[1] // columns
    for i in range(rows):
        for j in range(columns):
            if (i, j) in skip:
                continue
            write_geotiff(folder / f'block_{i}_{j}.tif', keys,
                          np.ascontiguousarray(heights[i * height:(i + 1) * height,
                                                       j * width:(j + 1) * width]),
                          pixel_scale=(step, step, 0.0),
                          tiepoint=(0.0, 0.0, 0.0, corner[0] + j * width * step,
                                    corner[1] - i * height * step, 0.0))


def mosaic(pattern, **params):
    return {'type': 'heightfield', 'filename': str(pattern), 'georeference': True,
            'leaf': 'triangles', **params}


def heights_of(rows=16, cols=24, seed=1):
    return np.random.default_rng(seed).uniform(10, 20, (rows, cols)).astype(np.float32)


def test_tiles_without_shared_borders_are_one_field_without_cracks(tmp_path):
    """2 x 3 tiles of 8 x 8 samples, each starting one pixel after its neighbour: one field
    whose samples are the whole raster's, where the tiles as fields of their own leave a
    crack; a vertical ray at every cell's centre, the cracks' too, meets the surface."""
    heights = heights_of()
    write_blocks(tmp_path, heights)
    scene = load_dict({'type': 'scene', 'dem': mosaic(tmp_path / 'block_*.tif',
                                                      leaf='bilinear')})
    field, = scene.shapes()
    np.testing.assert_array_equal(field.data.numpy(), heights)
    apart = load_dict({'type': 'scene', **{
        path.stem: {'type': 'heightfield', 'filename': str(path), 'georeference': True,
                    'ground_origin': [*CORNER, 0.0]} for path in sorted(tmp_path.glob('*.tif'))}})
    assert len(cracks(apart.shapes())) == 7  # 4 between columns, 3 between rows
    box = field.bbox()
    width, depth = (box.max.x - box.min.x) / 23, (box.max.y - box.min.y) / 15
    assert width == pytest.approx(SPACING) and depth == pytest.approx(SPACING)
    x, y = np.meshgrid(box.min.x + width * (np.arange(23) + 0.5),
                       box.min.y + depth * (np.arange(15) + 0.5))
    ray = mi.Ray3f(mi.Point3f(x.ravel(), y.ravel(), np.full(x.size, 100.0)),
                   mi.Vector3f(0, 0, -1))
    t = SceneGeometry(scene).ray_intersect_preliminary(ray).t.numpy()
    assert np.isfinite(t).all()
    # At a cell's centre the bilinear patch has its corners' mean height.
    rows_flipped = heights[::-1]  # row 0, the northern one, lies at the largest y
    centre = (rows_flipped[:-1, :-1] + rows_flipped[1:, 1:] + rows_flipped[:-1, 1:]
              + rows_flipped[1:, :-1]) / 4
    np.testing.assert_allclose(100.0 - t, centre.ravel(), rtol=0, atol=1e-4)


def test_tiles_that_share_their_borders_make_the_raster_they_were_cut_from(tmp_path):
    heights = heights_of(17, 25, seed=2)
    write_tiles(tmp_path, heights, POINT_KEYS, (SPACING, SPACING), CORNER, 2, 3)
    scene = load_dict({'type': 'scene', 'dem': mosaic(tmp_path / 'tile_*.tif')})
    np.testing.assert_array_equal(scene.shapes()[0].data.numpy(), heights)


def test_a_missing_tile_is_missing_samples(tmp_path):
    heights = heights_of()
    write_blocks(tmp_path, heights, skip={(1, 1)})
    with pytest.raises(Exception, match=r"block_\*\.tif: the tiles cover 320 of the 16 x 24 "
                                        r"samples of their mosaic's rectangle, and no tile "
                                        r"holds the other 64, first at \(row, col\) = \(8, 8\); "
                                        r"give the tiles missing.*nodata_fill='min'"):
        load_dict({'type': 'scene', 'dem': mosaic(tmp_path / 'block_*.tif')})
    scene = load_dict({'type': 'scene', 'dem': mosaic(tmp_path / 'block_*.tif',
                                                      nodata_fill='min')})
    data = scene.shapes()[0].data.numpy()
    held = np.ones(heights.shape, dtype=bool)
    held[8:, 8:16] = False
    np.testing.assert_array_equal(data[held], heights[held])
    assert np.all(data[~held] == heights[held].min())


def test_the_tiles_voids_are_filled_over_the_whole_mosaic(tmp_path):
    """A tile's voids are missing samples of the mosaic, as in the raster gdalbuildvrt and
    gdal_translate make of the tiles (``tests/test_gdal_agreement.py``): ``'nearest'`` fills
    a void at a tile's border from the tile beside it, and a later tile's void on a border it
    shares keeps the earlier tile's sample (before, each tile had filled its own voids from
    its own samples, over the earlier tile's)."""
    heights = heights_of()
    voided = heights.copy()
    voided[:8, 6:8] = np.nan  # the last two columns of block (0, 0), 8 x 8 samples
    write_blocks(tmp_path, voided)
    scene = load_dict({'type': 'scene', 'dem': mosaic(tmp_path / 'block_*.tif',
                                                      nodata_fill='nearest')})
    data = scene.shapes()[0].data.numpy()
    np.testing.assert_array_equal(data[:7, 7], heights[:7, 8])  # from block (0, 1)
    np.testing.assert_array_equal(data[:7, 6], heights[:7, 5])  # row 7: from below
    held = np.isfinite(voided)
    np.testing.assert_array_equal(data[held], heights[held])
    # 2 x 2 tiles sharing their borders; the later of the two that hold sample (3, 12), on
    # the column they share, has a void there
    shared = heights_of(17, 25, seed=2)
    voided = shared.copy()
    voided[3, 12] = np.nan
    for folder, values in (('tiles', shared), ('voided', voided)):
        (tmp_path / folder).mkdir()
        write_tiles(tmp_path / folder, values, POINT_KEYS, (SPACING, SPACING), CORNER, 2, 2)
    (tmp_path / 'voided' / 'tile_0_1.tif').replace(tmp_path / 'tiles' / 'tile_0_1.tif')
    scene = load_dict({'type': 'scene', 'dem': mosaic(tmp_path / 'tiles' / 'tile_*.tif',
                                                      nodata_fill='min')})
    np.testing.assert_array_equal(scene.shapes()[0].data.numpy(), shared)


def test_tiles_whose_voids_each_fills_step_and_are_read_as_one_field_instead(tmp_path):
    """Tiles cut from one raster (as ``gdal_retile.py -overlap 1`` cuts them) with a void on
    the border they share: loaded as fields of their own, each fills it with its own lowest
    sample, so their border steps, and the warning names the mosaic as a fix; read as one
    field, the void is filled once, with the lowest sample of all."""
    heights = heights_of(17, 25, seed=4)
    voided = heights.copy()
    voided[5:8, 11:14] = np.nan  # across column 12, which tiles 0_0 and 0_1 share
    write_tiles(tmp_path, voided, POINT_KEYS, (SPACING, SPACING), CORNER, 2, 2)
    with logged_warnings() as warnings:
        scene = load_dict({'type': 'scene', **{
            path.stem: {'type': 'heightfield', 'filename': str(path), 'georeference': True,
                        'ground_origin': [*CORNER, 0.0], 'nodata_fill': 'min'}
            for path in sorted(tmp_path.glob('tile_*.tif'))}})
        SceneGeometry(scene)
    assert any('tile_0_0 and tile_0_1' in text and "filename='tiles/*.tif'" in text
               for text in warnings), warnings
    with logged_warnings() as warnings:
        scene = load_dict({'type': 'scene', 'dem': mosaic(tmp_path / 'tile_*.tif',
                                                          nodata_fill='min')})
    assert not any('steps' in text for text in warnings)
    data = scene.shapes()[0].data.numpy()
    held = np.isfinite(voided)
    np.testing.assert_array_equal(data[held], heights[held])
    assert np.all(data[~held] == heights[held].min())  # the lowest of all tiles' samples


def test_a_scene_file_names_its_tiles_relative_to_itself(tmp_path):
    heights = heights_of()
    (tmp_path / 'tiles').mkdir()
    write_blocks(tmp_path / 'tiles', heights)
    (tmp_path / 'scene.xml').write_text(
        '<scene version="3.0.0"><shape type="heightfield" id="dem">'
        '<string name="filename" value="tiles/block_*.tif"/>'
        '<boolean name="georeference" value="true"/>'
        f'<point name="ground_origin" x="{CORNER[0]}" y="{CORNER[1]}" z="0"/></shape></scene>')
    field, = mi.load_file(str(tmp_path / 'scene.xml')).shapes()
    np.testing.assert_array_equal(field.data.numpy(), heights)
    box = field.bbox()  # the first sample at the origin, the raster east and south of it
    np.testing.assert_allclose([box.min.x, box.max.x, box.min.y, box.max.y],
                               [0.0, 23 * SPACING, -15 * SPACING, 0.0], atol=1e-3)


@pytest.mark.parametrize('problem, message', [
    ('crs', r"block_1_1\.tif: its CRS is EPSG:4326.*EPSG:32616; the tiles of a mosaic share "
            r"one: reproject them"),
    ('pixel', r"block_1_1\.tif: its pixels are 15\.0 x -15\.0.*share a pixel size"),
    ('units', r"block_1_1\.tif: its heights are in US survey foot, block_0_0\.tif's in metre; "
              r"the tiles of a mosaic share a unit of height: convert them"),
    ('lattice', r"block_1_1\.tif: its first sample lies 8\.5 columns and 8 rows from "
                r"block_0_0\.tif's, off the lattice"),
    ('none', r"matches no file; give the tiles' folder"),
    ('other', r"also matches notes\.txt; narrow it to the \.tif or \.hgt files"),
    ('plain', r"a 'filename' pattern names GeoTIFF or SRTM tiles.*set 'georeference' to true"),
])
def test_tiles_that_do_not_make_one_raster_are_refused(tmp_path, problem, message):
    heights = heights_of()
    write_blocks(tmp_path, heights)
    odd = tmp_path / 'block_1_1.tif'
    tile = np.ascontiguousarray(heights[8:, 8:16])
    if problem == 'crs':
        write_geotiff(odd, GEOGRAPHIC_POINT_KEYS, tile, pixel_scale=(0.01, 0.01, 0.0),
                      tiepoint=(0.0, 0.0, 0.0, 10.0, 46.0, 0.0))
    elif problem == 'pixel':
        write_geotiff(odd, POINT_KEYS, tile, pixel_scale=(SPACING / 2, SPACING / 2, 0.0),
                      tiepoint=(0.0, 0.0, 0.0, CORNER[0] + 8 * SPACING, CORNER[1] - 8 * SPACING,
                                0.0))
    elif problem == 'units':  # NAVD88 height (ftUS) beside NAVD88 height
        write_blocks(tmp_path, heights, keys={**POINT_KEYS, 4096: 5703})
        write_geotiff(odd, {**POINT_KEYS, 4096: 6360}, tile, pixel_scale=(SPACING, SPACING, 0.0),
                      tiepoint=(0.0, 0.0, 0.0, CORNER[0] + 8 * SPACING, CORNER[1] - 8 * SPACING,
                                0.0))
    elif problem == 'lattice':
        write_geotiff(odd, POINT_KEYS, tile, pixel_scale=(SPACING, SPACING, 0.0),
                      tiepoint=(0.0, 0.0, 0.0, CORNER[0] + 8.5 * SPACING,
                                CORNER[1] - 8 * SPACING, 0.0))
    elif problem == 'other':
        (tmp_path / 'notes.txt').write_text('not a tile')
    pattern = tmp_path / ('nothing_*.tif' if problem == 'none' else
                          '*' if problem == 'other' else 'block_*.tif')
    params = {'georeference': False} if problem == 'plain' else {}
    with pytest.raises(Exception, match=message):
        load_dict({'type': 'scene', 'dem': mosaic(pattern, **params)})


def test_the_trace_command_previews_tiles_as_one_field(tmp_path, capsys):
    from mi_heightfield import cli
    write_blocks(tmp_path, heights_of())
    output = tmp_path / 'tiles.png'
    assert cli.main(['trace', '--input', str(tmp_path / 'block_*.tif'), '--width', '48',
                     '-o', str(output)]) == 0
    assert output.stat().st_size > 1000
    # the default exaggeration of 3, as for one file (tiles had been drawn at scale 1)
    assert 'HeightField[16x24 samples, scale=3.0,' in capsys.readouterr().out


def test_geographic_tiles_make_one_field_measured_at_its_centre(tmp_path):
    """2 x 3 tiles of 0.01° pixels: one field whose size is its samples' span in metres,
    with the lengths of a degree at the mosaic's centre."""
    from mi_heightfield.geotiff import degree_lengths
    heights = heights_of()
    write_blocks(tmp_path, heights, keys=GEOGRAPHIC_POINT_KEYS, step=0.01, corner=(10.0, 46.0))
    field, = load_dict({'type': 'scene', 'dem': mosaic(tmp_path / 'block_*.tif')}).shapes()
    np.testing.assert_array_equal(field.data.numpy(), heights)
    box = field.bbox()
    centre_latitude = 46.0 - 0.01 * 15 / 2
    east, north = degree_lengths(centre_latitude)
    np.testing.assert_allclose([box.max.x - box.min.x, box.max.y - box.min.y],
                               [23 * 0.01 * east, 15 * 0.01 * north], rtol=1e-5)
