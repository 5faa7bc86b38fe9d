"""A scene's fields traced as one table (mi_heightfield.field_table): the lanes' walks, and
renders that must be those of the fields traced one after the other."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
import drjit as dr
import mitsuba as mi

from mi_heightfield import tensor
from mi_heightfield import field_table
from mi_heightfield.field_table import OCTANT_SIGNS, FieldTable, walking_orders
from mi_heightfield.loading import load_dict
from mi_heightfield.terrain import fbm

from mi_heightfield.bench.frames import Field
from mi_heightfield.bench.tiles import tiled, tiles_between

from conftest import camera_rays, heightfield, image_gradient, launched_kernels, long_run_scale


def test_walking_orders_bound_every_box_and_sort_them_by_their_near_ends():
    rng = np.random.default_rng(5)
    lo = rng.uniform(-10, 10, (20, 3))
    hi = lo + rng.uniform(0, 3, (20, 3))
    order, near, far = (a.reshape(8, 20) for a in walking_orders(lo, hi))
    points = lo[:, None] + rng.random((20, 50, 3)) * (hi - lo)[:, None]  # 50 in each box
    for octant, signs in enumerate(OCTANT_SIGNS):
        assert sorted(order[octant]) == list(range(20))
        assert np.all(np.diff(near[octant]) >= 0)
        along = (points[order[octant]] * signs).sum(axis=2)
        assert np.all(along >= near[octant][:, None]) and np.all(along <= far[octant][:, None])


def test_a_ray_crosses_tiles_in_the_walks_order():
    """Tiles that share their borders (4 x 4, one height range) are entered by a ray in
    the order its octant's walk visits them, so that the walk ends at the tile after the
    hit."""
    rng = np.random.default_rng(8)
    i, j = np.meshgrid(np.arange(4), np.arange(4), indexing='ij')
    lo = np.stack([j.ravel() - 2.0, i.ravel() - 2.0, np.full(16, -0.1)], axis=1)
    hi = lo + [1, 1, 0.2]
    order, _, _ = (a.reshape(8, 16) for a in walking_orders(lo, hi))
    position = np.argsort(order, axis=1)  # each field's place in each octant's walk
    checked = 0
    for _ in range(2000):
        o = np.append(rng.uniform(-3, 3, 2), rng.uniform(-0.08, 0.08))
        d = rng.normal(size=3) * [1, 1, 0.1]  # mostly level: they cross several tiles
        with np.errstate(divide='ignore', invalid='ignore'):
            t_a, t_b = (lo - o) / d, (hi - o) / d
        t_in = np.maximum(np.minimum(t_a, t_b).max(axis=1), 0)
        t_out = np.maximum(t_a, t_b).min(axis=1)
        crossed = np.flatnonzero(t_in < t_out - 1e-9)
        octant = int((d[0] < 0) + 2 * (d[1] < 0) + 4 * (d[2] < 0))
        visits = position[octant][crossed[np.argsort(t_in[crossed])]]
        assert np.all(np.diff(visits) > 0)
        checked += len(crossed) > 1
    assert checked > 600


def tiles_of(heights, k, edges=None, **params):
    """``heights`` cut into ``k x k`` fields that share their border samples, over
    [-1, 1]^2 as the whole field would be (:func:`bench.tiles.tiled`), as shape dicts
    ``tile_{row}{column}``; cut at the sample indices ``edges`` (``k + 1`` of them, from
    0 to N) where given (:func:`bench.tiles.tiles_between`)."""
    field = Field(heights, 1.0, mi.ScalarTransform4f(), 1.0)
    tiles = tiled(field, k) if edges is None else tiles_between(field, edges)
    return {f'tile_{index // k}{index % k}': {'type': 'heightfield', 'normals': 'flat', **params,
                                              'data': tensor(tile.heights),
                                              'to_world': tile.to_world}
            for index, tile in enumerate(tiles)}


def finer(heights):
    """The bilinear surface of ``heights`` on twice as many cells along each axis."""
    rows, cols = heights.shape
    out = np.empty((2 * rows - 1, 2 * cols - 1), dtype=np.float32)
    out[::2, ::2] = heights
    out[1::2, ::2] = (heights[:-1] + heights[1:]) / 2
    out[:, 1::2] = (out[:, :-1:2] + out[:, 2::2]) / 2
    return out


def walked_tiles_of(heights, k, **params):
    """:func:`tiles_of`, the first tile on twice as many cells: tiles of two sizes, which
    the table walks tile by tile rather than merging them (:mod:`mi_heightfield.merged_grid`)."""
    tiles = tiles_of(heights, k, **params)
    tiles['tile_00']['data'] = tensor(finer(tiles['tile_00']['data'].numpy()))
    return tiles


def tiled_scene(heights, k=3, tiles=tiles_of, **params):
    """A path-traced scene of ``k x k`` tiles (``tiles``, :func:`tiles_of` by default; box
    filter: renders repeat bit for bit), a sphere (an Embree shape) half in front of them,
    a sun and an environment."""
    return load_dict({
        'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 4},
        'sensor': {'type': 'perspective', 'fov': 50,
                   'to_world': mi.ScalarTransform4f().look_at(origin=[0.3, -2.2, 1.3],
                                                               target=[0, 0, 0], up=[0, 0, 1]),
                   'film': {'type': 'hdrfilm', 'width': 48, 'height': 32,
                            'rfilter': {'type': 'box'}}},
        'sun': {'type': 'directional', 'direction': [-0.5, 0.6, -0.4], 'irradiance': 3},
        'sky': {'type': 'constant', 'radiance': 0.3},
        'ball': {'type': 'sphere', 'center': [0.4, -0.3, 0.25], 'radius': 0.2},
        **tiles(heights, k, **params)})


def test_a_table_renders_as_its_fields_traced_one_after_the_other(monkeypatch):
    """Tiles walked tile by tile (of two sizes: they do not merge) render the bits of the
    tiles traced one after the other."""
    heights = fbm(61, 61, seed=4, amplitude=0.4)
    scene = tiled_scene(heights, tiles=walked_tiles_of)
    image = np.array(mi.render(scene, spp=4))
    assert len(scene.integrator()._analysis.field_tables()) == 1
    monkeypatch.setattr(FieldTable, 'groups', staticmethod(lambda fields: []))
    one_by_one = tiled_scene(heights, tiles=walked_tiles_of)
    reference = np.array(mi.render(one_by_one, spp=4))
    assert one_by_one.integrator()._analysis.field_tables() == []
    assert image.mean() > 0.05
    np.testing.assert_array_equal(image, reference)


def test_an_updated_tile_renders_with_the_same_kernels_as_a_scene_loaded_so():
    """An update of a tile's heights (to another size too), scale or placement makes the
    table anew: the render is the one of a scene loaded with the new values, and it
    launches the kernels of the render before (tiles of two sizes, walked tile by tile
    before and after)."""
    heights = fbm(41, 41, seed=6, amplitude=0.3)
    scene = tiled_scene(heights, k=2, tiles=walked_tiles_of)
    params = mi.traverse(scene)
    images, launched = [], []

    def render():
        images.append(np.array(mi.render(scene, spp=2)))
    launched.append(launched_kernels(render))
    tables = scene.integrator()._analysis.field_tables()
    updated = fbm(33, 29, seed=7, amplitude=0.5)
    for key, value in (('tile_01.data', tensor(fbm(21, 21, seed=9, amplitude=0.5))),
                       ('tile_10.data', tensor(updated)), ('tile_11.scale', 1.5)):
        params[key] = value
        params.update()
        launched.append(launched_kernels(render))
        tables += scene.integrator()._analysis.field_tables()
    assert all(kernels == launched[0] for kernels in launched[1:]) and launched[0]
    assert len({id(table) for table in tables}) == 4
    reloaded = tiled_scene(heights, k=2, tiles=walked_tiles_of)
    reloaded_params = mi.traverse(reloaded)
    reloaded_params['tile_01.data'] = tensor(fbm(21, 21, seed=9, amplitude=0.5))
    reloaded_params['tile_10.data'] = tensor(updated)
    reloaded_params['tile_11.scale'] = 1.5
    reloaded_params.update()
    np.testing.assert_array_equal(images[-1], np.array(mi.render(reloaded, spp=2)))
    assert np.abs(images[-1] - images[0]).mean() > 1e-3


def test_fields_suit_a_table_when_they_share_their_leaf_and_need_no_rescale(monkeypatch):
    heights = fbm(17, 17, seed=2)
    plain = [heightfield(heights, leaf='triangles') for _ in range(4)]
    assert FieldTable.groups(plain) == [plain]
    stored = sum(dr.width(field.mipmap.samples) for field in plain)  # 17² in 8 x 8 tiles
    assert stored == 4 * 24 * 24
    monkeypatch.setattr(field_table, 'MOST_SAMPLES', stored - 1)  # beyond 32-bit indices
    assert FieldTable.groups(plain) == []
    monkeypatch.undo()
    assert FieldTable.groups(plain[:3]) == []  # too few to repay the walk (water.xml: 2)
    assert FieldTable.groups([*plain[:3], heightfield(heights, leaf='bilinear')]) == []
    with_lod = [*plain[:3], heightfield(heights, leaf='triangles', lod_angle=0.01)]
    assert FieldTable.groups(with_lod) == [with_lod]  # each lane takes its field's footprint
    assert FieldTable.groups([heightfield(heights, leaf='search', search_linear_steps=4),
                              *(heightfield(heights, leaf='search') for _ in range(3))]) == []
    huge = mi.ScalarTransform4d().scale([1e-37, 1e-37, 1e-37])
    assert FieldTable.groups([*plain[:3], heightfield(heights, leaf='triangles',
                                                      to_world=huge)]) == []
    # A table for each leaf with enough fields, the others beside them.
    other = heightfield(heights, leaf='bilinear')
    assert FieldTable.groups([plain[0], other, *plain[1:]]) == [plain]
    others = [heightfield(heights, leaf='bilinear') for _ in range(4)]
    assert FieldTable.groups([*others[:2], *plain, *others[2:]]) == [others, plain]


def test_two_grids_of_two_leaves_are_two_tables_that_answer_as_their_fields_do():
    """A terrain in 4 x 4 tiles (``triangles``) under a water surface in 2 x 2 tiles
    (``bilinear``): a table for each, both walked along their grids, whose hits carry
    their table's number; the nearest hits, shadow tests and surface interactions are
    those of every field one by one (tiles of two sizes, which do not merge)."""
    from mi_heightfield.scene import SceneGeometry
    heights = fbm(33, 33, seed=9, amplitude=0.5)
    water = 0.25 * heights.min() + 0.01 * fbm(17, 17, seed=2)
    fields = {**walked_tiles_of(heights, 4, leaf='triangles'),
              **{name.replace('tile', 'water'): shape
                 for name, shape in walked_tiles_of(water, 2, leaf='bilinear').items()}}
    geometry = SceneGeometry(mi.load_dict({'type': 'scene', **fields}))
    terrain, surface = geometry.tables
    assert (len(terrain.fields), len(surface.fields)) == (16, 4)
    assert terrain.grid is not None and surface.grid is not None
    assert geometry.loose_fields == []
    ray = camera_rays([1.4, -1.6, 1.2], [0, 0, 0], 96)
    for any_hit in (False, True):
        mine = (geometry.ray_test(ray) if any_hit
                else geometry.ray_intersect_preliminary(ray).t).numpy()
        np.testing.assert_array_equal(mine, answers_one_by_one(geometry, ray, any_hit))
    pi = geometry.ray_intersect_preliminary(ray)
    on = [table.hits(pi).numpy() for table in geometry.tables]
    assert on[0].mean() > 0.1 and on[1].mean() > 0.1 and not np.any(on[0] & on[1])
    si = geometry.surface_interaction(ray, pi)
    for field in geometry.fields:
        mask = (pi.shape == mi.ShapePtr(field)).numpy()
        theirs = field.compute_surface_interaction(ray, pi)
        np.testing.assert_array_equal(si.p.numpy()[:, mask], theirs.p.numpy()[:, mask])
        np.testing.assert_array_equal(si.n.numpy()[:, mask], theirs.n.numpy()[:, mask])


def test_tiles_with_level_of_detail_are_a_table_that_answers_as_they_do_one_by_one():
    """Tiles with level of detail, some of them exact (``lod_angle`` 0) and the others of
    two angles: one table, whose lanes take each tile's own footprint, and whose nearest
    hits and shadow tests are the bits of the tiles traced one by one; the coarse hits
    are really there (the exact tiles' answers differ)."""
    from mi_heightfield.scene import SceneGeometry
    heights = fbm(97, 97, seed=13, amplitude=0.6)
    fields = tiles_of(heights, 4, leaf='bilinear')
    for index, name in enumerate(sorted(fields)):
        fields[name]['lod_angle'] = (0.0, 0.05, 0.1)[index % 3]
    geometry = SceneGeometry(mi.load_dict({'type': 'scene', **fields}))
    table, = geometry.tables
    assert table.lod is not None
    assert geometry.loose_fields == []
    exact = SceneGeometry(mi.load_dict({'type': 'scene', **tiles_of(heights, 4,
                                                                    leaf='bilinear')}))
    assert exact.tables[0].merged.lod_units[0] == 0  # exact: traced without a footprint
    ray = camera_rays([1.6, -1.9, 1.1], [0, 0, 0], 128)
    t = geometry.ray_intersect_preliminary(ray).t.numpy()
    np.testing.assert_array_equal(t, answers_one_by_one(geometry, ray, any_hit=False))
    np.testing.assert_array_equal(geometry.ray_test(ray).numpy(),
                                  answers_one_by_one(geometry, ray, any_hit=True))
    exact_t = exact.ray_intersect_preliminary(ray).t.numpy()
    hit = np.isfinite(t) & np.isfinite(exact_t)
    assert hit.mean() > 0.3 and np.mean(t[hit] != exact_t[hit]) > 0.2


def water_over_tiles(heights, k, water_leaf, tiles=walked_tiles_of):
    """``heights`` in ``k x k`` tiles of the ``triangles`` leaf (``tiles``, by default
    :func:`walked_tiles_of`) under a wavy water surface (of ``water_leaf``) that spans them
    all, a little wider, at a quarter of their height."""
    rng = np.random.default_rng(8)
    level = heights.min() + 0.25 * np.ptp(heights)
    water = {'type': 'heightfield', 'leaf': water_leaf,
             'data': tensor((level + 0.01 * rng.standard_normal((17, 17))).astype(np.float32)),
             'to_world': mi.ScalarTransform4f().scale([1.05, 1.05, 1]),
             'bsdf': {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.1, 0.2, 0.4]}}}
    return {'type': 'scene', **tiles(heights, k, leaf='triangles'), 'water': water}


@pytest.mark.parametrize('water_leaf', ['triangles', 'bilinear'])
def test_tiles_under_a_water_surface_are_a_grid_and_the_water_traced_beside_it(water_leaf):
    """A water surface over a terrain's tiles, of their leaf or another: the table holds the
    tiles, walked along their grid, and the water is traced on its own. The answers, the
    surface interactions and the rendered image are those of every field one by one
    (tiles of two sizes, which do not merge)."""
    from mi_heightfield.scene import SceneGeometry
    heights = fbm(33, 33, seed=9, amplitude=0.5)
    scene = mi.load_dict(water_over_tiles(heights, 4, water_leaf))
    geometry = SceneGeometry(scene)
    table, = geometry.tables
    assert table.grid is not None and len(table.fields) == 16
    assert [field.id() for field in geometry.loose_fields] == ['water']
    ray = camera_rays([1.4, -1.6, 1.2], [0, 0, 0], 96)
    for any_hit in (False, True):
        expected = answers_one_by_one(geometry, ray, any_hit)
        mine = (geometry.ray_test(ray) if any_hit
                else geometry.ray_intersect_preliminary(ray).t).numpy()
        np.testing.assert_array_equal(mine, expected)
    pi = geometry.ray_intersect_preliminary(ray)
    on_water = (pi.shape == mi.ShapePtr(geometry.loose_fields[0])).numpy()
    on_tiles = (pi.shape_index.numpy() >= field_table.TABLE_HIT)
    assert on_water.mean() > 0.1 and on_tiles.mean() > 0.1
    si = geometry.surface_interaction(ray, pi)
    water_si = geometry.loose_fields[0].compute_surface_interaction(ray, pi)
    np.testing.assert_array_equal(si.p.numpy()[:, on_water], water_si.p.numpy()[:, on_water])
    for field in table.fields:
        mask = (pi.shape == mi.ShapePtr(field)).numpy()
        theirs = field.compute_surface_interaction(ray, pi)
        np.testing.assert_array_equal(si.n.numpy()[:, mask], theirs.n.numpy()[:, mask])


def test_a_tables_fields_hold_views_of_its_pool_and_not_copies_of_their_own():
    """The table's pool is the one copy of the fields' mipmaps: each field's samples,
    maxima and minima are views into it, with the values they had, its ``data`` reads
    them, and an updated field builds arrays of its own that the next table pools (tiles
    of two sizes, which do not merge)."""
    from mi_heightfield.scene import SceneGeometry, height_fields
    scene = mi.load_dict({'type': 'scene', **walked_tiles_of(fbm(33, 33, seed=5), 2)})
    fields = height_fields(scene)
    before = [{name: getattr(field.mipmap, name).numpy().copy()
               for name in ('samples', 'maxima', 'minima')} for field in fields]
    heights = [field.data.numpy().copy() for field in fields]
    table, = SceneGeometry(scene).tables
    assert table is not None and table.fields == fields
    for field, values, data in zip(fields, before, heights):
        for name, expected in values.items():
            mine = getattr(field.mipmap, name).numpy()
            assert np.shares_memory(mine, getattr(table, name).numpy()), name
            np.testing.assert_array_equal(mine, expected)
        np.testing.assert_array_equal(field.data.numpy(), data)
    params = mi.traverse(scene)
    params[f'{fields[1].id()}.data'] = mi.TensorXf(heights[1] + 0.25)
    params.update()
    assert not np.shares_memory(fields[1].mipmap.samples.numpy(), table.samples.numpy())
    renewed, = SceneGeometry(scene).tables
    assert renewed is not table
    for field in fields:
        assert np.shares_memory(field.mipmap.samples.numpy(), renewed.samples.numpy())
    np.testing.assert_array_equal(fields[1].data.numpy(), heights[1] + 0.25)
    np.testing.assert_array_equal(fields[0].data.numpy(), heights[0])


def overlapping_fields(count, rng, leaf='bilinear'):
    """``count`` fields of different sizes and height ranges, turned, tilted and
    overlapping over [-1, 1]^2: a walk in any order meets boxes before, around and
    behind a lane's hit."""
    fields = {}
    for index in range(count):
        rows, cols = rng.integers(9, 40, 2)
        to_world = (mi.ScalarTransform4f().translate(rng.uniform(-0.8, 0.8, 3).tolist())
                    .rotate([0, 0, 1], rng.uniform(0, 360))
                    .rotate([1, 0, 0], rng.uniform(-30, 30))
                    .scale([rng.uniform(0.2, 0.6), rng.uniform(0.2, 0.6), 1]))
        fields[f'field_{index}'] = {
            'type': 'heightfield', 'leaf': leaf, 'to_world': to_world,
            'data': tensor(fbm(rows, cols, seed=index, amplitude=rng.uniform(0.05, 0.6)))}
    return fields


def answers_one_by_one(geometry, ray, any_hit):
    """What ``geometry``'s fields say of ``ray`` traced one after the other: whether it is
    blocked (``any_hit``), or its nearest hit's distance (inf for none within ``maxt``), as
    NumPy arrays."""
    nearest, blocked = ray.maxt, mi.Bool(False)
    for field in geometry.fields:
        if any_hit:
            blocked |= field.ray_test(ray)
        else:
            hit = field.ray_intersect_preliminary(mi.Ray3f(ray, nearest))
            nearest = dr.select(dr.isfinite(hit.t) & (hit.t < nearest), hit.t, nearest)
    if any_hit:
        return blocked.numpy()
    return np.where(nearest.numpy() < ray.maxt.numpy(), nearest.numpy(), np.inf)


@pytest.mark.parametrize('layout, leaf', [('tiles', 'bilinear'), ('overlapping', 'bilinear'),
                                          ('overlapping', 'search'), ('tiles', 'triangles')])
@pytest.mark.parametrize('any_hit', [False, True])
def test_a_table_answers_rays_from_inside_and_beside_its_boxes(any_hit, layout, leaf):
    """Rays from under the fields, from inside their boxes, level ones (along the tiles'
    seams) and ones that pass beside every box: the table's answers are the fields' one by
    one, for tiles (crossed in the walk's order) and for fields that overlap, with the exact
    leaves and the float32 search."""
    from mi_heightfield.scene import SceneGeometry
    heights = fbm(49, 49, seed=12, amplitude=0.5)
    fields = (tiles_of(heights, 4, leaf=leaf) if layout == 'tiles'
              else overlapping_fields(12, np.random.default_rng(21), leaf))
    scene = mi.load_dict({'type': 'scene', **fields})
    geometry = SceneGeometry(scene)
    assert len(geometry.tables) == 1
    rng = np.random.default_rng(3)
    count = 20000
    origin = np.stack([rng.uniform(-1.5, 1.5, count), rng.uniform(-1.5, 1.5, count),
                       rng.uniform(-0.6, 0.6, count)])
    origin[:2, :count // 8] = np.round(origin[:2, :count // 8] * 2) / 2  # on the seams
    direction = rng.normal(size=(3, count))
    direction[2, count // 8:count // 4] = 0  # level
    # Along the axes (-0.0 components included), from the seams and anywhere.
    axes = np.array([[1, 0, 0], [-1, -0.0, 0], [0, 1, -0.0], [-0.0, -1, 0], [0, 0, -1],
                     [-0.0, 0, 1]]).T
    direction[:, count // 4:count // 3] = axes[:, rng.integers(0, 6, count // 3 - count // 4)]
    origin[:2, count // 4:count // 4 + count // 24] = np.round(
        origin[:2, count // 4:count // 4 + count // 24] * 2) / 2
    direction /= np.linalg.norm(direction, axis=0)
    ray = mi.Ray3f(mi.Point3f(origin.astype(np.float32)),
                   mi.Vector3f(direction.astype(np.float32)))
    expected = answers_one_by_one(geometry, ray, any_hit)
    if any_hit:
        mine = geometry.ray_test(ray).numpy()
        np.testing.assert_array_equal(mine, expected)
        assert 0.1 < mine.mean() < 0.8
    else:
        pi = geometry.ray_intersect_preliminary(ray)
        t = pi.t.numpy()
        assert 0.1 < np.isfinite(t).mean() < 0.8
        np.testing.assert_array_equal(pi.is_valid().numpy(), np.isfinite(t))
        if leaf == 'search':
            # Sampled: where a cell's samples lie depends on where the range ends, the
            # nearest hit so far, which the fields meet in another order one by one.
            np.testing.assert_array_equal(np.isfinite(t), np.isfinite(expected))
            hit = np.isfinite(t)
            assert np.mean(t[hit] != expected[hit]) < 0.005
            np.testing.assert_allclose(t[hit], expected[hit], rtol=0, atol=1e-3)
        else:
            np.testing.assert_array_equal(t, expected)


def test_the_heights_of_tiles_in_a_table_get_the_gradients_they_get_one_by_one(monkeypatch):
    """The table traces detached rays, as each field does; the hits' geometry, and so the
    gradients, come from each field's own surface interaction."""
    heights = fbm(41, 41, seed=14, amplitude=0.3)
    with_table = [image_gradient(tiled_scene(heights, k=2), key, spp=4, seed=2)
                  for key in ('tile_00.data', 'tile_11.scale')]
    monkeypatch.setattr(FieldTable, 'groups', staticmethod(lambda fields: []))
    one_by_one = [image_gradient(tiled_scene(heights, k=2), key, spp=4, seed=2)
                  for key in ('tile_00.data', 'tile_11.scale')]
    assert np.count_nonzero(with_table[0]) > 0.5 * with_table[0].size
    assert abs(float(with_table[1].ravel()[0])) > 0
    for mine, theirs in zip(with_table, one_by_one):
        np.testing.assert_allclose(mine, theirs, rtol=1e-5, atol=1e-6 * np.abs(theirs).max())


@settings(max_examples=10 * long_run_scale(), deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(count=st.integers(4, 7), seed=st.integers(0, 2 ** 16),
       leaf=st.sampled_from(['bilinear', 'triangles']),
       magnitude=st.sampled_from([1e-3, 1.0, 1e4]), far=st.booleans())
def test_a_table_of_random_fields_answers_as_they_do_one_by_one(count, seed, leaf, magnitude,
                                                                 far):
    """Fields of random sizes (down to one cell), placed, turned, tilted and mirrored at
    random, of heights flipped by a negative scale too, the whole scene at a world scale
    from 1e-3 to 1e4 and far from the origin or not; rays from around and inside them, some
    along the axes and some ending early: the table's nearest hits and shadow tests are the
    fields' traced one after the other, bit for bit."""
    from mi_heightfield.scene import SceneGeometry
    rng = np.random.default_rng(seed)
    offset = np.array([3e3, -2e3, 1e3]) * magnitude if far else np.zeros(3)
    fields = {}
    for index in range(count):
        rows, cols = rng.integers(2, 24, 2)
        mirror = rng.choice([-1.0, 1.0], 2)
        to_world = (mi.ScalarTransform4f().translate((offset + rng.uniform(-1, 1, 3)
                                                      * magnitude).tolist())
                    .rotate([0, 0, 1], rng.uniform(0, 360))
                    .rotate([1, 0, 0], rng.uniform(-40, 40))
                    .scale((np.array([*(mirror * rng.uniform(0.1, 0.8, 2)), 1]) * magnitude)
                           .tolist()))
        fields[f'field_{index}'] = {
            'type': 'heightfield', 'leaf': leaf, 'to_world': to_world,
            'scale': float(rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 2.0)),
            'data': tensor(fbm(rows, cols, seed=seed + index, amplitude=0.5))}
    geometry = SceneGeometry(mi.load_dict({'type': 'scene', **fields}))
    assert len(geometry.tables) == 1
    rays = 4096
    origin = offset[:, None] + rng.uniform(-1.6, 1.6, (3, rays)) * magnitude
    nearest = assert_answers_one_by_one(geometry, origin, rng.normal(size=(3, rays)), rng,
                                        magnitude)
    assert np.isfinite(nearest).mean() > 0.01


def assert_answers_one_by_one(geometry, origin, direction, rng, magnitude):
    """Rays from ``origin`` (``3 x count``), along ``direction`` but for the last eighth,
    which run along the axes, a quarter ending within ``2 magnitude``: assert that the
    table of ``geometry`` answers them as its fields do one by one, bit for bit; the nearest
    hits' distances."""
    count = origin.shape[1]
    axes = rng.integers(0, 3, count // 8)
    direction[:, -count // 8:] = 0.0
    direction[axes, np.arange(count - count // 8, count)] = rng.choice([-1.0, 1.0],
                                                                       count // 8)
    direction /= np.linalg.norm(direction, axis=0)
    maxt = np.where(rng.random(count) < 0.25, rng.uniform(0, 2, count) * magnitude, np.inf)
    ray = mi.Ray3f(mi.Point3f(origin.astype(np.float32)),
                   mi.Vector3f(direction.astype(np.float32)), mi.Float(maxt.astype(np.float32)))
    nearest = geometry.ray_intersect_preliminary(ray).t.numpy()
    np.testing.assert_array_equal(nearest, answers_one_by_one(geometry, ray, any_hit=False))
    np.testing.assert_array_equal(geometry.ray_test(ray).numpy(),
                                  answers_one_by_one(geometry, ray, any_hit=True))
    return nearest


INTERACTION_FIELDS = ('t', 'p', 'n', 'uv', 'dp_du', 'dp_dv', 'wi', 'prim_index', 'shape')


def test_a_tables_surface_interactions_are_each_fields_own(monkeypatch):
    """Tiles of smooth and of flat normals, some with flip_normals, a mirroring to_world or a
    negative scale: the table's surface interactions of their hits, all fields in one, are
    the bits each field's own gives; where a field's heights carry derivatives, each field
    computes its own (the table's would not attach the hits to them)."""
    from mi_heightfield.scene import SceneGeometry
    from mi_heightfield.shape import HeightField
    heights = fbm(37, 37, seed=8, amplitude=0.4)
    fields = tiles_of(heights, 3)
    for index, (name, field) in enumerate(sorted(fields.items())):
        field['normals'] = ('smooth', 'flat')[index % 2]
        field['flip_normals'] = index % 3 == 0
        if index % 4 in (1, 2):
            field['to_world'] = field['to_world'] @ mi.ScalarTransform4f().scale([1, -1, 1])
        if index == 5:
            field['scale'] = -0.7
    geometry = SceneGeometry(mi.load_dict({'type': 'scene', **fields}))
    rng = np.random.default_rng(5)
    count = 4000
    origin = np.stack([rng.uniform(-1.2, 1.2, count), rng.uniform(-1.2, 1.2, count),
                       rng.uniform(-1.0, 1.5, count)])
    target = np.stack([rng.uniform(-1, 1, count), rng.uniform(-1, 1, count),
                       rng.uniform(-0.2, 0.3, count)])
    direction = (target - origin) / np.linalg.norm(target - origin, axis=0)
    ray = mi.Ray3f(mi.Point3f(origin.astype(np.float32)),
                   mi.Vector3f(direction.astype(np.float32)))
    pi = geometry.ray_intersect_preliminary(ray)
    hit = np.isfinite(pi.t.numpy())
    assert 0.3 < hit.mean() < 0.98

    def each_fields_own():
        si = dr.zeros(mi.SurfaceInteraction3f, count)
        for field in geometry.fields:
            mine = pi.shape == mi.ShapePtr(field)
            si = dr.select(mine, field.compute_surface_interaction(ray, pi, active=mine), si)
        return si
    expected = each_fields_own()
    with monkeypatch.context() as patched:
        def refused(*args, **kwargs):
            raise AssertionError("a field's own surface interaction was computed")
        patched.setattr(HeightField, 'compute_surface_interaction', refused)
        table = geometry.surface_interaction(ray, pi)
    for name in INTERACTION_FIELDS:
        mine, theirs = (np.array(getattr(si, name)) for si in (table, expected))
        np.testing.assert_array_equal(mine[..., hit], theirs[..., hit], err_msg=name)
    for name in ('s', 't', 'n'):
        np.testing.assert_array_equal(np.array(getattr(table.sh_frame, name))[..., hit],
                                      np.array(getattr(expected.sh_frame, name))[..., hit])
    tracked = mi.traverse(geometry.fields[4])
    dr.enable_grad(tracked['data'])
    tracked.update()
    calls = []
    original = HeightField.compute_surface_interaction
    monkeypatch.setattr(HeightField, 'compute_surface_interaction',
                        lambda *args, **kwargs: calls.append(1) or original(*args, **kwargs))
    geometry.surface_interaction(ray, pi)
    assert len(calls) == len(geometry.fields)


@settings(max_examples=10 * long_run_scale(), deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(columns=st.integers(1, 5), rows=st.integers(2, 5), seed=st.integers(0, 2 ** 16),
       magnitude=st.sampled_from([1e-3, 1.0, 1e4]), far=st.booleans(),
       overlay=st.sampled_from([None, 'same', 'other']))
def test_a_grid_of_random_tiles_answers_as_its_tiles_do_one_by_one(columns, rows, seed,
                                                                   magnitude, far, overlay):
    """Tiles of one grid (walked cell by cell), its columns and rows of their own widths
    (equal in odd seeds), each tile of its own sample count (down to one cell), some
    mirrored or turned half a turn, heights flipped by a negative scale, the grid at a world
    scale from 1e-3 to 1e4, near the origin or far from it; rays from above, below and
    inside, along the seams and through the corners, level ones, along the axes and some
    ending early, and in some grids a field over all the tiles (of their leaf or another,
    traced beside the table): the nearest hits and shadow tests are the fields' traced one
    after the other, bit for bit."""
    from mi_heightfield.scene import SceneGeometry
    rng = np.random.default_rng(seed)
    offset = np.array([3e3, -2e3, 1e3]) * magnitude if far else np.zeros(3)
    widths = [rng.uniform(0.2, 0.6, count) * magnitude for count in (columns, rows)]
    if seed % 2:
        widths = [np.full_like(width, width[0]) for width in widths]
    edges = [np.concatenate([[0.0], np.cumsum(width)]) for width in widths]
    fields = {}
    for i in range(columns):
        for j in range(rows):
            centre = offset[:2] + [(edges[0][i] + edges[0][i + 1]) / 2,
                                   (edges[1][j] + edges[1][j + 1]) / 2]
            size = [widths[0][i], widths[1][j]]
            turn = mi.ScalarTransform4f().rotate([0, 0, 1], float(rng.choice([0, 180])))
            mirror = mi.ScalarTransform4f().scale([*rng.choice([-1.0, 1.0], 2), 1])
            to_world = (mi.ScalarTransform4f().translate([*centre, offset[2]])
                        .scale([size[0] / 2, size[1] / 2, magnitude]) @ turn @ mirror)
            samples = rng.integers(2, 20, 2)
            fields[f'tile_{i}_{j}'] = {
                'type': 'heightfield', 'to_world': to_world,
                'scale': float(rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 2.0)),
                'leaf': 'triangles' if seed % 2 else 'bilinear',
                'data': tensor(fbm(*samples, seed=seed + 7 * i + j, amplitude=0.5))}
    if columns * rows < field_table.LEAST_FIELDS:
        return
    tile_leaf = 'triangles' if seed % 2 else 'bilinear'
    if overlay is not None:  # a wavy surface over the whole grid and a little beyond it
        span = np.array([edges[0][-1], edges[1][-1]])
        to_world = (mi.ScalarTransform4f().translate([*(offset[:2] + span / 2), offset[2]])
                    .scale([*(0.55 * span), magnitude]))
        fields['overlay'] = {
            'type': 'heightfield', 'to_world': to_world,
            'leaf': tile_leaf if overlay == 'same' else {'triangles': 'bilinear',
                                                         'bilinear': 'triangles'}[tile_leaf],
            'data': tensor(rng.uniform(-0.3, 0.3) + fbm(9, 9, seed=seed, amplitude=0.1))}
    geometry = SceneGeometry(mi.load_dict({'type': 'scene', **fields}))
    table, = geometry.tables
    assert table.grid is not None
    assert [field.id() for field in geometry.loose_fields] == ([] if overlay is None
                                                               else ['overlay'])
    assert table.grid.uniform == bool(seed % 2)
    count = 4096
    size = np.array([edges[0][-1], edges[1][-1]])
    origin = np.concatenate([offset[:2, None] + rng.uniform(-0.2, 1.2, (2, count))
                             * size[:, None],
                             offset[2] + rng.uniform(-2, 2, (1, count)) * magnitude])
    seams = count // 4  # on a seam along x or y, or on a corner
    on_x = edges[0][rng.integers(0, columns + 1, seams)] + offset[0]
    on_y = edges[1][rng.integers(0, rows + 1, seams)] + offset[1]
    kind = rng.integers(0, 3, seams)
    origin[0, :seams] = np.where(kind != 1, on_x, origin[0, :seams])
    origin[1, :seams] = np.where(kind != 0, on_y, origin[1, :seams])
    direction = rng.normal(size=(3, count))
    direction[0, :seams // 2] = np.where(kind[:seams // 2] == 0, 0, direction[0, :seams // 2])
    direction[1, :seams // 2] = np.where(kind[:seams // 2] == 1, 0, direction[1, :seams // 2])
    direction[2, seams:2 * seams] = 0  # level
    nearest = assert_answers_one_by_one(geometry, origin, direction, rng, magnitude)
    assert np.isfinite(nearest).mean() > 0.05
