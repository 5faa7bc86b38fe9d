"""The ``triangles`` leaf against Mitsuba's Embree on the same tessellated field."""

import numpy as np
import pytest

from mi_heightfield.terrain import fbm

from conftest import camera_rays, heightfield, mesh_scene

VIEWS = {
    'oblique': ([1.5, -1.5, 1.1], [0, 0, 0.1]),
    'grazing': ([-0.95, -0.95, 0.36], [1.0, 0.6, 0.22]),  # near the ground, to the horizon
}
WIDTH = 384  # 147456 camera rays per view


def compare(n, view, scale=1.0):
    heights = fbm(n + 1, seed=n, amplitude=0.3)
    ray = camera_rays(*VIEWS[view], WIDTH)
    ours = heightfield(heights, scale=scale, leaf='triangles').trace(ray)
    embree = mesh_scene(heights, scale).ray_intersect_preliminary(ray)
    return ours, ours.t.numpy(), embree.t.numpy()


@pytest.mark.parametrize('n', [256, 1024])
@pytest.mark.parametrize('view', sorted(VIEWS))
def test_triangles_leaf_agrees_with_embree(n, view):
    ours, t, t_embree = compare(n, view)
    hit, hit_embree = np.isfinite(t), np.isfinite(t_embree)
    assert hit_embree.mean() > 0.3
    both = hit & hit_embree
    relative = np.zeros_like(t)
    relative[both] = np.abs(t[both] - t_embree[both]) / t_embree[both]
    # A ray agrees when hit/miss match and hits are within 1e-4 relative distance.
    disagree = (hit != hit_embree) | (relative > 1e-4)
    assert disagree.sum() <= 1e-4 * t.size, f"{disagree.sum()} of {t.size} rays disagree"
    assert np.median(relative[both]) < 1e-6
    assert not ours.exhausted.numpy().any()


def test_surface_interaction_matches_embree_mesh():
    """p, n, uv, dp_du, dp_dv and wi of the triangles leaf equal those of the mesh."""
    import mitsuba as mi
    heights = fbm(33, 41, seed=2)
    to_world = mi.ScalarTransform4f().rotate([0, 0, 1], 20).scale([1, 2, 0.5])
    shape = heightfield(heights, to_world=to_world, leaf='triangles', normals='flat')
    ray = camera_rays([1.5, -1.5, 1.0], [0, 0, 0], 128)
    ours = shape.compute_surface_interaction(ray, shape.ray_intersect_preliminary(ray))
    embree = mesh_scene(heights, 1.0, to_world).ray_intersect(ray)
    hit = np.isfinite(ours.t.numpy()) & np.isfinite(embree.t.numpy())
    assert hit.mean() > 0.5
    def difference(field):
        delta = np.array(getattr(ours, field)) - np.array(getattr(embree, field))
        return np.abs(delta).T[hit].max(1)
    for field, tolerance in [('p', 2e-5), ('uv', 1e-5)]:
        assert difference(field).max() < tolerance, field
    # Normals and tangents jump across cell edges: a hit on an edge (to float32
    # precision) may take either side's, so allow 1 in 1000 to differ.
    for field, tolerance in [('n', 1e-5), ('dp_du', 1e-4), ('dp_dv', 1e-4), ('wi', 1e-4)]:
        assert (difference(field) > tolerance).mean() < 1e-3, field
    assert ours.bsdf().numpy()[np.flatnonzero(hit)[0]] is not None
