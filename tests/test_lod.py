"""Level of detail: nodes narrower than ``lod_angle`` are taken as solid boxes.

The boxes contain the surface, so level of detail may only move a hit *earlier* (into a
node's top) and turn misses near silhouettes into hits; it never loses a hit. The error
is bounded by the node's size, and it saves iterations on distant terrain.
"""

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield.terrain import fbm

from conftest import camera_rays, heightfield

PIXEL = np.radians(45.0) / 256


@pytest.fixture(scope='module')
def terrain():
    heights = fbm(513, seed=7, amplitude=0.3)
    rays = camera_rays([1.5, -1.5, 0.6], [0, 0, 0.1], 256)
    exact = heightfield(heights).trace(rays)
    return heights, rays, exact


def test_lod_never_loses_a_hit_and_only_moves_hits_earlier(terrain):
    heights, rays, exact = terrain
    hit, t = exact.hit.numpy(), exact.t.numpy()
    errors, iterations = [], []
    for pixels in (1, 4):
        lod = heightfield(heights, lod_angle=pixels * PIXEL).trace(rays)
        hit_lod, t_lod = lod.hit.numpy(), lod.t.numpy()
        assert not np.any(hit & ~hit_lod)
        assert np.all(t_lod[hit] <= t[hit] * (1 + 1e-5))
        assert np.all((lod.cell_x.numpy() < 512) & (lod.cell_y.numpy() < 512))
        errors.append(np.median((t[hit] - t_lod[hit]) / t[hit]))
        iterations.append(lod.iterations.numpy().mean())
    # One pixel: depth off by well under a pixel's footprint for most rays; coarser
    # levels of detail err more and take fewer iterations than the exact traversal.
    assert errors[0] < 1e-3 < errors[1]
    assert iterations[1] < iterations[0] <= exact.iterations.numpy().mean()


def test_small_lod_angle_is_exact_and_zero_is_the_default(terrain):
    heights, rays, exact = terrain
    tiny = heightfield(heights, lod_angle=1e-9).trace(rays)
    assert np.array_equal(tiny.hit.numpy(), exact.hit.numpy())
    assert np.allclose(tiny.t.numpy(), exact.t.numpy(), rtol=0, atol=0, equal_nan=True)
    assert heightfield(heights, lod_angle=0.0).lod_angle == 0.0


def test_lod_hits_have_a_surface_interaction(terrain):
    heights, rays, _ = terrain
    field = heightfield(heights, lod_angle=4 * PIXEL)
    pi = field.ray_intersect_preliminary(rays)
    si = field.compute_surface_interaction(rays, pi)
    hit = np.isfinite(pi.t.numpy())
    for vector in (si.p, si.n, si.sh_frame.n):
        assert np.all(np.isfinite(np.array(vector)[:, hit]))


def test_lod_hits_face_the_ray(terrain):
    """A box's hit is reported on the surface under the ray's entry point, which may lie on
    a slope turned away from the ray, behind the box's top: such nodes are refined. At 4
    pixels 9.7% of the hits had faced away (diffuse surfaces shaded them black), against
    0.64% of the exact ones (rays under the field's border)."""
    heights, rays, exact = terrain

    def facing_away(field):
        pi = field.ray_intersect_preliminary(rays)
        si = field.compute_surface_interaction(rays, pi)
        hit = np.isfinite(pi.t.numpy())
        return np.mean(np.sum(np.array(si.n) * np.array(rays.d), axis=0)[hit] > 0)
    lod = heightfield(heights, lod_angle=4 * PIXEL)
    assert facing_away(lod) < facing_away(heightfield(heights)) + 3e-3
    assert lod.trace(rays).iterations.numpy().mean() < 0.85 * exact.iterations.numpy().mean()


@pytest.mark.parametrize('angle', [-0.1, float('nan'), 4.0])
def test_bad_lod_angle_is_named(angle):
    with pytest.raises(Exception, match="'lod_angle' must be an angle"):
        heightfield(np.zeros((4, 4)), lod_angle=angle)


def test_rays_under_the_field_do_not_hit_its_boxes():
    """A ray that enters the bounding box through a side below the surface (under the
    sheet) misses the field; level of detail must not count it as hitting a box."""
    heights = fbm(257, seed=3, amplitude=0.3) + 0.2
    heights[0, 0] = 0.0  # the box reaches down to 0, the surface elsewhere stays above 0.2
    count = 512
    y = np.linspace(-0.5, 0.9, count)
    origin = np.stack([np.full(count, -1.5), y, np.full(count, 0.1)], -1)
    rays = mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                    d=mi.Vector3f(np.tile([[1.0], [0.0], [0.0]], count).astype(np.float32)))
    assert not heightfield(heights).trace(rays).hit.numpy().any()
    assert not heightfield(heights, lod_angle=0.05).trace(rays).hit.numpy().any()


def test_lod_changes_few_pixels_at_one_pixel(terrain):
    heights, rays, exact = terrain
    lod = heightfield(heights, lod_angle=PIXEL).trace(rays)
    assert np.mean(lod.hit.numpy() != exact.hit.numpy()) < 2e-3
