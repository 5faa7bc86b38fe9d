"""The exact bilinear leaf is the limit of ever finer tessellations of the same field."""

import numpy as np

from mi_heightfield.terrain import fbm

from conftest import camera_rays, heightfield, mesh_scene


def test_bilinear_error_shrinks_with_mesh_subdivision():
    heights = fbm(65, 49, seed=11, amplitude=0.4)
    ray = camera_rays([1.4, -1.6, 1.2], [0, 0, 0.1], 256)
    t = heightfield(heights, leaf='bilinear').trace(ray).t.numpy()
    medians, p90s = [], []
    for k in (1, 2, 4, 8):
        t_mesh = mesh_scene(heights, subdivision=k).ray_intersect_preliminary(ray).t.numpy()
        both = np.isfinite(t) & np.isfinite(t_mesh)
        relative = np.abs(t[both] - t_mesh[both]) / t_mesh[both]
        medians.append(np.median(relative))
        p90s.append(np.percentile(relative, 90))
    # Piecewise-linear interpolation error falls like 1/k^2: at least 2x per halving.
    for coarse, fine in zip(medians, medians[1:]):
        assert fine < coarse / 2, medians
    for coarse, fine in zip(p90s, p90s[1:]):
        assert fine < coarse / 2, p90s
    assert medians[-1] < medians[0] / 20
