"""The ``heightfield`` plugin as users meet it: dict, file and XML entry points, errors."""

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield import tensor
from mi_heightfield.terrain import fbm, jacksboro_dem, jacksboro_extent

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
