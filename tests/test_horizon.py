"""Camera rays started at their horizon table's bound (mi_heightfield.horizon): the same
hits, bit for bit, as from the box's entry, for every kind of view; the bound never lies
beyond a hit; rays the table cannot serve keep their start."""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi
from mi_heightfield import horizon, preview
from mi_heightfield.horizon import PinholeView

from conftest import heightfield, launched_kernels


def _fields(rng):
    """Fields a camera's bound must hold on: rough noise, a single one-sample spike on a
    flat plane (it hides behind nothing), a flat field, terraces (many equal maxima),
    and a field of huge heights."""
    noise = rng.random((48, 64)).astype(np.float32)
    spike = np.zeros((40, 40), np.float32)
    spike[17, 23] = 1.0
    terraces = np.floor(np.add.outer(np.arange(33), np.arange(33)) / 6).astype(np.float32)
    return {'noise': (noise, 0.3), 'spike': (spike, 0.5), 'flat': (np.zeros((16, 16), np.float32), 1.0),
            'terraces': (terraces, 0.05), 'huge': (noise * 1e6, 1e-6)}


#: Cameras (origin, target): beside the field low and high, inside its box low over the
#: field, over it looking down steeply, under it looking up, and far away.
CAMERAS = {'beside low': ([2.2, -2.0, 0.35], [0, 0.1, 0.0]),
           'beside high': ([1.5, 1.9, 1.6], [0, 0, 0]),
           'inside low': ([0.05, -0.6, 0.12], [0.1, 0.8, 0.0]),
           'over, steep': ([0.2, 0.1, 1.2], [0.25, 0.15, 0.0]),
           'under': ([0.3, -0.2, -0.4], [0.0, 0.3, 0.2]),
           'far': ([40.0, -35.0, 9.0], [0, 0, 0])}


def _traced(shape, rays, view):
    """``(t, hit, x, y)`` of ``rays``' hits, ``x`` and ``y`` the hit's grid position (its
    cell plus its ``(u, v)``)."""
    result = shape.trace(rays, view=view)
    dr.eval(result.t, result.u, result.v, result.cell_x, result.cell_y)
    return (np.array(result.t), np.array(result.hit),
            np.array(result.cell_x) + np.array(result.u, np.float64),
            np.array(result.cell_y) + np.array(result.v, np.float64))


def _assert_same_hits(plain, started):
    """The same hit flags and hit points, nearly all distances bit for bit: a hit on a
    cell's edge or vertex may be named by either cell, within the leaves' slack, and
    solved there to a distance an ulp or so apart."""
    np.testing.assert_array_equal(plain[1], started[1])
    np.testing.assert_allclose(plain[0], started[0], rtol=1e-6)
    assert np.mean(plain[0] == started[0]) > 0.99
    for a, b in zip(plain[2:], started[2:]):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-4)


def _camera_and_vertex_rays(sensor, shape, heights, rng, count=4000):
    """The sensor's rays at random film positions, and its rays through sample points
    (grid vertices) and edge midpoints of the field, from its position."""
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(rng.random((2, count)).astype(np.float32)),
                               mi.Point2f(0.5))
    rows, cols = heights.shape
    iy, ix = rng.integers(0, rows, count), rng.integers(0, cols, count)
    half = rng.integers(0, 2, (2, count)) * 0.5
    x = np.minimum(ix + half[0], cols - 1) / (cols - 1) * 2 - 1
    y = np.minimum(iy + half[1], rows - 1) / (rows - 1) * 2 - 1
    z = heights[iy, ix] * float(shape.scale[0])
    origin = np.array(sensor.world_transform().translation(), np.float64).ravel()
    direction = np.stack([x, y, z], 1) - origin
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    o = np.concatenate([np.array(ray.o, np.float64).T, np.tile(origin, (count, 1))])
    d = np.concatenate([np.array(ray.d, np.float64).T, direction])
    return mi.Ray3f(mi.Point3f(o.T.astype(np.float32)), mi.Vector3f(d.T.astype(np.float32)))


def _starts(shape, table, rays):
    """``table``'s starts of world-space ``rays`` (world units of t) and where it has one."""
    o = shape._grid_from_world @ mi.Point3d(rays.o)
    d = shape._grid_from_world @ mi.Vector3d(rays.d)
    unit = 1.0
    if shape._t_unit is not None:  # the traversal's t in units of the world's
        d, unit = d * shape._t_unit[0], shape._t_unit[1]
    start, bounded = table.starts(o, d)
    return np.array(start) * unit, np.array(bounded)


@pytest.mark.parametrize('field', ['noise', 'spike', 'flat', 'terraces', 'huge'])
@pytest.mark.parametrize('camera', list(CAMERAS))
def test_the_same_hits_from_the_bound(field, camera, rng):
    heights, scale = _fields(rng)[field]
    shape = heightfield(heights, scale=scale)
    sensor = preview.perspective_sensor(*CAMERAS[camera], 64, 48, 50.0)
    view = PinholeView.of(sensor)
    assert view is not None
    rays = _camera_and_vertex_rays(sensor, shape, heights, rng)
    plain = _traced(shape, rays, None)
    _assert_same_hits(plain, _traced(shape, rays, view))
    table = shape.horizon_table(view)
    if table is None:  # a view the table does not serve: straight down
        assert camera == 'over, steep'
        return
    start, bounded = _starts(shape, table, rays)
    hit = plain[1]
    assert np.all(start[hit] <= plain[0][hit])
    assert np.mean(bounded[:4000]) > 0.9  # the camera's own rays are served
    if camera in ('beside low', 'far') and field != 'flat':
        assert np.median(start[hit] / plain[0][hit]) > 0.5  # and started well inside


def test_rays_off_the_viewpoint_keep_their_start(rng):
    heights, scale = _fields(rng)['noise']
    shape = heightfield(heights, scale=scale)
    sensor = preview.perspective_sensor([2.0, -2.0, 0.5], [0, 0, 0], 32, 24, 50.0)
    view = PinholeView.of(sensor)
    ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f(rng.random((2, 500)).astype(np.float32)),
                               mi.Point2f(0.5))
    shifted = mi.Ray3f(ray.o + mi.Vector3f(0, 0, 0.01), ray.d)
    start, bounded = _starts(shape, shape.horizon_table(view), shifted)
    assert not np.any(bounded) and np.all(start == 0)
    _assert_same_hits(_traced(shape, shifted, None), _traced(shape, shifted, view))


def test_views_of_sensors():
    perspective = preview.perspective_sensor([2.0, -2.0, 0.5], [0, 0, 0], 32, 24, 50.0)
    view = PinholeView.of(perspective)
    np.testing.assert_allclose(view.position, [2.0, -2.0, 0.5], atol=1e-6)
    assert view.directions.shape == (horizon.FRUSTUM_SAMPLES ** 2, 3)
    to_world = mi.ScalarTransform4f().look_at(origin=[2, -2, 0.5], target=[0, 0, 0], up=[0, 0, 1])
    film = {'type': 'hdrfilm', 'width': 16, 'height': 12}
    thin = mi.load_dict({'type': 'thinlens', 'aperture_radius': 0.05, 'focus_distance': 3,
                         'to_world': to_world, 'film': film})
    ortho = mi.load_dict({'type': 'orthographic', 'to_world': to_world, 'film': film})
    assert PinholeView.of(thin) is None and PinholeView.of(ortho) is None


def test_the_table_follows_the_heights_and_the_camera(rng):
    """An update of the heights (a wall raised in front of the camera) and a camera that
    turns make new tables: the hits stay those of the plain traversal."""
    heights = (0.1 * rng.random((32, 32))).astype(np.float32)
    shape = heightfield(heights)
    scene = mi.load_dict({'type': 'scene', 'field': shape})
    sensor = preview.perspective_sensor([0.0, -2.5, 0.3], [0, 0.5, 0], 48, 32, 40.0)
    rays = _camera_and_vertex_rays(sensor, shape, heights, rng, 2000)
    view = PinholeView.of(sensor)
    first = shape.horizon_table(view)
    wall = heights.copy()
    wall[5, :] = 0.9
    params = mi.traverse(scene)
    params['field.data'] = mi.TensorXf(wall[..., None])
    params.update()
    assert shape.horizon_table(view) is not first
    _assert_same_hits(_traced(shape, rays, None), _traced(shape, rays, view))
    turned = PinholeView.of(preview.perspective_sensor([0.0, -2.5, 0.3], [0.6, 0.5, 0], 48,
                                                       32, 40.0))
    assert shape.horizon_table(turned) is not shape.horizon_table(view)


def render_without_tables(scene, spp, seed):
    """The scene's image with no camera seen as a pinhole, so that no horizon table is
    made and every camera ray starts at the box's entry."""
    of = PinholeView.of
    try:
        PinholeView.of = staticmethod(lambda sensor: None)
        return np.array(mi.render(scene, spp=spp, seed=seed))
    finally:
        PinholeView.of = staticmethod(of)


def test_a_render_with_and_without_the_table():
    """hf_path's camera rays start at the table's bound in a render: the image is the one
    rendered without it (to the float rounding of kernels compiled apart)."""
    rng = np.random.default_rng(7)
    heights = (0.3 * rng.random((64, 64))).astype(np.float32)
    to_world = mi.ScalarTransform4f().look_at(origin=[1.8, -1.6, 0.5], target=[0, 0, 0],
                                              up=[0, 0, 1])
    scene = mi.load_dict({
        'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 3},
        'sensor': {'type': 'perspective', 'fov': 45, 'to_world': to_world,
                   'film': {'type': 'hdrfilm', 'width': 40, 'height': 30},
                   'sampler': {'type': 'independent', 'sample_count': 4}},
        'sun': {'type': 'directional', 'direction': [-0.4, 0.3, -0.6]},
        'sky': {'type': 'constant', 'radiance': 0.2},
        'field': {'type': 'heightfield', 'data': mi.TensorXf(heights[..., None])}})
    field = scene.shapes()[0]
    with_table = np.array(mi.render(scene, spp=4, seed=3))
    assert field._horizon is not None  # the pass made the table
    np.testing.assert_allclose(with_table, render_without_tables(scene, spp=4, seed=3),
                               rtol=1e-5, atol=1e-6)


def test_a_moving_camera_makes_its_tables_with_the_same_kernels():
    """Each position of a camera animated through ``mi.traverse`` makes a new table, by the
    same kernels as the last (the view's layout is passed as opaque values), and renders
    what the traversal from the box's entry renders."""
    rng = np.random.default_rng(11)
    heights = (0.3 * rng.random((48, 40))).astype(np.float32)
    scene = mi.load_dict({
        'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 2},
        'sensor': {'type': 'perspective', 'fov': 50,
                   'film': {'type': 'hdrfilm', 'width': 24, 'height': 16}},
        'sun': {'type': 'directional', 'direction': [-0.4, 0.3, -0.6]},
        'field': {'type': 'heightfield', 'data': mi.TensorXf(heights[..., None])}})
    field, params = scene.shapes()[0], mi.traverse(scene)
    launched, keys = [], []
    for origin in ([1.8, -1.6, 0.5], [-1.5, -1.9, 0.8], [0.3, 2.2, 0.35]):
        params['sensor.to_world'] = mi.ScalarTransform4f().look_at(
            origin=origin, target=[0, 0, 0], up=[0, 0, 1])
        params.update()
        launched.append(launched_kernels(lambda: dr.eval(mi.render(scene, spp=2, seed=1))))
        keys.append(field._horizon[0])
    assert len(set(keys)) == 3
    assert launched[0] and launched[1] == launched[0] and launched[2] == launched[0]
    with_table = np.array(mi.render(scene, spp=2, seed=1))
    np.testing.assert_allclose(with_table, render_without_tables(scene, spp=2, seed=1),
                               rtol=1e-5, atol=1e-6)
