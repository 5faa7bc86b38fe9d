"""Property-based tests: random fields, transforms and rays against the float64 reference."""

import numpy as np
from hypothesis import HealthCheck, example, given, settings, strategies as st

import mitsuba as mi
from mi_heightfield import reference

from conftest import heightfield, ray_arrays, long_run_scale

RAYS = 256
SETTINGS = settings(max_examples=40 * long_run_scale(), deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.too_slow])

# Examples the search found while the test and the traversal were developed (grazing
# rays past steep single cells, far translations, anisotropic transforms), kept for good.
REGRESSIONS = [((2, 2, 0, 2.75, 1.0), (0.0, 1.0, 2.0, 0.0)),
               ((5, 7, 1281, 4.0, 1.0), (5.0, 0.5, 0.5, 33.0)),
               ((4, 7, 1, 1.0, 1.0), (0.0, 1.0, 0.5, 17.0)),
               ((7, 7, 67, 4.8125, 1.0), (1.0, 1.5, 1.3125, 4.0))]


def with_regressions(test):
    for field, transform in REGRESSIONS:
        test = example(field, transform)(test)
    return test

fields = st.tuples(st.integers(2, 12), st.integers(2, 12), st.integers(0, 2 ** 16),
                   st.floats(0.05, 5.0), st.sampled_from([1.0, -1.0]))
transforms = st.tuples(st.floats(-180, 180), st.floats(0.3, 3.0), st.floats(0.3, 3.0),
                       st.floats(-50, 50))


def height_and_gradient(heights, gx, gy, leaf):
    """Float64 surface height and (dh/dgx, dh/dgy) at grid points inside cells."""
    cx, cy = np.floor(gx).astype(int), np.floor(gy).astype(int)
    u, v = gx - cx, gy - cy
    h00, h10 = heights[cy, cx].astype(float), heights[cy, cx + 1].astype(float)
    h01, h11 = heights[cy + 1, cx].astype(float), heights[cy + 1, cx + 1].astype(float)
    if leaf == 'triangles':
        lower = v <= u
        su = np.where(lower, h10 - h00, h11 - h01)
        sv = np.where(lower, h11 - h10, h01 - h00)
        return h00 + su * u + sv * v, su, sv
    b, c, d = h10 - h00, h01 - h00, h00 - h10 - h01 + h11
    return h00 + b * u + c * v + d * u * v, b + d * v, c + d * u


def surface_rays(rng, heights, scale, to_world, leaf):
    """Rays towards points of the surface, at least 10 degrees away from its tangent plane.

    Targets lie inside cells, 1% of a cell away from their edges and diagonal, so every
    ray must hit the surface at (or, past a ridge, before) its target.
    """
    rows, cols = heights.shape
    fu, fv = rng.uniform(0.01, 0.99, (2, RAYS))
    fv = np.where(np.abs(fu - fv) < 0.01, np.clip(fu + 0.02, 0, 0.99), fv)
    gx, gy = rng.integers(0, cols - 1, RAYS) + fu, rng.integers(0, rows - 1, RAYS) + fv
    h, slope_x, slope_y = height_and_gradient(heights, gx, gy, leaf)
    grid_from_world = reference.grid_from_world(rows, cols, scale, np.array(to_world.matrix))
    world_from_grid = np.linalg.inv(grid_from_world)
    target = np.stack([gx, gy, h], -1) @ world_from_grid[:3, :3].T + world_from_grid[:3, 3]
    normal = np.stack([-slope_x, -slope_y, np.ones(RAYS)], -1) @ grid_from_world[:3, :3]
    normal /= np.linalg.norm(normal, axis=1)[:, None]
    # A random direction within 80 degrees of the normal, arriving from its side.
    tilt = np.arccos(rng.uniform(np.cos(np.radians(80)), 1, RAYS))
    turn = rng.uniform(0, 2 * np.pi, RAYS)
    helper = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]])
    t1 = np.cross(normal, helper)
    t1 /= np.linalg.norm(t1, axis=1)[:, None]
    t2 = np.cross(normal, t1)
    towards = (normal * np.cos(tilt)[:, None] + np.sin(tilt)[:, None]
               * (t1 * np.cos(turn)[:, None] + t2 * np.sin(turn)[:, None]))
    distance = rng.uniform(0.5, 4.0, RAYS) * np.linalg.norm(world_from_grid[:3, :3], 2)
    origin = target + towards * distance[:, None]
    ray = mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                   d=mi.Vector3f((-towards).T.astype(np.float32)))
    return ray, distance


def check(leaf, field, transform):
    rows, cols, seed, amplitude, sign = field
    angle, sx, sy, shift = transform
    rng = np.random.default_rng(seed)
    heights = (rng.uniform(-1, 1, (rows, cols)) * amplitude).astype(np.float32)
    scale = sign * float(rng.uniform(0.05, 2.0))
    to_world = (mi.ScalarTransform4f().translate([shift, -shift, 0.5 * shift])
                .rotate([0, 0, 1], angle).scale([sx, sy, 1.0]))
    ray, distance = surface_rays(rng, heights, scale, to_world, leaf)
    result = heightfield(heights, scale=scale, to_world=to_world, leaf=leaf).trace(ray)
    t = result.t.numpy()
    o, d, _ = ray_arrays(ray)
    grid = reference.grid_from_world(rows, cols, scale, np.array(to_world.matrix))
    t_ref = reference.intersect(heights, *reference.rays_to_grid(grid, o, d), leaf=leaf)[0]
    # Distances carry the float32 rounding of the ray origin: a few ulps of |o|.
    rounding = 8 * np.finfo(np.float32).eps * (np.abs(o).max(axis=1) + 1)
    assert np.isfinite(t_ref).all() and (t_ref <= distance * (1 + 1e-5) + rounding).all()
    assert np.isfinite(t).all(), f"{(~np.isfinite(t)).sum()} of {RAYS} rays leaked"
    error = np.abs(t - t_ref) - 1e-4 * t_ref - rounding
    assert (error <= 0).mean() >= 0.99, np.sort(error)[-5:]
    assert not result.exhausted.numpy().any()


@SETTINGS
@with_regressions
@given(fields, transforms)
def test_bilinear_leaf_never_leaks(field, transform):
    check('bilinear', field, transform)


@SETTINGS
@with_regressions
@given(fields, transforms)
def test_triangles_leaf_never_leaks(field, transform):
    check('triangles', field, transform)
