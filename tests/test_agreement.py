"""The image statistics of mi_heightfield.agreement on images with known answers."""

import numpy as np
import pytest

from mi_heightfield.agreement import (interior_pixels, noise_agreement, normal_angles,
                                      normal_equivalent, surface_agreement)


def test_noise_agreement_tells_noise_from_a_bias():
    rng = np.random.default_rng(3)
    def passes(mean):  # 16 passes of a 48 x 64 RGB image, noise 0.1 per pixel
        return mean + 0.1 * rng.standard_normal((16, 48, 64, 3))
    same = noise_agreement(passes(0.5), passes(0.5))
    assert same.tiles == 6 * 8 * 3 and same.within_noise(), same
    assert 0.6 < same.mean_z < 1.0
    biased = noise_agreement(passes(0.5), passes(0.51))  # 2% brighter
    assert biased.failures() and biased.overall_z < -4, biased
    identical = noise_agreement(np.zeros((4, 8, 8, 3)), np.zeros((4, 8, 8, 3)))
    assert identical.max_z == 0 and identical.within_noise()


def test_normal_angles_resolve_tiny_angles():
    a = np.array([[0.0, 0.0, 1.0]], np.float32)
    b = np.array([[1e-5, 0.0, 1.0]], np.float32)  # 1e-5 rad: arccos of the dot gives 0
    np.testing.assert_allclose(normal_angles(a, b), [1e-5], rtol=1e-3)


def images(depth, labels, tilt=0.0):
    normals = np.zeros(depth.shape + (3,))
    normals[..., 0], normals[..., 2] = np.sin(tilt), np.cos(tilt)
    return {'labels': labels, 'depth': depth, 'geo_normal': normals, 'sh_normal': normals}


def test_surface_agreement_counts_hits_depths_and_edges():
    depth = np.tile(np.linspace(10, 11, 8), (6, 1))
    labels = np.zeros((6, 8), int)
    labels[:, 6:] = -1                        # the surface ends at column 6 ...
    other = labels.copy()
    other[0, 5] = -1                          # ... one pixel earlier in the other render
    near = depth * (1 + 1e-6)
    tilted = images(near, other, tilt=0.02)
    tilted['sh_normal'] = images(near, other)['sh_normal']
    result = surface_agreement(images(depth, labels), tilted)
    assert result.pixels == 36 and result.hit_agreement == 35 / 36
    np.testing.assert_allclose([result.depth_median, result.depth_max], 1e-6, rtol=1e-3)
    assert result.geometric_normal.within_tolerance == 0
    np.testing.assert_allclose(result.geometric_normal.max_interior, 0.02, rtol=1e-6)
    assert result.shading_normal.within_tolerance == 1
    inner = interior_pixels(labels, depth)
    assert inner[1:-1, 1:5].all() and not inner[:, 5:].any() and not inner[0].any()
    jump = depth.copy()
    jump[:, 3:] *= 2                          # an occlusion edge between columns 2 and 3
    assert not interior_pixels(labels, jump)[:, 2:4].any()


def test_t_scores_are_reported_as_normal_z_of_the_same_probability():
    # 2.776 is Student's t at a two-sided 5% with 4 degrees of freedom, 1.96 the normal's.
    np.testing.assert_allclose(normal_equivalent([2.776, 3.0, 0.0], [4, 1e7, 7]),
                               [1.96, 3.0, 0.0], atol=2e-3)
    samples = np.abs(np.random.default_rng(3).standard_t(6, 200_000))
    z = normal_equivalent(samples, 6)
    assert np.mean(z) == pytest.approx(np.sqrt(2 / np.pi), abs=0.01)  # the normal's mean |z|
    assert np.mean(z > 3) == pytest.approx(2.7e-3, abs=5e-4)  # the normal's tail


def test_few_passes_of_one_scene_agree_within_noise():
    # As raw t, 4 passes a side exceeded max |z| = 5 among 1,000 tiles every other time.
    rng = np.random.default_rng(11)
    failed = sum(not noise_agreement(rng.normal(size=(4, 80, 80, 3)),
                                     rng.normal(size=(4, 80, 80, 3))).within_noise()
                 for _ in range(40))
    assert failed <= 2
