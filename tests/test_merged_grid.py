"""Tiles of one lattice traced as one merged field (mi_heightfield.merged_grid): when they
merge, that their samples stay one copy, and that the answers are the tiles' own to
rounding."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
import drjit as dr
import mitsuba as mi

from mi_heightfield import tensor
from mi_heightfield.bench.tiles import edges_by_size
from mi_heightfield.leaf import CELL_SLACK
from mi_heightfield.merged_grid import PLACEMENT_ROUNDING
from mi_heightfield.scene import SceneGeometry
from mi_heightfield.terrain import fbm

from conftest import camera_rays, launched_kernels, long_run_scale
from test_field_table import (answers_one_by_one, tiled_scene, tiles_of, walked_tiles_of,
                              water_over_tiles)

VIEW = ([1.4, -1.6, 1.2], [0, 0, 0])


def geometry_of(shapes):
    return SceneGeometry(mi.load_dict({'type': 'scene', **shapes}))


def whole_field(heights, **params):
    """``heights`` as one field over [-1, 1]^2, as :func:`tiles_of` cuts them."""
    return {'type': 'heightfield', 'normals': 'flat', 'data': tensor(heights), **params}


def by_size(n, cells):
    """:func:`bench.tiles.edges_by_size` of a grid of ``n`` samples along an axis: ``k + 1``
    sample indices for :func:`tiles_of`."""
    return edges_by_size(n - 1, cells)


# Tiles of 16, 9 and 17 cells, of 16 but 8 or 20 in the last row and column, of 12 but 1.
@pytest.mark.parametrize('n, k, edges', [(65, 4, None), (37, 4, None), (52, 3, None),
                                         (41, 3, by_size(41, 16)), (53, 3, [0, 16, 32, 52]),
                                         (38, 4, by_size(38, 12))])
def test_tiles_of_one_lattice_merge_and_the_merged_grid_reads_their_samples(n, k, edges):
    heights = fbm(n, n, seed=3, amplitude=0.5)
    shapes = tiles_of(heights, k, edges)
    geometry = geometry_of(shapes)
    table, = geometry.tables
    merged = table.merged
    assert merged is not None
    whole = mi.load_dict(whole_field(heights)).mipmap
    for mine, theirs in ((merged.maxima, whole.maxima), (merged.minima, whole.minima)):
        np.testing.assert_array_equal(mine.numpy(), theirs.numpy())
    samples = table.samples.numpy()
    for field in table.fields:
        assert np.shares_memory(field.mipmap.samples.numpy(), samples)
    # The tiles read the heights they were given, and their own queries still work.
    for name, shape in shapes.items():
        field, = (f for f in table.fields if f.id() == name)
        np.testing.assert_array_equal(field.data.numpy(), shape['data'].numpy())
        np.testing.assert_array_equal(field.mipmap.heights.numpy(), shape['data'].numpy().ravel())
    # The merged grid adds its levels alone: the unsplit field's, without its samples.
    assert merged.nbytes == whole.nbytes - 4 * dr.width(whole.samples)


@pytest.mark.parametrize('leaf, edges', [('bilinear', None), ('triangles', None),
                                         ('bilinear', by_size(65, 15))])
def test_a_merged_grid_answers_as_the_whole_field_and_its_tiles_to_rounding(leaf, edges):
    """Nearest hits, shadow tests and surface interactions of 4 x 4 merged tiles (and of 5
    x 5 of 15 cells but 4 in the last row and column) against the unsplit field and against
    the tiles traced one by one: the same hits to rounding, each on the tile (and its cell)
    that holds the point."""
    heights = fbm(65, 65, seed=3, amplitude=0.5)
    geometry = geometry_of(tiles_of(heights, 4 if edges is None else len(edges) - 1, edges,
                                    leaf=leaf))
    assert geometry.tables[0].merged is not None
    whole = mi.load_dict(whole_field(heights, leaf=leaf))
    # (from above, where the last row's and column's narrow tiles are all in view)
    ray = camera_rays(*(VIEW if edges is None else ([0.4, -0.5, 3.5], [0, 0, 0])), 128)
    pi = geometry.ray_intersect_preliminary(ray)
    t = pi.t.numpy()
    for expected in (whole.ray_intersect_preliminary(ray).t.numpy(),
                     answers_one_by_one(geometry, ray, any_hit=False)):
        assert np.mean(np.isfinite(t) == np.isfinite(expected)) > 0.9995
        both = np.isfinite(t) & np.isfinite(expected)
        assert both.mean() > 0.5
        np.testing.assert_allclose(t[both], expected[both], rtol=1e-5)
    assert np.mean(geometry.ray_test(ray).numpy() == whole.ray_test(ray).numpy()) > 0.9995
    si = geometry.surface_interaction(ray, pi)
    reference = whole.compute_surface_interaction(ray, whole.ray_intersect_preliminary(ray))
    hit = np.isfinite(t) & np.isfinite(reference.t.numpy())
    np.testing.assert_allclose(si.p.numpy()[:, hit], reference.p.numpy()[:, hit], atol=1e-5)
    assert np.mean(np.abs(si.n.numpy()[:, hit] - reference.n.numpy()[:, hit]).max(axis=0)
                   < 1e-4) > 0.999
    # Each hit lies on its tile, in the tile's own uv.
    uv = si.uv.numpy()
    assert uv[:, hit].min() >= 0 and uv[:, hit].max() <= 1
    for field in geometry.fields:
        mask = (pi.shape == mi.ShapePtr(field)).numpy() & hit
        box = field.exact_bbox()
        p = si.p.numpy()[:, mask]
        assert mask.any()
        assert np.all(p[0] >= box.min[0] - 1e-5) and np.all(p[0] <= box.max[0] + 1e-5)
        assert np.all(p[1] >= box.min[1] - 1e-5) and np.all(p[1] <= box.max[1] + 1e-5)
        theirs = field.compute_surface_interaction(ray, pi)
        np.testing.assert_array_equal(si.p.numpy()[:, mask], theirs.p.numpy()[:, mask])


def test_rays_along_the_seams_and_from_every_side_find_no_crack():
    """Vertical rays exactly on the tiles' shared borders and corners, level rays along
    them and rays from under the surface: every vertical ray hits, as on the whole field."""
    heights = fbm(49, 49, seed=11, amplitude=0.4)  # 3 x 3 tiles of 16 cells
    geometry = geometry_of(tiles_of(heights, 3))
    assert geometry.tables[0].merged is not None
    whole = mi.load_dict(whole_field(heights))
    seams = np.linspace(-1, 1, 4)
    x, y = np.meshgrid(np.concatenate([seams, np.linspace(-1, 1, 97)]), seams)
    x, y = np.concatenate([x.ravel(), y.ravel()]), np.concatenate([y.ravel(), x.ravel()])
    down = mi.Ray3f(mi.Point3f(x, y, np.full_like(x, 2.0)), mi.Vector3f(0, 0, -1))
    up = mi.Ray3f(mi.Point3f(x, y, np.full_like(x, -2.0)), mi.Vector3f(0, 0, 1))
    inside = (np.abs(x) < 1) & (np.abs(y) < 1)
    for ray in (down, up):
        t = geometry.ray_intersect_preliminary(ray).t.numpy()
        expected = whole.ray_intersect_preliminary(ray).t.numpy()
        assert np.isfinite(t[inside]).all()
        np.testing.assert_allclose(t[inside], expected[inside], rtol=1e-6)
        assert geometry.ray_test(ray).numpy()[inside].all()
    rng = np.random.default_rng(4)
    level = mi.Ray3f(mi.Point3f(np.full(200, -1.5), rng.choice(seams, 200),
                                rng.uniform(-0.3, 0.5, 200)), mi.Vector3f(1, 0, 0))
    np.testing.assert_array_equal(geometry.ray_test(level).numpy(),
                                  whole.ray_test(level).numpy())


def shifted(shape, dx):
    """``shape`` moved by ``dx`` world units along x."""
    return {**shape, 'to_world': mi.ScalarTransform4f().translate([dx, 0, 0]) @ shape['to_world']}


@pytest.mark.parametrize('change', ['a tile of another size',
                                    'tiles of two sizes before the last',
                                    'a border given differently',
                                    'a tile of another scale', 'a tile off the lattice',
                                    'a tile missing', 'level of detail in some tiles',
                                    'tiles too far out for their cells'])
def test_tiles_that_are_not_one_lattice_are_walked_tile_by_tile(change):
    """Tiles merge only where they are one field cut apart; otherwise the table walks them,
    with the answers of the tiles one by one, bit for bit."""
    heights = fbm(33, 33, seed=5, amplitude=0.5)
    shapes = tiles_of(heights, 4)
    if change == 'a tile of another size':  # the same surface, its cells halved
        shapes = walked_tiles_of(heights, 4)
    elif change == 'tiles of two sizes before the last':
        shapes = tiles_of(heights, 4, [0, 8, 20, 28, 32])
    elif change == 'a border given differently':
        data = shapes['tile_00']['data'].numpy().copy()
        data[:, -1] += 1e-3
        shapes['tile_00']['data'] = mi.TensorXf(data)
    elif change == 'a tile of another scale':
        shapes['tile_00']['scale'] = 1.0001
    elif change == 'a tile off the lattice':
        shapes['tile_00'] = shifted(shapes['tile_00'], 1e-3)
    elif change == 'a tile missing':
        del shapes['tile_12']
    elif change == 'level of detail in some tiles':
        shapes['tile_00']['lod_angle'] = 0.01
    elif change == 'tiles too far out for their cells':  # float32 placements: 2 cells' rounding
        shapes = {name: shifted(shape, 1e5) for name, shape in shapes.items()}
    geometry = geometry_of(shapes)
    table, = geometry.tables
    assert table.merged is None
    ray = camera_rays(*VIEW, 64)
    for any_hit in (False, True):
        mine = (geometry.ray_test(ray) if any_hit
                else geometry.ray_intersect_preliminary(ray).t).numpy()
        np.testing.assert_array_equal(mine, answers_one_by_one(geometry, ray, any_hit))


def test_tiles_with_one_level_of_detail_merge_and_answer_as_the_whole_field():
    heights = fbm(65, 65, seed=3, amplitude=0.5)
    geometry = geometry_of(tiles_of(heights, 4, lod_angle=0.05))
    assert geometry.tables[0].merged is not None
    whole = mi.load_dict(whole_field(heights, lod_angle=0.05))
    exact = mi.load_dict(whole_field(heights))
    ray = camera_rays(*VIEW, 96)
    t = geometry.ray_intersect_preliminary(ray).t.numpy()
    expected = whole.ray_intersect_preliminary(ray).t.numpy()
    both = np.isfinite(t) & np.isfinite(expected)
    assert np.mean(np.isfinite(t) == np.isfinite(expected)) > 0.999 and both.mean() > 0.5
    assert np.mean(np.abs(t[both] - expected[both]) <= 1e-5 * expected[both]) > 0.999
    exact_t = exact.ray_intersect_preliminary(ray).t.numpy()
    assert np.mean(t[both] != exact_t[both]) > 0.1  # the coarse hits are really there


def test_an_updated_tile_merges_anew_with_the_same_kernels():
    """An update of a tile's heights makes a new merged grid, which holds the new heights
    and launches the kernels of the render before; an update to another size leaves the
    tiles to the walk. Each render is the one of a scene loaded so."""
    heights = fbm(65, 65, seed=3, amplitude=0.5)
    scene = tiled_scene(heights, k=4)
    params = mi.traverse(scene)
    images = []

    def render():
        images.append(np.array(mi.render(scene, spp=2)))
    before = launched_kernels(render)
    first, = scene.integrator()._analysis.field_tables()
    assert first.merged is not None
    new_tile = fbm(17, 17, seed=8, amplitude=0.6)
    new_tile[:, 0], new_tile[0, :] = heights[16:33, 16], heights[16, 16:33]  # its borders
    new_tile[:, -1], new_tile[-1, :] = heights[16:33, 32], heights[32, 16:33]
    params['tile_11.data'] = tensor(new_tile)
    params.update()
    assert launched_kernels(render) == before
    renewed, = scene.integrator()._analysis.field_tables()
    assert renewed is not first and renewed.merged is not None
    expected = heights.copy()
    expected[16:33, 16:33] = new_tile
    np.testing.assert_array_equal(renewed.merged.maxima.numpy(),
                                  mi.load_dict(whole_field(expected)).mipmap.maxima.numpy())
    reloaded = tiled_scene(expected, k=4)
    np.testing.assert_array_equal(images[-1], np.array(mi.render(reloaded, spp=2)))
    assert np.abs(images[-1] - images[0]).mean() > 1e-4
    params['tile_11.data'] = tensor(fbm(21, 21, seed=9, amplitude=0.5))
    params.update()
    render()
    walked, = scene.integrator()._analysis.field_tables()
    assert walked.merged is None and walked.grid is not None


def test_a_merged_grid_renders_as_the_whole_field():
    """A path-traced frame of 4 x 4 merged tiles against the unsplit field's: the same
    image but for the paths that rounding sends elsewhere (3% of the pixels' values)."""
    heights = fbm(65, 65, seed=3, amplitude=0.5)
    scene = tiled_scene(heights, k=4)
    image = np.array(mi.render(scene, spp=8))
    assert scene.integrator()._analysis.field_tables()[0].merged is not None
    one = tiled_scene(heights, k=1)
    reference = np.array(mi.render(one, spp=8))
    assert image.mean() > 0.05
    assert np.mean(image != reference) < 0.1
    assert np.abs(image - reference).mean() < 1e-3 * reference.mean()


def test_merged_tiles_under_a_water_surface_answer_as_the_fields_one_by_one():
    """The water over the tiles is traced beside the merged grid, and first: the hits on
    either are those of the fields one by one, to rounding."""
    heights = fbm(65, 65, seed=9, amplitude=0.5)
    geometry = SceneGeometry(mi.load_dict(water_over_tiles(heights, 4, 'bilinear', tiles_of)))
    table, = geometry.tables
    assert table.merged is not None and [f.id() for f in geometry.loose_fields] == ['water']
    ray = camera_rays(*VIEW, 96)
    pi = geometry.ray_intersect_preliminary(ray)
    t, expected = pi.t.numpy(), answers_one_by_one(geometry, ray, any_hit=False)
    assert np.mean(np.isfinite(t) == np.isfinite(expected)) > 0.9995
    both = np.isfinite(t) & np.isfinite(expected)
    np.testing.assert_allclose(t[both], expected[both], rtol=1e-5)
    on_water = (pi.shape == mi.ShapePtr(geometry.loose_fields[0])).numpy()
    assert 0.1 < on_water.mean() < 0.9
    assert np.mean(geometry.ray_test(ray).numpy()
                   == answers_one_by_one(geometry, ray, any_hit=True)) > 0.9995


@settings(max_examples=8 * long_run_scale(), deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(columns=st.integers(2, 5), rows=st.integers(2, 5), cells=st.integers(1, 19),
       last=st.tuples(st.integers(1, 23), st.integers(1, 23)),
       seed=st.integers(0, 2 ** 16), magnitude=st.sampled_from([1e-3, 1.0, 1e4]),
       far=st.booleans(), leaf=st.sampled_from(['bilinear', 'triangles']))
def test_merged_tiles_of_random_sizes_answer_as_the_whole_field(columns, rows, cells, last,
                                                                seed, magnitude, far, leaf):
    """``columns x rows`` tiles of ``cells`` cells each (down to one), the last column's and
    row's of ``last`` cells, of one field at a world scale from 1e-3 to 1e4, near the origin
    or far from it, some with a negative height scale: they merge, and rays from above,
    below and inside, on the seams and corners, level ones and ones along the axes find the
    whole field's hits to rounding, and its shadow tests."""
    if columns * rows < 4:
        return
    rng = np.random.default_rng(seed)
    edges = [np.array([*range(0, (count - 1) * cells + 1, cells), (count - 1) * cells + rest])
             for count, rest in zip((columns, rows), last)]
    size = np.array([edges[0][-1], edges[1][-1]])  # the field's cells
    heights = fbm(size[1] + 1, size[0] + 1, seed=seed, amplitude=0.5)
    # Far: 50 to 250 field widths out (float32 placements round to 1e-3 cells there).
    offset = np.array([30, -20, 10]) * magnitude * max(columns, rows) if far else np.zeros(3)
    half = size * 0.3 * magnitude / cells  # world half-extent of the field
    scale = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 2.0)) * magnitude
    shapes = {}
    for i in range(columns):
        for j in range(rows):
            lo, hi = (np.array([edges[0][i + step], edges[1][j + step]]) for step in (0, 1))
            to_world = (mi.ScalarTransform4f()
                        .translate([*(offset[:2] - half + half * (lo + hi) / size), offset[2]])
                        .scale([*(half * (hi - lo) / size), 1]))
            shapes[f'tile_{i}_{j}'] = whole_field(heights[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1],
                                                  leaf=leaf, scale=scale, to_world=to_world)
    geometry = geometry_of(shapes)
    table, = geometry.tables
    assert table.merged is not None
    whole = mi.load_dict(whole_field(
        heights, leaf=leaf, scale=scale,
        to_world=mi.ScalarTransform4f().translate(offset.tolist()).scale([*half, 1])))
    count = 4096
    origin = np.concatenate([offset[:2, None] + rng.uniform(-1.2, 1.2, (2, count))
                             * half[:, None],
                             offset[2] + rng.uniform(-2, 2, (1, count)) * magnitude])
    seams = count // 4  # on a seam along x or y, or on a corner
    on_x, on_y = (offset[axis] - half[axis] + 2 * half[axis] * rng.choice(edges[axis], seams)
                  / size[axis] for axis in (0, 1))
    kind = rng.integers(0, 3, seams)
    origin[0, :seams] = np.where(kind != 1, on_x, origin[0, :seams])
    origin[1, :seams] = np.where(kind != 0, on_y, origin[1, :seams])
    direction = rng.normal(size=(3, count))
    direction[2, seams:2 * seams] = 0  # level
    axes = rng.integers(0, 3, count // 8)
    direction[:, -count // 8:] = 0.0
    direction[axes, np.arange(count - count // 8, count)] = rng.choice([-1.0, 1.0], count // 8)
    direction /= np.linalg.norm(direction, axis=0)
    ray = mi.Ray3f(mi.Point3f(origin.astype(np.float32)),
                   mi.Vector3f(direction.astype(np.float32)))
    t = geometry.ray_intersect_preliminary(ray).t.numpy()
    expected = whole.ray_intersect_preliminary(ray).t.numpy()
    assert np.mean(np.isfinite(t) == np.isfinite(expected)) > 0.998
    both = np.isfinite(t) & np.isfinite(expected)
    assert both.mean() > 0.05
    # To rounding: of the distance, and of the origin's magnitude (a far field). But the
    # tiles' float32 placements put the merged grid's frame off the whole field's by their
    # rounding (1e-3 cells at 250 field widths out): a ray that enters under the surface
    # through the field's outer border may meet it just outside in one frame and not in
    # the other (3e-5 cells out, one ray of 200 cases).
    reach = 1e-5 * (expected[both] + np.abs(origin[:, both]).max(axis=0))
    close = np.abs(t[both] - expected[both]) <= reach
    to_grid = whole.grid_from_world64
    o, d = (to_grid[:3, :3] @ np.array(v.numpy(), dtype=np.float64)[:, both]
            for v in (ray.o, ray.d))
    o += to_grid[:3, 3:4]
    rounding = CELL_SLACK + PLACEMENT_ROUNDING * np.abs(offset[:2] + half).max() * np.abs(
        to_grid[:2, :2]).max()
    at_border = np.zeros(close.shape, bool)
    for hits in (t[both], expected[both]):
        p = (o + hits * d)[:2]
        at_border |= np.abs(np.concatenate([p, p - size[:, None]])).min(axis=0) < rounding
    assert np.all(close | at_border) and np.mean(close) > 0.99
    assert np.mean(geometry.ray_test(ray).numpy() == whole.ray_test(ray).numpy()) > 0.998


def test_far_tiles_placed_in_float32_merge_without_the_gaps_of_their_rounding(monkeypatch):
    """4 x 4 tiles 777.7 units across at x = 12345.678, placed by float32 transforms:
    walked tile by tile, float32's rounding leaves gaps between their borders through which
    vertical rays near the seams fall (8% here); merged, the tiles lie on one lattice and
    every such ray hits."""
    from mi_heightfield import field_table
    heights = fbm(129, 129, seed=2, amplitude=0.3)
    k, width, x0 = 4, 777.7, 12345.678
    cells = 128 // k
    shapes = {}
    for i in range(k):
        for j in range(k):
            centre = [x0 - width / 2 + width * (2 * j + 1) / (2 * k),
                      -width / 2 + width * (2 * i + 1) / (2 * k), 0]
            shapes[f'tile_{i}_{j}'] = whole_field(
                heights[i * cells:(i + 1) * cells + 1, j * cells:(j + 1) * cells + 1],
                scale=100.0, to_world=mi.ScalarTransform4f().translate(centre).scale(
                    [width / (2 * k), width / (2 * k), 1]))
    rng = np.random.default_rng(1)
    count = 20000
    x = (x0 - width / 2 + width * rng.integers(1, k, count) / k
         + rng.uniform(-1, 1, count) * 1e-5 * width / k)
    y = rng.uniform(-0.49, 0.49, count) * width
    ray = mi.Ray3f(mi.Point3f(x, y, np.full(count, 1000.0)), mi.Vector3f(0, 0, -1))
    merged = geometry_of(shapes)
    assert merged.tables[0].merged is not None
    assert np.isfinite(merged.ray_intersect_preliminary(ray).t.numpy()).all()
    assert merged.ray_test(ray).numpy().all()
    monkeypatch.setattr(field_table, 'merged_grid', lambda fields: None)
    walked = geometry_of(shapes)
    assert walked.tables[0].merged is None
    assert np.mean(~np.isfinite(walked.ray_intersect_preliminary(ray).t.numpy())) > 0.01
