"""The example scenes in ``scenes/``: they render, their inputs regenerate exactly, and
their textures line up with the height samples."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import mi_heightfield  # noqa: F401  (variant, plugins)
import drjit as dr
import mitsuba as mi
from mi_heightfield import HeightField

SCENES = Path(__file__).resolve().parent.parent / 'scenes'
XML_SCENES = ('terrain', 'water', 'room', 'textured', 'lava', 'dem_tiles')
INPUTS = ('jacksboro.exr', 'jacksboro_color.png', 'jacksboro_glow.exr', 'waves.exr',
          'seafloor.exr', 'seafloor_color.png', 'room_floor.exr',
          *(f'jacksboro_tile_{row}_{col}.tif' for row in range(2) for col in range(2)))


def make_inputs():
    spec = importlib.util.spec_from_file_location('make_inputs', SCENES / 'make_inputs.py')
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def pixels(path):
    """A file's samples as a NumPy array, as Mitsuba reads it (no conversion)."""
    return np.array(mi.Bitmap(str(path)))


def linear_rgb(path):
    """An 8-bit sRGB image as linear float RGB, as the bitmap texture stores it."""
    bitmap = mi.Bitmap(str(path)).convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.Float32,
                                          srgb_gamma=False)
    return np.array(bitmap)


def fields(scene):
    return [shape for shape in scene.shapes() if isinstance(shape, HeightField)]


@pytest.mark.parametrize('name', XML_SCENES)
def test_scene_renders(name):
    scene = mi.load_file(str(SCENES / f'{name}.xml'), spp=4, resx=64, resy=48)
    assert fields(scene), f'{name}.xml has no height field'
    assert type(scene.integrator()).__name__ == 'HeightFieldPathIntegrator'
    image = np.array(mi.render(scene))
    assert image.shape == (48, 64, 3)
    assert np.isfinite(image).all(), f'{np.count_nonzero(~np.isfinite(image))} bad values'
    assert image.min() >= 0
    # Lit and exposed for an 8-bit image: neither black nor blown out, and not one flat
    # colour (the frame is filled with content).
    assert 0.03 < image.mean() < 0.8
    assert np.median(image) < 1
    assert image.mean(axis=2).std() > 0.01


@pytest.mark.parametrize('name', XML_SCENES)
def test_scene_defaults(name):
    text = (SCENES / f'{name}.xml').read_text()
    for default in ('<default name="spp" value="64"/>', '<default name="resx" value="640"/>',
                    '<default name="resy" value="480"/>'):
        assert default in text
    scene = mi.load_file(str(SCENES / f'{name}.xml'))
    assert tuple(scene.sensors()[0].film().size()) == (640, 480)
    assert scene.sensors()[0].sampler().sample_count() == 64


def test_inputs_regenerate_exactly(tmp_path):
    written = make_inputs().make_all(tmp_path)
    assert sorted(p.name for p in written) == sorted(INPUTS)
    total = 0
    for name in INPUTS:
        committed, fresh = SCENES / name, tmp_path / name
        assert committed.exists(), f'scenes/{name} is missing: run python scenes/make_inputs.py'
        size = committed.stat().st_size
        assert size < 1024 * 1024, f'{name} is {size} bytes'
        total += size
        if name.endswith('.tif'):  # GeoTIFF tiles: their tags too
            assert committed.read_bytes() == fresh.read_bytes(), \
                f'scenes/{name} differs from what make_inputs.py writes'
            continue
        a, b = pixels(committed), pixels(fresh)
        assert a.dtype == b.dtype and a.shape == b.shape, name
        assert np.array_equal(a, b), f'scenes/{name} differs from what make_inputs.py writes'
    assert total < 3 * 1024 * 1024


def test_the_dem_tiles_scene_reads_the_dem_from_its_tiles_where_terrain_places_it():
    """dem_tiles.xml's field, read from the DEM's four GeoTIFF tiles by their
    georeferencing, holds the DEM's samples, and lies where terrain.xml places the DEM by hand, to half a
    pixel at its edges: terrain.xml spreads the samples over the pixels' whole extent
    (jacksboro_extent), the georeference between the outer pixels' centres."""
    tiles, = fields(mi.load_file(str(SCENES / 'dem_tiles.xml')))
    whole, = fields(mi.load_file(str(SCENES / 'terrain.xml')))
    np.testing.assert_array_equal(tiles.data.numpy(), whole.data.numpy())
    half_pixel = 0.5 * 3 / 3600 * 111.2  # km: 3 arc-seconds of latitude, halved
    for side in ('min', 'max'):
        mine, theirs = np.array(getattr(tiles.bbox(), side)), np.array(getattr(whole.bbox(), side))
        assert np.all(np.abs(mine - theirs)[:2] < half_pixel)
        assert np.all(np.abs(mine[:2]) < np.abs(theirs[:2]))  # between the pixels' centres
        assert mine[2] == pytest.approx(theirs[2], abs=1e-6)


MAKE_INPUTS_WITH_ONE_THREAD = """
import importlib.util, sys
import drjit as dr
dr.set_thread_count(1)  # as Dr.Jit's pool is in a process allowed one core
spec = importlib.util.spec_from_file_location('make_inputs', sys.argv[1])
module = importlib.util.module_from_spec(spec)
spec.loader.exec_module(module)
print(len(module.make_all(sys.argv[2])))
"""


def test_inputs_are_made_with_one_dr_jit_thread(tmp_path):
    # Mitsuba's OpenEXR writes never returned: the script hung on its first file.
    result = subprocess.run([sys.executable, '-c', MAKE_INPUTS_WITH_ONE_THREAD,
                             str(SCENES / 'make_inputs.py'), str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == str(len(INPUTS)), result.stderr


def test_input_contents():
    from mi_heightfield import terrain
    dem = terrain.jacksboro_dem()
    heights = pixels(SCENES / 'jacksboro.exr')
    assert heights.dtype == np.float32 and heights.shape == dem.shape
    assert np.array_equal(heights, dem.astype(np.float32))           # metres, unchanged
    colors = pixels(SCENES / 'jacksboro_color.png')
    assert colors.dtype == np.uint8 and colors.shape == dem.shape + (3,)
    waves = pixels(SCENES / 'waves.exr')
    assert waves.shape == (257, 257) and abs(float(waves.mean())) < 1e-3
    assert np.array_equal(waves[0], waves[-1]) and np.array_equal(waves[:, 0], waves[:, -1])
    assert 0.25 < 4 * waves.std() < 0.45                              # metres
    floor = pixels(SCENES / 'seafloor.exr')
    assert floor.shape == (257, 257) and floor.max() < waves.min()    # always under water
    assert pixels(SCENES / 'seafloor_color.png').shape == (257, 257, 3)


def sample_positions(rows, cols, count=24, seed=5):
    rng = np.random.default_rng(seed)
    rc = [(0, 0), (0, cols - 1), (rows - 1, 0), (rows - 1, cols - 1), (rows // 2, cols // 3)]
    rc += list(zip(rng.integers(0, rows, count).tolist(), rng.integers(0, cols, count).tolist()))
    return np.array(rc)


def surface_at_samples(field, heights, rc):
    """The surface interactions of vertical rays from above ``field`` over samples ``rc``."""
    rows, cols = heights.shape
    r, c = rc[:, 0].astype(np.float64), rc[:, 1].astype(np.float64)
    # Nudged 1e-4 of a cell towards the middle, so rays over the border still hit.
    x = np.clip(-1 + 2 * c / (cols - 1), -1 + 2e-4 / cols, 1 - 2e-4 / cols)
    y = np.clip(-1 + 2 * r / (rows - 1), -1 + 2e-4 / rows, 1 - 2e-4 / rows)
    matrix = np.array(mi.traverse(field)['to_world'].matrix, dtype=np.float64)
    top = float(field.bbox().max.z) + 1.0
    world = np.stack([x, y, np.zeros_like(x), np.ones_like(x)], 0)
    world = (matrix @ world)[:3]
    ray = mi.Ray3f(o=mi.Point3f(world[0], world[1], np.full_like(x, top)),
                   d=mi.Vector3f(0, 0, -1))
    pi = field.ray_intersect_preliminary(ray)
    si = field.compute_surface_interaction(ray, pi)
    assert np.isfinite(np.array(pi.t)).all(), 'a vertical ray missed the field'
    uv = np.array(si.uv)
    assert np.allclose(uv[0], c / (cols - 1), atol=1e-5)
    assert np.allclose(uv[1], r / (rows - 1), atol=1e-5)
    return si


def colors_at_samples(field, heights, rc):
    """Reflectance of ``field``'s BSDF where vertical rays hit it over samples ``rc``."""
    return np.array(field.bsdf().eval_diffuse_reflectance(surface_at_samples(field, heights,
                                                                             rc))).T


@pytest.mark.parametrize('scene_name, height_file, color_file', [
    ('textured', 'jacksboro.exr', 'jacksboro_color.png'),
    ('water', 'seafloor.exr', 'seafloor_color.png'),
])
def test_texture_lines_up_with_samples(scene_name, height_file, color_file):
    scene = mi.load_file(str(SCENES / f'{scene_name}.xml'), spp=1, resx=8, resy=6)
    heights = pixels(SCENES / height_file)
    textured = [f for f in fields(scene)
                if mi.has_flag(f.bsdf().flags(), mi.BSDFFlags.DiffuseReflection)]
    assert len(textured) == 1
    assert np.array_equal(np.array(mi.traverse(textured[0])['data']), heights)
    rgb = linear_rgb(SCENES / color_file)
    assert rgb.shape[:2] == heights.shape
    rc = sample_positions(*heights.shape)
    got = colors_at_samples(textured[0], heights, rc)
    expected = rgb[rc[:, 0], rc[:, 1]]
    np.testing.assert_allclose(got, expected, atol=2e-3)
    # The check can fail: the vertically flipped image does not match.
    flipped = rgb[heights.shape[0] - 1 - rc[:, 0], rc[:, 1]]
    assert np.abs(got - flipped).max() > 0.05


def test_the_lava_glows_on_its_samples_and_lights_the_terrain():
    """lava.xml's radiance bitmap lies on the DEM's samples as its colour map does (one
    pixel per sample), and the glowing field lights the terrain around the lava."""
    scene = mi.load_file(str(SCENES / 'lava.xml'), spp=16, resx=64, resy=48)
    heights = pixels(SCENES / 'jacksboro.exr')
    glow = pixels(SCENES / 'jacksboro_glow.exr')
    assert glow.shape == heights.shape + (3,) and 0.05 < (glow[..., 0] > 0).mean() < 0.15
    field, = fields(scene)
    rc = sample_positions(*heights.shape, count=200)
    rc = rc[glow[rc[:, 0], rc[:, 1], 0] > 0.5]  # glowing samples, away from the lava's edge
    assert len(rc) >= 3
    emitted = np.array(field.emitter().eval(surface_at_samples(field, heights, rc))).T
    np.testing.assert_allclose(emitted, glow[rc[:, 0], rc[:, 1]], rtol=2e-3, atol=1e-3)
    params = mi.traverse(scene)
    lit = np.array(mi.render(scene, seed=1))
    params['ground.emitter.radiance.data'] = dr.zeros(mi.TensorXf, glow.shape)
    params.update()
    dark = np.array(mi.render(scene, seed=1))
    # Where no lava is seen, the terrain is brighter for its light.
    unlit = lit.mean(axis=2) < 0.5
    assert lit[unlit].mean() > 1.2 * dark[unlit].mean()
