"""The ``heightfield`` plugin as users meet it: dict, file and XML entry points, errors."""

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield import tensor
from mi_heightfield.terrain import fbm, jacksboro_dem, jacksboro_extent
from mi_heightfield.tessellate import bilinear_samples, tessellate

from conftest import camera_rays, heightfield, mesh_scene


def test_preliminary_intersection_and_ray_test():
    heights = fbm(20, 30, seed=2)
    to_world = mi.ScalarTransform4f().translate([5, 0, -1]).scale([2, 3, 1])
    shape = heightfield(heights, scale=2.0, to_world=to_world)
    down = mi.Ray3f(o=mi.Point3f([5, 8, 5], [0, 0, 0], [5, 5, 5]),
                    d=mi.Vector3f([0, 0, 0], [0, 0, 0], [-1, -1, 1]))
    pi = shape.ray_intersect_preliminary(down)
    t = pi.t.numpy()
    # Straight down onto the centre sample region: z = 2 * bilinear height there.
    rows, cols = heights.shape
    u = 0.5 * (cols - 1)
    v = 0.5 * (rows - 1)
    r0, c0 = int(v), int(u)
    fu, fv = u - c0, v - r0
    h = (heights[r0, c0] * (1 - fu) * (1 - fv) + heights[r0, c0 + 1] * fu * (1 - fv)
         + heights[r0 + 1, c0] * (1 - fu) * fv + heights[r0 + 1, c0 + 1] * fu * fv)
    assert t[0] == pytest.approx(5 - (2 * h - 1), rel=1e-5)
    assert np.isinf(t[1]) and np.isinf(t[2])  # beside the field; pointing up, away
    np.testing.assert_array_equal(pi.is_valid().numpy(), [True, False, False])
    assert pi.prim_index.numpy()[0] == r0 * (cols - 1) + c0
    np.testing.assert_allclose(pi.prim_uv.numpy()[:, 0], [fu, fv], atol=1e-5)
    np.testing.assert_array_equal(shape.ray_test(down).numpy(), [True, False, False])
    short = mi.Ray3f(down, mi.Float(float(t[0]) * 0.999))
    assert not shape.ray_test(short).numpy()[0]


def test_bbox_under_to_world():
    heights = fbm(9, 9, seed=3) + 1.0
    to_world = mi.ScalarTransform4f().translate([1, 2, 3]).rotate([0, 0, 1], 90).scale(2)
    shape = heightfield(heights, scale=-0.5, to_world=to_world)
    lo, hi = -0.5 * heights.max(), -0.5 * heights.min()
    box = shape.bbox()
    np.testing.assert_allclose(box.min, [1 - 2, 2 - 2, 3 + 2 * lo], atol=1e-5)
    np.testing.assert_allclose(box.max, [1 + 2, 2 + 2, 3 + 2 * hi], atol=1e-5)
    scene = mi.load_dict({'type': 'scene', 'field': shape})
    np.testing.assert_allclose(scene.bbox().min, box.min, atol=1e-5)
    np.testing.assert_allclose(scene.bbox().max, box.max, atol=1e-5)


def test_degenerate_triangle_is_invisible_to_embree():
    shape = heightfield(fbm(16, 16, seed=1))
    scene = mi.load_dict({'type': 'scene', 'field': shape})
    ray = camera_rays([1.5, -1.5, 1.0], [0, 0, 0], 64)
    assert not dr.any(scene.ray_test(ray))[0]
    assert dr.any(shape.ray_test(ray))[0]


def test_file_and_xml_entry_points(tmp_path):
    heights = fbm(33, 21, seed=4)
    path = tmp_path / 'terrain.exr'
    mi.Bitmap(heights).write(str(path))
    from_file = mi.load_dict({'type': 'heightfield', 'filename': str(path), 'scale': 0.5})
    xml = f"""<scene version="3.0.0">
        <shape type="heightfield" id="terrain">
            <string name="filename" value="{path}"/>
            <float name="scale" value="0.5"/>
            <string name="leaf" value="triangles"/>
            <bsdf type="diffuse"/>
        </shape>
    </scene>"""
    scene = mi.load_string(xml)
    (from_xml,) = scene.shapes()
    ray = camera_rays([1.5, -1.5, 1.0], [0, 0, 0], 64)
    t_file = from_file.trace(ray).t.numpy()
    t_xml = from_xml.trace(ray).t.numpy()
    t_mesh = mesh_scene(heights, 0.5).ray_intersect_preliminary(ray).t.numpy()
    assert np.isfinite(t_file).mean() > 0.3
    np.testing.assert_array_equal(np.isfinite(t_xml), np.isfinite(t_mesh))
    hit = np.isfinite(t_mesh)
    np.testing.assert_allclose(t_xml[hit], t_mesh[hit], rtol=1e-4)
    np.testing.assert_array_equal(t_file, heightfield(heights, scale=0.5).trace(ray).t.numpy())
    assert from_xml.id() == 'terrain'
    assert 'HeightField[33x21' in str(scene)


def test_fields_that_share_a_bsdf_with_other_meshes_stay_fields(tmp_path):
    """Mitsuba's loader merges meshes that share a BSDF (two identical inline BSDFs are one
    to it): two fields of one material, and a cube beside them, had become one plain mesh,
    and the fields were gone from the render."""
    from mi_heightfield.scene import SceneGeometry
    mi.Bitmap(fbm(9, 9, seed=1)).write(str(tmp_path / 'heights.exr'))
    field = ('<shape type="heightfield"><string name="filename" value="{}"/>'
             '<transform name="to_world"><translate x="{}"/></transform>'
             '<bsdf type="diffuse"/></shape>')
    xml = mi.load_string('<scene version="3.0.0">' + field.format(tmp_path / 'heights.exr', -2)
                         + field.format(tmp_path / 'heights.exr', 2)
                         + '<shape type="cube"><bsdf type="diffuse"/></shape></scene>')
    shared = {'type': 'diffuse', 'id': 'ground'}
    as_dict = mi.load_dict({'type': 'scene', 'ground': shared, **{
        name: {'type': 'heightfield', 'data': tensor(fbm(9, 9, seed=1)), 'bsdf': {
            'type': 'ref', 'id': 'ground'}, 'to_world': mi.ScalarTransform4f().translate(
                [x, 0, 0])} for name, x in (('west', -2), ('east', 2))}})
    for scene in (xml, as_dict):
        geometry = SceneGeometry(scene)
        assert len(geometry.fields) == 2
        down = mi.Ray3f(mi.Point3f([-2, 2], [0, 0], [5, 5]), mi.Vector3f(0, 0, -1))
        hits = geometry.ray_intersect_preliminary(down)
        assert dr.all(dr.isfinite(hits.t)) and hits.shape[0] != hits.shape[1]


def test_real_dem_loads_and_traces():
    dem = jacksboro_dem()
    width, _ = jacksboro_extent()
    scale = 2 / width  # metres to object units: x spans 2 units
    to_world = mi.ScalarTransform4f().scale([1, 344 / 403 * width / jacksboro_extent()[0], 1])
    shape = heightfield(dem, scale=scale, to_world=to_world, leaf='triangles')
    mip = shape.mipmap
    assert (mip.rows, mip.cols) == (344, 403)
    assert mip.height_range == (236.0, 1076.0)
    ray = camera_rays([1.3, -1.3, 0.8], [0, 0, 0.05], 256)
    result = shape.trace(ray)
    t_mesh = mesh_scene(dem, scale, to_world).ray_intersect_preliminary(ray).t.numpy()
    t = result.t.numpy()
    assert np.isfinite(t).mean() > 0.5
    assert (np.isfinite(t) != np.isfinite(t_mesh)).mean() < 1e-4
    hit = np.isfinite(t) & np.isfinite(t_mesh)
    assert np.percentile(np.abs(t[hit] - t_mesh[hit]) / t_mesh[hit], 99.9) < 1e-4


@pytest.mark.parametrize('params, message', [
    ({'bogus': 1}, "unknown parameter 'bogus'"),
    ({'scale': 0.0}, "'scale' must be finite and non-zero"),
    ({'scale': float('nan')}, "'scale' must be finite"),
    ({'leaf': 'cones'}, "unknown leaf 'cones'"),
    ({'leaf': 'search', 'search_linear_steps': 0},
     "'search_linear_steps' must be an integer from 1 to 256, got 0"),
    ({'filename': 'x.exr'}, "exactly one of 'filename'"),
])
def test_bad_parameters_are_named(params, message):
    with pytest.raises(Exception, match=message):
        heightfield(fbm(5, 5), **params)


def test_bad_inputs_are_named(tmp_path):
    with pytest.raises(Exception, match="exactly one of 'filename'"):
        mi.load_dict({'type': 'heightfield'})
    with pytest.raises(Exception, match='does not exist'):
        mi.load_dict({'type': 'heightfield', 'filename': str(tmp_path / 'missing.exr')})
    with pytest.raises(Exception, match="heightfield 'data'.*NaN"):
        heightfield(np.array([[0, 1], [np.nan, 2]], np.float32))
    with pytest.raises(Exception, match="at least 2x2"):
        mi.load_dict({'type': 'heightfield', 'data': tensor(np.zeros((1, 5)))})


def _object_heights(heights, scale, leaf, x, y):
    """Float64 height ``scale * h`` of the leaf's surface at object-space ``(x, y)``."""
    rows, cols = heights.shape
    gx, gy = (x + 1) * (cols - 1) / 2, (y + 1) * (rows - 1) / 2
    c0 = np.clip(np.floor(gx).astype(int), 0, cols - 2)
    r0 = np.clip(np.floor(gy).astype(int), 0, rows - 2)
    u, v = gx - c0, gy - r0
    h = np.asarray(heights, dtype=np.float64)
    h00, h10, h01, h11 = h[r0, c0], h[r0, c0 + 1], h[r0 + 1, c0], h[r0 + 1, c0 + 1]
    if leaf == 'triangles':
        lower = v <= u
        z = np.where(lower, h00 + (h10 - h00) * u + (h11 - h10) * v,
                     h00 + (h11 - h01) * u + (h01 - h00) * v)
    else:
        z = h00 * (1 - u) * (1 - v) + h10 * u * (1 - v) + h01 * (1 - u) * v + h11 * u * v
    return scale * z


def _fine_area(heights, scale, to_world, subdivision):
    """Float64 world-space area of the bilinear surface, as triangles ``subdivision`` times
    finer than the cells (the mesh's own area is summed in float32)."""
    z = scale * bilinear_samples(heights, subdivision)
    y, x = np.meshgrid(np.linspace(-1, 1, z.shape[0]), np.linspace(-1, 1, z.shape[1]),
                       indexing='ij')
    matrix = np.array(to_world.matrix, dtype=np.float64)
    p = np.stack([x, y, z], -1) @ matrix[:3, :3].T
    p00, p10, p01, p11 = p[:-1, :-1], p[:-1, 1:], p[1:, :-1], p[1:, 1:]
    return 0.5 * (np.linalg.norm(np.cross(p10 - p00, p11 - p00), axis=-1).sum()
                  + np.linalg.norm(np.cross(p11 - p00, p01 - p00), axis=-1).sum())


@pytest.mark.parametrize('leaf', ['triangles', 'bilinear'])
def test_position_sampling_lies_on_the_surface_with_its_density(leaf):
    # mi.Mesh's own had sampled the one degenerate triangle (points on the bounding box's
    # diagonal, a density of ~1e6) and its sample_direction had returned NaN.
    heights = fbm(17, 23, seed=5)
    to_world = (mi.ScalarTransform4f().translate([1, 2, 3]).rotate([0, 0, 1], 30)
                .scale([2, -3, 0.5]))
    field = heightfield(heights, scale=0.4, to_world=to_world, leaf=leaf)
    rng = np.random.default_rng(3)
    count = 100_000
    sample = mi.Point2f(rng.random(count).astype(np.float32),
                        rng.random(count).astype(np.float32))
    ps = field.sample_position(0.0, sample)
    pdf = ps.pdf.numpy()
    local = np.linalg.inv(np.array(to_world.matrix, dtype=np.float64)) @ np.vstack(
        [np.array(ps.p, dtype=np.float64), np.ones(count)])
    np.testing.assert_allclose(local[2], _object_heights(heights, 0.4, leaf, *local[:2]),
                               atol=2e-6)
    np.testing.assert_allclose(np.array(ps.uv), (local[:2] + 1) / 2, atol=1e-6)
    mismatch = np.abs(field.pdf_position(ps).numpy() / pdf - 1) > 1e-5
    assert mismatch.mean() < 1e-4  # only where float32 uv fall across a triangle's edge
    if leaf == 'triangles':  # uniform over the area, as the tessellated mesh's
        mesh = tessellate(heights, 0.4, to_world)
        np.testing.assert_allclose(pdf * mesh.surface_area()[0], 1, rtol=1e-5)
        it = dr.zeros(mi.Interaction3f, count)
        it.p = mi.Point3f(0.5, 1.0, 8.0)
        ds = field.sample_direction(it, sample)
        np.testing.assert_allclose(ds.pdf.numpy(), mesh.pdf_direction(it, ds).numpy(),
                                   rtol=1e-4)
        np.testing.assert_allclose(field.pdf_direction(it, ds).numpy(), ds.pdf.numpy(),
                                   rtol=1e-5)
    else:  # unbiased: E[1 / pdf] is the patches' area (a finely subdivided mesh's)
        area = _fine_area(heights, 0.4, to_world, 16)
        inverse = 1 / pdf.astype(np.float64)
        spread = np.std(inverse) / np.sqrt(count)
        assert abs(np.mean(inverse) - area) < 4 * spread + 1e-5 * area


def test_a_bitmap_of_the_heights_lines_up_with_the_field_through_to_uv():
    # README's recipe: texel centres lie at (c + 0.5) / cols, the samples at c / (cols - 1).
    heights = np.random.default_rng(8).random((9, 13)).astype(np.float32)
    rows, cols = heights.shape
    field = heightfield(heights)
    x, y = np.random.default_rng(9).uniform(-1, 1, (2, 1000)).astype(np.float32)
    rays = mi.Ray3f(mi.Point3f(x, y, 2.0), mi.Vector3f(0, 0, -1))
    si = field.compute_surface_interaction(rays, field.ray_intersect_preliminary(rays))
    assert np.isfinite(si.t.numpy()).all()
    to_uv = mi.ScalarTransform4f().translate([0.5 / cols, 0.5 / rows, 0]).scale(
        [(cols - 1) / cols, (rows - 1) / rows, 1])

    def mismatch(transform):
        texture = mi.load_dict({'type': 'bitmap', 'bitmap': mi.Bitmap(heights), 'raw': True,
                                'to_uv': transform})
        return np.abs(texture.eval_1(si).numpy() - si.p.z.numpy()).max()
    assert mismatch(to_uv) < 1e-5
    assert mismatch(mi.ScalarTransform4f()) > 0.05  # up to half a texel off without it


@pytest.mark.parametrize('last_leaf', ['triangles', 'bilinear'])
def test_several_fields_answer_as_each_field_alone(last_leaf):
    """A scene of several fields of one leaf traces them as one table, each lane walking
    the fields its ray may meet (``mi_heightfield.field_table``); one of mixed leaves
    traces a field only in the packets whose rays may meet its box
    (``SceneGeometry._where_met``). Both compute a field's surface interactions only in the
    packets with a hit on it. The hits, shadow tests and surface interactions must be
    those of every field queried in turn, also for rays along the tiles' shared borders,
    through their corners and grazing the boxes' faces, from near and from 1e4 away."""
    from mi_heightfield.scene import SceneGeometry
    heights = fbm(33, 33, seed=3, amplitude=0.3)
    tiles = {f'tile_{i}{j}': {'type': 'heightfield',
                              'leaf': last_leaf if (i, j) == (1, 1) else 'triangles',
                              'data': tensor(heights[16 * i:16 * i + 17, 16 * j:16 * j + 17]),
                              'to_world': mi.ScalarTransform4f().translate(
                                  [j - 0.5, i - 0.5, 0]).scale([0.5, 0.5, 1])}
             for i in range(2) for j in range(2)}
    scene = mi.load_dict({'type': 'scene', **tiles})
    geometry = SceneGeometry(scene)
    assert len(geometry.fields) == 4
    assert len(geometry.tables) == (last_leaf == 'triangles')
    rng = np.random.default_rng(11)
    count = 6000
    # Targets on the tiles, a third of them on the shared borders x = 0 or y = 0 (and
    # their crossing), and rays grazing the boxes' top at the field's highest sample.
    target = np.stack([rng.uniform(-1, 1, count), rng.uniform(-1, 1, count),
                       rng.uniform(0, 0.3, count)])
    target[0, :count // 6] = 0
    target[1, count // 6:count // 3] = 0
    target[:2, :count // 20] = 0
    direction = rng.normal(size=(3, count))
    direction[2] = -np.abs(direction[2]) - 0.05
    direction[:, count // 3:count // 2] = [[1], [0.3], [0]]  # level, along the box tops
    target[2, count // 3:count // 2] = heights.max() * rng.uniform(0.99, 1.01, count // 6)
    direction /= np.linalg.norm(direction, axis=0)
    distance = np.where(rng.random(count) < 0.2, 1e4, rng.uniform(0.5, 3, count))
    origin = target - distance * direction
    ray = mi.Ray3f(mi.Point3f(origin.astype(np.float32)),
                   mi.Vector3f(direction.astype(np.float32)))
    hits = geometry.ray_intersect_preliminary(ray)
    si = geometry.surface_interaction(ray, hits)
    blocked = geometry.ray_test(ray)
    # Each field alone, in turn, with no test of its box.
    nearest, shape = ray.maxt, dr.zeros(mi.ShapePtr, count)
    prim, alone_blocked = mi.UInt32(0), mi.Bool(False)
    for field in geometry.fields:
        hit = field.ray_intersect_preliminary(mi.Ray3f(ray, nearest))
        closer = dr.isfinite(hit.t) & (hit.t < nearest)
        nearest = dr.select(closer, hit.t, nearest)
        shape, prim = dr.select(closer, hit.shape, shape), dr.select(closer, hit.prim_index, prim)
        alone_blocked |= field.ray_test(ray)
    t = hits.t.numpy()
    assert np.isfinite(t).mean() > 0.5
    np.testing.assert_array_equal(t, np.where(np.isfinite(t), nearest.numpy(), np.inf))
    np.testing.assert_array_equal(hits.prim_index.numpy(), prim.numpy())
    assert dr.all(hits.shape == shape)
    np.testing.assert_array_equal(blocked.numpy(), alone_blocked.numpy())
    for field in geometry.fields:
        mask = hits.shape == mi.ShapePtr(field)
        assert dr.any(mask)
        alone = field.compute_surface_interaction(ray, hits, active=mask)
        for name in ('p', 'n', 'uv', 'dp_du'):
            mine, theirs = getattr(si, name).numpy(), getattr(alone, name).numpy()
            np.testing.assert_array_equal(mine[:, mask.numpy()], theirs[:, mask.numpy()])


#: More fields than Mitsuba's parallel loader can nest on one thread (about 150).
MANY_FIELDS = 400


def test_a_scene_of_hundreds_of_fields_loads_through_the_packages_loaders(tmp_path):
    """Mitsuba's parallel loader nests each field's loading in the one before on a waiting
    thread, and about 150 of them exceeded Python's recursion limit: the package's loaders
    load such scenes one shape after the other, from a dict and from a scene file; plain
    ``mi.load_dict`` loads them too, or refuses them with the fix, never worse."""
    import mi_heightfield
    np.save(tmp_path / 'tile.npy', fbm(5, 5, seed=1))
    offsets = [[2.0 * (index % 20), 2.0 * (index // 20), 0.0] for index in range(MANY_FIELDS)]
    scene = mi_heightfield.load_dict({
        'type': 'scene', **{f'field_{index}': {
            'type': 'heightfield', 'filename': str(tmp_path / 'tile.npy'),
            'to_world': mi.ScalarTransform4f().translate(offset)}
            for index, offset in enumerate(offsets)}})
    assert len(scene.shapes()) == MANY_FIELDS
    shapes = ''.join(f'<shape type="heightfield"><string name="filename" value="tile.npy"/>'
                     f'<transform name="to_world"><translate value="{x}, {y}, 0"/></transform>'
                     f'</shape>' for x, y, _ in offsets)
    (tmp_path / 'many.xml').write_text(f'<scene version="3.0.0">{shapes}</scene>')
    assert len(mi_heightfield.load_file(tmp_path / 'many.xml').shapes()) == MANY_FIELDS
    try:
        plain = mi.load_dict({'type': 'scene', **{
            f'field_{index}': {'type': 'heightfield', 'filename': str(tmp_path / 'tile.npy'),
                               'to_world': mi.ScalarTransform4f().translate(offset)}
            for index, offset in enumerate(offsets)}})
    except RuntimeError as error:
        assert "load the scene with mi_heightfield.load_dict or load_file" in str(error)
    else:
        assert len(plain.shapes()) == MANY_FIELDS
