"""Rays that break naive traversals: along grid lines, through vertices, on the border."""

import itertools

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield import reference
from mi_heightfield.terrain import fbm

from conftest import heightfield, ray_arrays

COUNT = 70000  # rays per category and leaf: 8 x 2 x 70k = 1.12M (11.2M with --long)
ROWS, COLS = 17, 23


def trace_against_reference(heights, origins, directions, leaf):
    shape = heightfield(heights, leaf=leaf)
    ray = mi.Ray3f(o=mi.Point3f(np.asarray(origins, np.float32).T),
                   d=mi.Vector3f(np.asarray(directions, np.float32).T))
    result = shape.trace(ray)
    o, d, _ = ray_arrays(ray)
    grid = reference.grid_from_world(*heights.shape)
    t_ref = reference.intersect(heights, *reference.rays_to_grid(grid, o, d), leaf=leaf)[0]
    return result, result.t.numpy(), t_ref


def vertices(rng, count):
    c, r = rng.integers(0, COLS, count), rng.integers(0, ROWS, count)
    return -1 + 2 * c / (COLS - 1), -1 + 2 * r / (ROWS - 1)


def unit(v):
    return v / np.linalg.norm(v, axis=1)[:, None]


def surface_point(heights, x, y):
    """Object-space z of the bilinear surface (= the triangles' on edges) at (x, y)."""
    gx = np.clip((x + 1) * (COLS - 1) / 2, 0, COLS - 1)
    gy = np.clip((y + 1) * (ROWS - 1) / 2, 0, ROWS - 1)
    c0, r0 = np.minimum(gx.astype(int), COLS - 2), np.minimum(gy.astype(int), ROWS - 2)
    u, v = gx - c0, gy - r0
    h = heights.astype(np.float64)
    return (h[r0, c0] * (1 - u) * (1 - v) + h[r0, c0 + 1] * u * (1 - v)
            + h[r0 + 1, c0] * (1 - u) * v + h[r0 + 1, c0 + 1] * u * v)


def towards(rng, heights, x, y):
    """Rays from random directions above, aimed at the surface point over (x, y)."""
    count = len(x)
    target = np.stack([x, y, surface_point(heights, x, y)], -1)
    direction = unit(np.stack([rng.normal(size=count), rng.normal(size=count),
                               -rng.uniform(0.05, 1.0, count)], -1))
    return target - direction * rng.uniform(0.5, 3.0, count)[:, None], direction


def from_under(rng, heights, x, y, offset=-1e-2):
    """Rays from under the surface point over (x, y) (0.01 below: far enough that a root
    within the slack of an edge is the same to 1e-3 of the distance), rising in random
    directions: where they come out of the ground is their first crossing. A positive
    ``offset`` starts them above the surface instead."""
    count = len(x)
    origin = np.stack([x, y, surface_point(heights, x, y) + offset], -1)
    direction = unit(np.stack([rng.normal(size=count), rng.normal(size=count),
                               rng.uniform(0.2, 2.0, count)], -1))
    return origin, direction


def cases(rng, heights, count):
    x, y = vertices(rng, count)
    z_start = np.full(count, 2.0)
    slope = rng.uniform(-0.3, 0.0, count)
    ones, zeros = np.ones(count), np.zeros(count)
    diagonal = unit(np.stack([ones * (COLS - 1), ones * (ROWS - 1),
                              rng.uniform(-3, 0, count) * 8], -1))
    # Random points on horizontal / vertical cell edges and on the cells' diagonals.
    along = rng.uniform(0, 1, count)
    edge_x = np.where(along < 0.5, x + along * 2 / (COLS - 1), x)
    edge_y = np.where(along < 0.5, y, y + along * 2 / (ROWS - 1))
    diag_x, diag_y = x + along * 2 / (COLS - 1), y + along * 2 / (ROWS - 1)
    def straight(direction):
        return np.tile(direction, (count, 1))
    return {
        'down through vertices': (np.stack([x, y, z_start], -1), straight([0, 0, -1.0])),
        'down, -0.0 in x and y': (np.stack([x, y, z_start], -1), straight([-0.0, -0.0, -1.0])),
        'up from below': (np.stack([x, y, -z_start], -1), straight([0, 0, 1.0])),
        'along +x on grid lines': (
            np.stack([np.full(count, -1.5), y, rng.uniform(0.5, 1, count)], -1),
            unit(np.stack([ones, zeros, slope], -1))),
        'along -y on grid lines': (
            np.stack([x, np.full(count, 1.5), rng.uniform(0.5, 1, count)], -1),
            unit(np.stack([-zeros, -ones, slope], -1))),
        'along cell diagonals': (np.stack([x, y, np.full(count, 0.6)], -1) - 0.5 * diagonal,
                                 diagonal),
        'at vertices, any direction': towards(rng, heights, x, y),
        'at edges and diagonals, any direction': towards(
            rng, heights,
            *np.where(rng.uniform(size=count) < 0.5, [edge_x, edge_y], [diag_x, diag_y])),
    }


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_no_leaks_on_grid_lines_vertices_and_border(leaf, scale_factor):
    heights = fbm(ROWS, COLS, seed=1, amplitude=0.5)
    for name, (origins, directions) in cases(np.random.default_rng(0), heights,
                                             COUNT * scale_factor).items():
        result, t, t_ref = trace_against_reference(heights, origins, directions, leaf)
        hit_ref = np.isfinite(t_ref)
        assert hit_ref.sum() > 1000, name
        assert not (hit_ref & ~np.isfinite(t)).any(), f"{name}: leaks"
        assert not np.isnan(t).any() and not result.exhausted.numpy().any(), name
        # A ray that touches or skims a convex vertex or edge (these rays are aimed at them)
        # may be reported as a hit there: the in-cell slack accepts the neighbouring
        # patch's root up to ~2e-5 cells past the edge. Nowhere else may we disagree.
        both = hit_ref & np.isfinite(t)
        error = np.abs(np.where(both, t, 0) - np.where(both, t_ref, 0))
        wrong = (~hit_ref & np.isfinite(t)) | (error > 1e-5)
        u, v = result.u.numpy(), result.v.numpy()
        on_edge = ((np.minimum(np.abs(u), np.abs(1 - u)) < 4e-5)
                   | (np.minimum(np.abs(v), np.abs(1 - v)) < 4e-5) | (np.abs(u - v) < 4e-5))
        assert not (wrong & ~on_edge).any(), f"{name}: {(wrong & ~on_edge).sum()} rays disagree"
        assert_any_hit_agrees(heights, origins, directions, leaf, np.isfinite(t), name)


def assert_any_hit_agrees(heights, origins, directions, leaf, hit, name):
    """The shadow-ray kernel (``ray_test``) blocks exactly the rays the nearest-hit one hits."""
    shape = heightfield(heights, leaf=leaf)
    ray = mi.Ray3f(o=mi.Point3f(np.asarray(origins, np.float32).T),
                   d=mi.Vector3f(np.asarray(directions, np.float32).T))
    blocked = shape.ray_test(ray).numpy()
    assert np.array_equal(blocked, hit), f"{name}: any-hit differs on {(blocked != hit).sum()} rays"


def surface_starts(rng, heights, count):
    """Rays that start on the surface (just above it, as Mitsuba's ``spawn_ray`` puts them)
    at vertices, on cell edges, on cell diagonals and on the field's border, going up in
    any direction (shadow and bounce rays), and rays that start just under the surface in
    any direction (refraction into the ground or water): ``(name, origins, directions,
    fewest reference hits)``."""
    x, y = vertices(rng, count)
    along = rng.uniform(0, 1, count)
    points = {
        'vertices': (x, y),
        'cell edges': (np.where(along < 0.5, np.clip(x + along * 2 / (COLS - 1), -1, 1), x),
                       np.where(along < 0.5, y, np.clip(y + along * 2 / (ROWS - 1), -1, 1))),
        'cell diagonals': (np.clip(x + along * 2 / (COLS - 1), -1, 1),
                           np.clip(y + along * 2 / (ROWS - 1), -1, 1)),
        'the border': (np.where(along < 0.5, np.sign(x + 1e-9), x),
                       np.where(along < 0.5, y, np.sign(y + 1e-9))),
    }
    up = unit(np.stack([rng.normal(size=count), rng.normal(size=count),
                        rng.uniform(0.02, 1.0, count)], -1))
    anywhere = unit(rng.normal(size=(count, 3)))
    for where, (px, py) in points.items():
        z = surface_point(heights, px, py)
        yield f'up from {where}', np.stack([px, py, z + 1e-4], -1), up, 500
        yield f'from under {where}', np.stack([px, py, z - 1e-3], -1), anywhere, 500


def parent_maxima(heights, c, r):
    """The maximum over its samples of the 4 x 4 node (level 2) holding cell ``(c, r)``."""
    return np.array([heights[4 * (j // 4):4 * (j // 4) + 5, 4 * (i // 4):4 * (i // 4) + 5].max()
                     for i, j in zip(c, r)], np.float64)


def air_starts(rng, heights, count):
    """Rays from a point inside the box, in the air over a cell, at, just above, just
    below and well above the maximum of the cell's 4 x 4 node: above it a lane starts at
    the root, at or below it in its cell (a camera inside the box). Most descend, a fifth
    rise; some directions lie in a grid plane."""
    c, r = rng.integers(0, COLS - 1, count), rng.integers(0, ROWS - 1, count)
    node_max = parent_maxima(heights, c, r)
    x = -1 + 2 * (c + rng.uniform(0, 1, count)) / (COLS - 1)
    y = -1 + 2 * (r + rng.uniform(0, 1, count)) / (ROWS - 1)
    direction = np.stack([rng.normal(size=count), rng.normal(size=count),
                          rng.uniform(0.02, 1.0, count) * np.where(
                              rng.uniform(size=count) < 0.2, 1, -1)], -1)
    planar = rng.uniform(size=count) < 0.25  # in the plane x = const or y = const
    direction[planar, rng.integers(0, 2, planar.sum())] = 0
    direction = unit(direction)
    high = node_max + 0.5 * (heights.max() - node_max)
    for label, z in (('at', node_max), ('just above', node_max + 1e-6),
                     ('just below', node_max - 1e-6), ('well above', high)):
        yield f'from the air {label} the node maximum', np.stack([x, y, z], -1), direction, 500


def climbing_starts(rng, heights, count):
    """Rays that rise from the surface of a cell and cross into the next cell of the same
    4 x 4 node exactly at, just above or just below that node's maximum: where the
    traversal climbs to the node instead of visiting its other cells (a ray only just
    below must not climb, one only just above must not be lost)."""
    c, r = rng.integers(0, COLS - 1, count), rng.integers(0, ROWS - 1, count)
    node_max = parent_maxima(heights, c, r)
    # Cross the cell's +x face if it stays in the node, else its -x face.
    forward = (c % 4 != 3) & (c + 1 < COLS - 1)
    face = np.where(forward, c + 1, c)
    u, v = rng.uniform(0.05, 0.95, count), rng.uniform(0, 1, count)
    start = np.stack([c + u, r + v], -1)
    def to_world(g):
        return np.stack([-1 + 2 * g[:, 0] / (COLS - 1), -1 + 2 * g[:, 1] / (ROWS - 1)], -1)
    origin_xy = to_world(start)
    z = surface_point(heights, origin_xy[:, 0], origin_xy[:, 1]) + 1e-4
    cross = to_world(np.stack([face.astype(np.float64), r + rng.uniform(0, 1, count)], -1))
    for label, offset in (('at', 0.0), ('just above', 1e-6), ('just below', -1e-6)):
        target = np.stack([cross[:, 0], cross[:, 1], node_max + offset], -1)
        origin = np.stack([origin_xy[:, 0], origin_xy[:, 1], z], -1)
        rising = target[:, 2] > z
        # Most of them rise on into the sky: what counts is that none is lost or invented.
        yield (f'crossing into a sibling {label} the node maximum', origin[rising],
               unit(target - origin)[rising], 50)


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_rays_starting_on_and_under_the_surface(leaf, scale_factor):
    """Rays from inside the box start in their origin's cell (or, from the air above the
    cell's node, at the root): they must agree with the reference as rays from outside do,
    and any-hit with nearest-hit."""
    heights = fbm(ROWS, COLS, seed=4, amplitude=0.5)
    rng = np.random.default_rng(5)
    for name, origins, directions, least_hits in itertools.chain(
            surface_starts(rng, heights, 20000 * scale_factor),
            climbing_starts(rng, heights, 20000 * scale_factor),
            air_starts(rng, heights, 20000 * scale_factor)):
        result, t, t_ref = trace_against_reference(heights, origins, directions, leaf)
        hit, hit_ref = np.isfinite(t), np.isfinite(t_ref)
        assert hit_ref.sum() > least_hits and not result.exhausted.numpy().any(), name
        assert not np.isnan(t).any(), name
        # Only rays that touch the surface within the slack may differ: at their own
        # origin, or where they skim an edge or vertex.
        touching = (np.where(hit_ref, t_ref, np.inf) < 2e-3) | (np.where(hit, t, np.inf) < 2e-3)
        u, v = result.u.numpy(), result.v.numpy()
        on_edge = hit & ((np.minimum(np.abs(u), np.abs(1 - u)) < 4e-5)
                         | (np.minimum(np.abs(v), np.abs(1 - v)) < 4e-5) | (np.abs(u - v) < 4e-5))
        both = hit & hit_ref
        error = np.abs(np.where(both, t, 0) - np.where(both, t_ref, 0))
        wrong = (hit != hit_ref) | (error > 1e-5)
        assert not (wrong & ~touching & ~on_edge).any(), \
            f"{name}: {(wrong & ~touching & ~on_edge).sum()} rays disagree"
        assert_any_hit_agrees(heights, origins, directions, leaf, hit, name)


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_rays_ending_at_their_crossing(leaf, scale_factor):
    """Shadow and nearest-hit rays that end just before or just after the point where they
    first cross the surface, at vertices, on cell edges and inside cells, coming from above
    or out of the ground. A ray that surely crosses a cell's surface is blocked without the
    exact solve, or solved after the loop, and a shadow ray from under the surface that
    comes out of it is blocked before the loop; a crossing beyond the ray's end, or past
    the cell, must never count, and one before it must keep its distance."""
    heights = fbm(ROWS, COLS, seed=6, amplitude=0.5)
    shape = heightfield(heights, leaf=leaf)
    rng = np.random.default_rng(7)
    count = 20000 * scale_factor
    x, y = vertices(rng, count)
    along = rng.uniform(0, 1, count)
    # Where the rays cross, and how many of them must cross away from every edge.
    points = {'vertices': (x, y, 0),
              'cell edges': (np.clip(x + along * 2 / (COLS - 1), -1, 1), y, 0),
              'cell interiors': (np.clip(x + along * 2 / (COLS - 1), -1, 1),
                                 np.clip(y + rng.uniform(0, 1, count) * 2 / (ROWS - 1), -1, 1),
                                 count // 2)}
    for (where, (px, py, inside)), (side, rays) in itertools.product(
            points.items(), (('from above', towards), ('from under', from_under))):
        origins, directions = rays(rng, heights, px, py)
        where = f'{where}, {side}'
        ray = mi.Ray3f(o=mi.Point3f(np.asarray(origins, np.float32).T),
                       d=mi.Vector3f(np.asarray(directions, np.float32).T))
        result = shape.trace(ray)
        t, u, v = result.t.numpy(), result.u.numpy(), result.v.numpy()
        hit = np.isfinite(t)
        assert hit.mean() > 0.8, where
        # Within the slack of a cell's edge two cells' roots may both count, a hair apart.
        on_edge = ((np.minimum(np.abs(u), np.abs(1 - u)) < 4e-5)
                   | (np.minimum(np.abs(v), np.abs(1 - v)) < 4e-5) | (np.abs(u - v) < 4e-5))
        for factor, judged in ((1 - 1e-3, hit | ~hit), (1 - 1e-6, ~on_edge),
                               (1 + 1e-6, ~on_edge), (1 + 1e-3, hit | ~hit)):
            ray.maxt = mi.Float(np.where(hit, t * factor, 10.0).astype(np.float32))
            blocked = shape.ray_test(ray).numpy()
            nearest = shape.trace(ray).t.numpy()
            expected = hit & (factor > 1)
            wrong = judged & ((blocked != expected) | (np.isfinite(nearest) != expected))
            assert judged.sum() >= inside and not wrong.any(), \
                f"{where}, maxt = {factor} t: {wrong.sum()} rays differ"
            kept = judged & expected
            assert np.array_equal(nearest[kept], t[kept]), f"{where}, maxt = {factor} t"


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_shadow_rays_out_of_the_ground(leaf, scale_factor):
    """A shadow ray that starts under the surface and, inside the field, rises above its
    highest point or leaves it above the surface has crossed the surface: it is blocked
    before the loop, with no iteration. Rays that start above the surface, and rays from
    under it that never come out, are traced; all agree with the nearest-hit kernel."""
    heights = fbm(ROWS, COLS, seed=8, amplitude=0.5)
    shape = heightfield(heights, leaf=leaf)
    rng = np.random.default_rng(9)
    count = 20000 * scale_factor
    x, y = vertices(rng, count)  # where both leaves' surfaces are the samples
    for name, offset in (('from under', -1e-2), ('from above', 1e-2)):
        origins, directions = from_under(rng, heights, x, y, offset)
        ray = mi.Ray3f(o=mi.Point3f(origins.astype(np.float32).T),
                       d=mi.Vector3f(directions.astype(np.float32).T))
        result = shape.trace(ray, any_hit=True)
        blocked, iterations = result.hit.numpy(), result.iterations.numpy()
        assert_any_hit_agrees(heights, origins, directions, leaf,
                              np.isfinite(shape.trace(ray).t.numpy()), name)
        # Blocked with no iteration: judged before the loop (rays that miss the box take
        # none either).
        early = blocked & (iterations == 0)
        if name == 'from above':
            assert not early.any(), name
            continue
        # Where each ray is 0.01 above the field's highest sample: over the field or not.
        t_top = (heights.max() + 0.01 - origins[:, 2]) / directions[:, 2]
        over_field = (np.abs(origins[:, :2] + t_top[:, None] * directions[:, :2]) < 0.99).all(1)
        assert over_field.mean() > 0.2 and not blocked.all()
        assert early[over_field].all(), "rays out over the field traced"
        assert (early & ~over_field).sum() > 100, "no ray judged where it leaves the field"
        # Unbounded rays (tmax = inf, not Mitsuba's largest float) are judged alike.
        ray.maxt = mi.Float(np.full(count, np.inf, np.float32))
        unbounded = shape.trace(ray, any_hit=True)
        assert np.array_equal(unbounded.hit.numpy(), blocked)
        assert np.array_equal(unbounded.iterations.numpy() == 0, iterations == 0)


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_extreme_height_ranges(leaf):
    rng = np.random.default_rng(3)
    spike = np.zeros((33, 33), np.float32)
    spike[16, 16] = 1e6
    tiny = fbm(ROWS, COLS, seed=2, amplitude=1e-6)
    count = 20000
    for heights, top in ((spike, 1e6), (tiny, 1e-6)):
        target = np.stack([rng.uniform(-0.3, 0.3, count), rng.uniform(-0.3, 0.3, count),
                           rng.uniform(0, top, count)], -1)
        origin = np.stack([rng.uniform(-3, 3, count), rng.uniform(-3, 3, count),
                           rng.uniform(top, 2 * top, count)], -1)
        result, t, t_ref = trace_against_reference(heights, origin, unit(target - origin), leaf)
        hit_ref = np.isfinite(t_ref)
        assert hit_ref.mean() > 0.1
        assert (hit_ref != np.isfinite(t)).mean() < 1e-3
        both = hit_ref & np.isfinite(t)
        assert np.percentile(np.abs(t[both] - t_ref[both]) / t_ref[both], 99) < 1e-5
        assert not result.exhausted.numpy().any()
