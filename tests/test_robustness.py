"""Hard cases: spawned rays, far origins, degenerate fields, termination, finite outputs."""

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield import reference
from mi_heightfield.terrain import fbm
from mi_heightfield.traversal import iteration_bound

from conftest import camera_rays, heightfield, random_rays, ray_arrays


def reference_t(heights, scale, to_world, ray, leaf):
    o, d, maxt = ray_arrays(ray)
    grid = reference.grid_from_world(*heights.shape, scale, np.array(to_world.matrix))
    return reference.intersect(heights, *reference.rays_to_grid(grid, o, d), tmax=maxt,
                               leaf=leaf)[0]


def assert_finite_interaction(field, ray):
    """No NaN/Inf in t, p, n, uv or the frame of any hit; unit normals."""
    pi = field.ray_intersect_preliminary(ray)
    si = field.compute_surface_interaction(ray, pi)
    hit = np.isfinite(pi.t.numpy())
    assert not np.isnan(pi.t.numpy()).any()
    for name in ('p', 'n', 'uv', 'dp_du', 'dp_dv', 'wi'):
        assert np.isfinite(np.array(getattr(si, name)).T[hit]).all(), name
    for axis in ('s', 't', 'n'):
        vectors = np.array(getattr(si.sh_frame, axis)).T[hit]
        np.testing.assert_allclose(np.linalg.norm(vectors, axis=1), 1, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(np.array(si.n).T[hit], axis=1), 1, atol=1e-4)
    return hit


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_spawned_rays_neither_self_intersect_nor_skip_the_next_ridge(leaf):
    heights = fbm(65, 65, seed=30, amplitude=0.5)
    field = heightfield(heights, leaf=leaf, normals='flat')
    ray = camera_rays([1.4, -1.4, 1.0], [0, 0, 0.1], 96)
    si = field.compute_surface_interaction(ray, field.ray_intersect_preliminary(ray))
    hit = si.is_valid()
    # Mirror reflection and a random hemisphere direction, spawned as after a bounce.
    rng = np.random.default_rng(31)
    cosine = mi.Point2f(rng.uniform(size=(2, dr.width(hit))))
    for wo_local in (mi.reflect(si.wi), mi.warp.square_to_cosine_hemisphere(cosine)):
        spawned = si.spawn_ray(si.to_world(wo_local))
        t = field.trace(spawned, hit).t.numpy()
        t_ref = reference_t(heights, 1.0, mi.ScalarTransform4f(), spawned, leaf)
        valid = hit.numpy()
        # No self-intersection: hits at the origin (t ~ 0) where the reference sees none.
        near = valid & (t < 1e-3) & ~(t_ref < 2e-3)
        assert near.sum() == 0, near.sum()
        # No skipped ridge: the reference hits well beyond the origin, so must we.
        far = valid & (t_ref > 1e-2) & np.isfinite(t_ref)
        assert np.isfinite(t[far]).all()
        assert (np.abs(t[far] - t_ref[far]) <= 1e-4 * t_ref[far] + 1e-5).mean() > 0.999


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_far_origins_and_large_translations(leaf):
    heights = fbm(33, 33, seed=32, amplitude=0.4)
    rng = np.random.default_rng(33)
    for offset in (0.0, 1e4):
        to_world = mi.ScalarTransform4f().translate([offset, -offset, 0.5 * offset])
        field = heightfield(heights, leaf=leaf, to_world=to_world)
        target = np.stack([rng.uniform(-0.9, 0.9, 5000), rng.uniform(-0.9, 0.9, 5000),
                           rng.uniform(0, 0.4, 5000)], -1) + [offset, -offset, 0.5 * offset]
        direction = rng.normal(size=(5000, 3))
        direction[:, 2] = -np.abs(direction[:, 2]) - 0.2
        direction /= np.linalg.norm(direction, axis=1)[:, None]
        origin = target - 1e5 * direction  # 1e5 away from the field
        ray = mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                       d=mi.Vector3f(direction.T.astype(np.float32)))
        result = field.trace(ray)
        t, t_ref = result.t.numpy(), reference_t(heights, 1.0, to_world, ray, leaf)
        assert np.isfinite(t_ref).mean() > 0.3
        assert (np.isfinite(t) == np.isfinite(t_ref)).all()  # entry computed in float64
        both = np.isfinite(t) & np.isfinite(t_ref)
        assert np.percentile(np.abs(t[both] - t_ref[both]) / t_ref[both], 99) < 1e-6
        assert not result.exhausted.numpy().any()
        assert_finite_interaction(field, ray)


@pytest.mark.parametrize('heights, scale', [
    (np.random.default_rng(44).random((9, 11), np.float32), 1e-8),  # 1e-8 high, 2 wide
    # 1e-15 high: the direction's least components, replaced relative to its largest (z, in
    # raw units), had moved rays from afar by cells before the box (all missed).
    (np.random.default_rng(47).random((9, 11), np.float32) + 1, 1e-15),
    (fbm(33, 33, seed=45, amplitude=1e17), 1.0),                    # 1e17 high
])
@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_very_unequal_axes_seen_from_afar(heights, scale, leaf):
    """Rays from 1 to 1000 field widths (or heights) above, vertical and slanted, at fields
    far flatter or far higher than they are wide: the box entry and the direction's reciprocal
    stay exact enough for the float32 stepping (the entry once missed the box, and a
    vertical ray once crossed a cell face it never reaches)."""
    rng = np.random.default_rng(46)
    count = 6000
    high = scale * float(heights.max())
    target = np.stack([rng.uniform(-0.9, 0.9, count), rng.uniform(-0.9, 0.9, count),
                       np.full(count, scale * float(heights.min()))], -1)
    reach = max(high, 1.0) * 10.0 ** rng.uniform(0, 3, count)
    tilt = rng.choice([0.0, 1e-3, 0.3], count)
    aside = tilt * np.minimum(reach, 100)  # a float32 origin far aside would miss anything
    origin = target + np.stack([aside, -0.5 * aside, reach], -1)
    direction = target - origin
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    ray = mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                   d=mi.Vector3f(direction.T.astype(np.float32)))
    field = heightfield(heights, leaf=leaf, scale=scale)
    t = field.trace(ray).t.numpy()
    t_ref = reference_t(heights, scale, mi.ScalarTransform4f(), ray, leaf)
    hit = np.isfinite(t_ref)
    assert hit.mean() > 0.8
    assert (np.isfinite(t) != hit).sum() <= 2  # touches within the slack of an edge
    both = hit & np.isfinite(t)
    np.testing.assert_allclose(t[both], t_ref[both], rtol=1e-5)
    np.testing.assert_array_equal(field.ray_test(ray).numpy(), np.isfinite(t))


def _descending_rays(seed, count, size=1.0):
    """``count`` rays (seeded by ``seed``) aimed down at random points of the box
    ``[-1, 1]^2 x [0, 0.4]`` from 0.5 to 3 units away, the whole scaled by ``size``."""
    rng = np.random.default_rng(seed)
    target = np.stack([rng.uniform(-1, 1, count), rng.uniform(-1, 1, count),
                       rng.uniform(0, 0.4, count)], -1)
    direction = rng.normal(size=(count, 3))
    direction[:, 2] = -np.abs(direction[:, 2]) - 0.1
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    origin = size * (target - rng.uniform(0.5, 3, count)[:, None] * direction)
    return mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                    d=mi.Vector3f(direction.T.astype(np.float32)))


@pytest.mark.parametrize('raw', [1e-12, 1e-15])
@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_shadow_rays_over_tiny_raw_heights_scaled_up(raw, leaf):
    """Raw heights of 1e-12 and 1e-15 scaled back to a field 0.4 high: a ray's grid-space
    d.z is then below the least direction component the stepping keeps, and is replaced
    by a steeper one. The shadow-ray kernel must block exactly the rays the nearest-hit
    one hits (the early judgement of a ray from its ends had taken the replaced slope,
    and blocked 9% of these rays, which pass over the surface)."""
    heights = (raw * fbm(19, 29, seed=5, amplitude=0.4)).astype(np.float32)
    field = heightfield(heights, scale=1 / raw, leaf=leaf)
    ray = _descending_rays(seed=53, count=8000)
    hit = np.isfinite(field.trace(ray).t.numpy())
    hit_ref = np.isfinite(reference_t(heights, 1 / raw, mi.ScalarTransform4f(), ray, leaf))
    assert 0.5 < hit_ref.mean() < 0.95
    assert (hit != hit_ref).sum() <= 2  # touches within the slack of an edge
    np.testing.assert_array_equal(field.ray_test(ray).numpy(), hit)


@pytest.mark.parametrize('height', [0.0, 1e-20, 0.3])
def test_the_search_leaf_finds_a_flat_field(height):
    """A flat field's surface is where a ray enters its cells' height range, so the
    search starts on it, and its box is thinner than the entry's rounding: every ray
    aimed at the plane hits it, where it lies."""
    rng = np.random.default_rng(47)
    count = 4000
    field = heightfield(np.full((9, 9), height, np.float32), leaf='search')
    origin = np.stack([rng.uniform(-2, 2, count), rng.uniform(-2, 2, count),
                       rng.uniform(0.5, 5, count)], -1)
    target = np.stack([rng.uniform(-0.9, 0.9, count), rng.uniform(-0.9, 0.9, count),
                       np.full(count, height)], -1)
    direction = (target - origin) / np.linalg.norm(target - origin, axis=1)[:, None]
    ray = mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                   d=mi.Vector3f(direction.T.astype(np.float32)))
    o, d, _ = ray_arrays(ray)
    np.testing.assert_allclose(field.trace(ray).t.numpy(), (height - o[:, 2]) / d[:, 2],
                               rtol=1e-5)
    assert field.ray_test(ray).numpy().all()


def gy_gx(rows, cols):
    return np.mgrid[0:rows, 0:cols].astype(np.float32)


def degenerate_fields():
    gy, gx = gy_gx(40, 40)
    spike = np.zeros((41, 41), np.float32)
    spike[20, 20] = 1.0
    return {
        'flat': (np.full((17, 17), 0.3, np.float32), 1.0),
        'flat at zero': (np.zeros((17, 17), np.float32), 1.0),
        'flat at 1e-20': (np.full((17, 17), 1e-20, np.float32), 1.0),
        'spike': (spike, 1.0),
        '2x2': (np.array([[0.0, 0.2], [0.5, 0.1]], np.float32), 1.0),
        '2xN strip': (fbm(2, 300, seed=34, amplitude=0.3), 1.0),
        'Nx2 strip': (fbm(300, 2, seed=35, amplitude=0.3), 1.0),
        'non-square': (fbm(7, 131, seed=36, amplitude=0.3), 1.0),
        'tiny range': (fbm(33, 33, seed=37, amplitude=1e-6), 1.0),
        'huge range': (fbm(33, 33, seed=38, amplitude=1e6), 1e-6),
        'negative': (-1 - fbm(33, 33, seed=39), 1.0),
        'negative scale': (fbm(33, 33, seed=40), -0.5),
        'tiny scale': (fbm(33, 33, seed=41) * 1e4, 1e-5),
        'plane': (0.01 * gx - 0.005 * gy, 1.0),
    }


@pytest.mark.parametrize('name', sorted(degenerate_fields()))
@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_degenerate_fields(name, leaf):
    heights, scale = degenerate_fields()[name]
    rng = np.random.default_rng(len(name))
    to_world = mi.ScalarTransform4f()
    field = heightfield(heights, leaf=leaf, scale=scale)
    ray = random_rays(rng, heights, scale, to_world, 20000)
    result = field.trace(ray)
    t, t_ref = result.t.numpy(), reference_t(heights, scale, to_world, ray, leaf)
    assert np.isfinite(t_ref).mean() > 0.05
    leaks = np.isfinite(t_ref) & ~np.isfinite(t)
    assert leaks.mean() < 1e-3, leaks.sum()  # only rays within float32 of an edge
    both = np.isfinite(t) & np.isfinite(t_ref)
    assert np.percentile(np.abs(t[both] - t_ref[both]) / t_ref[both], 99) < 1e-4
    mip = field.mipmap
    assert result.iterations.numpy().max() <= iteration_bound(mip.nx, mip.ny, mip.top)
    assert not result.exhausted.numpy().any()
    assert_finite_interaction(field, ray)


def test_a_very_wide_field():
    """16384 samples across (a 2 x 16384 strip keeps the test small) and 16385 x 3."""
    for shape in ((2, 16384), (16385, 3)):
        heights = fbm(*shape, seed=42, amplitude=0.01)
        field = heightfield(heights, leaf='triangles')
        ray = random_rays(np.random.default_rng(43), heights, 1.0, mi.ScalarTransform4f(), 4000)
        result = field.trace(ray)
        assert not result.exhausted.numpy().any()
        mip = field.mipmap
        assert result.iterations.numpy().max() <= iteration_bound(mip.nx, mip.ny, mip.top)
        assert_finite_interaction(field, ray)


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles', 'search'])
def test_axis_aligned_vertical_and_parallel_rays(leaf):
    heights = fbm(21, 27, seed=44, amplitude=0.5)
    field = heightfield(heights, leaf=leaf)
    rng = np.random.default_rng(45)
    n = 4000
    x, y = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
    zeros, ones = np.zeros(n), np.ones(n)
    cases = {
        'down': (np.stack([x, y, 2 * ones], -1), np.stack([zeros, zeros, -ones], -1)),
        'down -0.0': (np.stack([x, y, 2 * ones], -1), np.stack([-zeros, -zeros, -ones], -1)),
        'up from below': (np.stack([x, y, -ones], -1), np.stack([zeros, zeros, ones], -1)),
        'parallel above': (np.stack([x, y, ones], -1), np.stack([ones, zeros, zeros], -1)),
        'parallel through': (np.stack([-1.5 * ones, y, 0.25 * ones], -1),
                             np.stack([ones, -zeros, zeros], -1)),
        'dy = 0': (np.stack([-1.5 * ones, y, ones], -1),
                   np.stack([ones, zeros, -0.4 * ones], -1) / np.hypot(1, 0.4)),
        'dx = -0.0': (np.stack([x, 1.5 * ones, ones], -1),
                      np.stack([-zeros, -ones, -0.4 * ones], -1) / np.hypot(1, 0.4)),
    }
    for name, (origin, direction) in cases.items():
        ray = mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                       d=mi.Vector3f(direction.T.astype(np.float32)))
        result = field.trace(ray)
        t = result.t.numpy()
        assert not np.isnan(t).any() and not result.exhausted.numpy().any(), name
        if leaf != 'search':
            t_ref = reference_t(heights, 1.0, mi.ScalarTransform4f(), ray, leaf)
            assert not (np.isfinite(t_ref) & ~np.isfinite(t)).any(), f"{name}: leaks"
        assert_finite_interaction(field, ray)


def test_grazing_rays_over_flat_and_sloped_fields():
    """1e-6 rad above the surface: no NaN, no leak through, bounded iterations."""
    rng = np.random.default_rng(46)
    n = 20000
    gy, gx = gy_gx(33, 33)
    for heights in (np.full((33, 33), 0.25, np.float32), (0.25 + 0.004 * gx).astype(np.float32)):
        field = heightfield(heights)
        x0, y = -1.0 * np.ones(n), rng.uniform(-0.9, 0.9, n)
        slope = np.arctan(0.004 * 32 / 2)  # the field's slope along x in object space
        angle = slope if heights.std() > 0 else 0.0
        below = -1e-6  # aim 1e-6 rad into the surface, starting just above it
        direction = np.stack([np.cos(angle + below) * np.ones(n), np.zeros(n),
                              np.sin(angle + below) * np.ones(n)], -1)
        origin = np.stack([x0 - 0.5, y, 0.25 + 1e-6 - 0.5 * np.tan(angle) * np.ones(n)], -1)
        ray = mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                       d=mi.Vector3f(direction.T.astype(np.float32)))
        result = field.trace(ray)
        t, t_ref = result.t.numpy(), reference_t(heights, 1.0, mi.ScalarTransform4f(), ray,
                                                 'bilinear')
        assert np.isfinite(t_ref).mean() > 0.9
        assert not (np.isfinite(t_ref) & ~np.isfinite(t)).any(), "leaks"
        assert not np.isnan(t).any() and not result.exhausted.numpy().any()
        mip = field.mipmap
        assert result.iterations.numpy().max() <= iteration_bound(mip.nx, mip.ny, mip.top)
        assert_finite_interaction(field, ray)


def test_queries_inside_a_dr_jit_call():
    """The traversal and the hit's surface run inside a Dr.Jit call (``dr.switch``), where
    masked-off lanes read zeros: no trap (an integer division by the grid width used to
    raise SIGFPE there), and the same hits as a direct query."""
    heights = fbm(65, 49, seed=8, amplitude=0.3)
    field = heightfield(heights, leaf='triangles')
    ray = random_rays(np.random.default_rng(9), heights, 1.0, mi.ScalarTransform4f(), 4000)
    direct = field.ray_intersect_preliminary(ray)

    def query(o, d, maxt, active):
        pi = field.ray_intersect_preliminary(mi.Ray3f(o, d, maxt), active=active)
        return pi.t, pi.prim_index, field.ray_test(mi.Ray3f(o, d, maxt), active=active)

    # Every second lane calls the query, the others nothing (their outputs are zero).
    calls = mi.UInt32(dr.arange(mi.UInt32, dr.width(ray.o)) & 1)
    t, cell, blocked = dr.switch(calls, [lambda *args: (mi.Float(0), mi.UInt32(0),
                                                         mi.Bool(False)), query],
                                 ray.o, ray.d, ray.maxt, mi.Bool(True))
    odd = (np.arange(dr.width(ray.o)) & 1) == 1
    hit = np.isfinite(direct.t.numpy()) & odd
    assert hit.sum() > 500
    np.testing.assert_array_equal(t.numpy()[odd], direct.t.numpy()[odd])
    np.testing.assert_array_equal(cell.numpy()[hit], direct.prim_index.numpy()[hit])
    np.testing.assert_array_equal(blocked.numpy()[odd], np.isfinite(direct.t.numpy())[odd])


@pytest.mark.parametrize('size', [1e-30, 1e-25, 1e-20, 1e20, 1e30, 1e37, 3e37])
def test_fields_placed_at_extreme_sizes(size):
    """A field scaled by ``to_world`` to 1e-30 .. 3e37 world units: its grid-space ray
    directions are that far from unit length, and the float32 screen of the bilinear leaf
    must find the same cells as at size 1 (the extremum of the ray's gap over a cell, a
    quotient by ``d.x d.y``, had over- or underflowed: 1 ray in 1000 missed its first cell
    and hit a later one, or nothing), as must the stepping (at 1e37 and 3e37 the
    directions, about 1e-36 cells per unit, lay near float32's least normal number, and
    2.3% and 19% of the rays missed their hit before the traversal rescaled them,
    :func:`~mi_heightfield.shape.traversal_t_unit`). From about 1e-34 down the world-space rays
    themselves lose their bits (float32 denormals)."""
    heights = fbm(19, 29, seed=5, amplitude=0.4)
    to_world = mi.ScalarTransform4f().scale(size)
    field = heightfield(heights, to_world=to_world)
    ray = _descending_rays(seed=52, count=20000, size=size)
    result = field.trace(ray)
    t, t_ref = result.t.numpy(), reference_t(heights, 1.0, to_world, ray, 'bilinear')
    hit = np.isfinite(t_ref)
    assert hit.mean() > 0.8
    np.testing.assert_array_equal(np.isfinite(t), hit)
    np.testing.assert_allclose(t[hit], t_ref[hit], rtol=1e-5)
    np.testing.assert_array_equal(field.ray_test(ray).numpy(), hit)
    assert not result.exhausted.numpy().any()
