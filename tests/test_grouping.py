"""Rays of an evaluated wavefront traced in an order grouped by direction: the order is a
permutation by direction bucket within each block, the grouped queries answer exactly
what the plain ones answer, and the grouping is what makes a packet's rays travel alike."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import drjit as dr
import mitsuba as mi

from mi_heightfield import grouping, tensor
from mi_heightfield.scene import SceneGeometry
from mi_heightfield.terrain import fbm

# The field stands with its heights along world y (a y-up scene), so that grouping by
# the world's z instead of the field's up axis would sort by a horizontal component.
Y_UP = mi.ScalarTransform4f().rotate([1, 0, 0], -90).scale([1.0, 1.0, 1.0])
HEIGHTS = fbm(129, 129, seed=5, amplitude=0.3)


def unit_directions(rng, count):
    d = rng.normal(size=(count, 3))
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def test_direction_order_sorts_each_block_by_bucket_stably_inactive_last():
    rng = np.random.default_rng(2)
    count = 3 * grouping.BLOCK + 123  # a last block that is not full
    d = unit_directions(rng, count)
    active = rng.random(count) > 0.2
    axes = [mi.Vector3f(*map(float, axis)) for axis in np.eye(3)]
    order = grouping.direction_order(mi.Vector3f(*d.T.astype(np.float32)), mi.Bool(active),
                                     axes).numpy()
    # The buckets as the sort defines them, computed here in NumPy.
    elevation = np.clip(np.floor((d[:, 2].astype(np.float32) + 1)
                                 * (grouping.ELEVATION_BINS / 2)), 0,
                        grouping.ELEVATION_BINS - 1)
    quadrant = (d[:, 0] >= 0) + 2 * (d[:, 1] >= 0)
    bucket = np.where(active, elevation * grouping.AZIMUTH_BINS + quadrant,
                      grouping.ELEVATION_BINS * grouping.AZIMUTH_BINS)
    assert np.array_equal(np.sort(order), np.arange(count))
    for start in range(0, count, grouping.BLOCK):
        block = order[start:start + grouping.BLOCK]
        assert block.min() >= start and block.max() < start + grouping.BLOCK
        expected = start + np.argsort(bucket[start:start + grouping.BLOCK], kind='stable')
        assert np.array_equal(block, expected)
        assert not active[block[-1]]  # the lanes that trace nothing come last


def test_rays_of_nan_or_infinite_direction_answer_as_the_plain_queries():
    # A NaN direction's elevation bin had stayed NaN through dr.clip: its bucket lay far
    # beyond the sort's, which wrote out of bounds (a segmentation fault), where the plain
    # query answers a miss. In a process of its own, so that a crash fails only this test.
    script = textwrap.dedent("""
        import numpy as np, drjit as dr, mitsuba as mi
        import mi_heightfield
        from mi_heightfield import tensor
        from mi_heightfield.scene import SceneGeometry
        from mi_heightfield.terrain import fbm
        geometry = SceneGeometry(mi.load_dict({'type': 'scene', 'field': {
            'type': 'heightfield', 'data': tensor(fbm(33, 33, seed=1))}}))
        d = np.tile(np.array([[0.1], [0.2], [-1.0]], np.float32), (1, 64))
        d[:, 5], d[:, 9], d[:, 11] = np.nan, np.inf, -np.inf
        ray = mi.Ray3f(mi.Point3f(0, 0, 2), mi.Vector3f(*d))
        active = dr.full(mi.Bool, True, 64)
        dr.eval(ray)
        assert np.array_equal(geometry.ray_test_grouped(ray, active).numpy(),
                              geometry.ray_test(ray, active).numpy())
        assert np.array_equal(geometry.ray_intersect_grouped(ray, active).t.numpy(),
                              geometry.ray_intersect_preliminary(ray, active).t.numpy())
        """)
    package = str(Path(grouping.__file__).parents[1])  # this checkout's, not an installed one
    env = {**os.environ, 'PYTHONPATH': os.pathsep.join(
        [package, *filter(None, [os.environ.get('PYTHONPATH')])])}
    done = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                          timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-2000:]


def scene_with_field_and_sphere():
    return mi.load_dict({
        'type': 'scene',
        'field': {'type': 'heightfield', 'data': tensor(HEIGHTS), 'leaf': 'bilinear',
                  'to_world': Y_UP},
        'ball': {'type': 'sphere', 'center': [0.3, 0.35, -0.2], 'radius': 0.15}})


def surface_rays(geometry, rng, count):
    """Rays from points on the field (camera hits straight down its up axis) in random
    directions, a fifth of them inactive: a wavefront's bounce rays."""
    xz = rng.uniform(-0.95, 0.95, size=(2, count)).astype(np.float32)
    down = mi.Ray3f(mi.Point3f(xz[0], 2.0, xz[1]), mi.Vector3f(0, -1, 0))
    si = geometry.ray_intersect(down)
    ray = si.spawn_ray(mi.Vector3f(*unit_directions(rng, count).T.astype(np.float32)))
    ray.maxt = dr.select(mi.Float(rng.random(count).astype(np.float32)) < 0.5, ray.maxt,
                         mi.Float(0.4))
    active = mi.Bool(rng.random(count) > 0.2) & si.is_valid()
    dr.eval(ray, active)
    return ray, active


def test_grouped_queries_answer_what_the_plain_ones_answer():
    """Nearest hits (of the field and of Embree's sphere) and shadow tests, bit for bit,
    lane by lane; inactive lanes find nothing."""
    geometry = SceneGeometry(scene_with_field_and_sphere())
    ray, active = surface_rays(geometry, np.random.default_rng(3), 2 * grouping.BLOCK + 777)
    plain = geometry.ray_intersect_preliminary(ray, active)
    grouped = geometry.ray_intersect_grouped(ray, active)
    assert np.array_equal(plain.t.numpy(), grouped.t.numpy())
    hits = np.isfinite(grouped.t.numpy())  # what a miss holds besides t is undefined
    assert np.array_equal(plain.prim_index.numpy()[hits], grouped.prim_index.numpy()[hits])
    assert np.array_equal(plain.prim_uv.numpy()[:, hits], grouped.prim_uv.numpy()[:, hits])
    assert (plain.shape == grouped.shape).numpy()[hits].all()
    assert 0.1 < hits.mean() < 0.8 and not hits[~active.numpy()].any()
    blocked = geometry.ray_test_grouped(ray, active).numpy()
    assert np.array_equal(blocked, geometry.ray_test(ray, active).numpy())
    # One mask for all rays, as the plain queries take it.
    assert np.array_equal(geometry.ray_test_grouped(ray, True).numpy(),
                          geometry.ray_test(ray).numpy())
    assert 0.1 < blocked.mean() < 0.8 and not blocked[~active.numpy()].any()


def test_grouping_makes_a_packets_rays_travel_alike():
    """In the wavefront's own order a packet of 16 samples of one point holds rays in
    every direction; grouped, the slowest lane of a packet takes fewer iterations."""
    scene = scene_with_field_and_sphere()
    geometry = SceneGeometry(scene)
    rng = np.random.default_rng(4)
    points = np.repeat(rng.uniform(-0.9, 0.9, size=(2, 2 * grouping.BLOCK // 16)), 16,
                       axis=1).astype(np.float32)
    down = mi.Ray3f(mi.Point3f(points[0], 2.0, points[1]), mi.Vector3f(0, -1, 0))
    si = geometry.ray_intersect(down)
    ray = si.spawn_ray(mi.Vector3f(*unit_directions(rng, points.shape[1]).T.astype(np.float32)))
    active = si.is_valid()
    dr.eval(ray, active)
    field = geometry.fields[0]
    order = grouping.direction_order(ray.d, active, grouping.field_axes(geometry.fields))
    iterations = field.trace(ray, active).iterations.numpy()
    packets = iterations.reshape(-1, 16).max(axis=1).mean()
    grouped_packets = iterations[order.numpy()].reshape(-1, 16).max(axis=1).mean()
    assert grouped_packets < 0.9 * packets
