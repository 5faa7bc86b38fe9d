"""The exact bilinear leaf, and its smooth normals, are the limit of ever finer tessellations
of the same field."""

import numpy as np
import drjit as dr

import mitsuba as mi
from mi_heightfield.terrain import fbm
from mi_heightfield.tessellate import smooth_normals, tessellate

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


MIRRORED = mi.ScalarTransform4f().rotate([0, 0, 1], 30).scale([1.5, -0.8, 0.6])


def test_mesh_vertex_normals_are_the_fields_smooth_normals():
    """tessellate's NumPy normals at every vertex of a 3 x 3 subdivision equal the shape's
    smooth shading normals evaluated there by its own kernels (mirroring transform)."""
    heights, scale, k = fbm(17, 23, seed=5, amplitude=0.4), 0.7, 3
    field = heightfield(heights, scale=scale, to_world=MIRRORED)
    rows, cols = (np.array(heights.shape) - 1) * k + 1
    gy, gx = (a.ravel() / k for a in np.meshgrid(np.arange(rows), np.arange(cols),
                                                  indexing='ij'))
    ix = np.minimum(gx.astype(int), heights.shape[1] - 2)
    iy = np.minimum(gy.astype(int), heights.shape[0] - 2)
    pi = dr.zeros(mi.PreliminaryIntersection3f, gx.size)
    pi.t = mi.Float(np.ones(gx.size, np.float32))
    pi.prim_index = mi.UInt32((iy * (heights.shape[1] - 1) + ix).astype(np.uint32))
    pi.prim_uv = mi.Point2f((gx - ix).astype(np.float32), (gy - iy).astype(np.float32))
    ray = mi.Ray3f(mi.Point3f(0, 0, 5), mi.Vector3f(0, 0, -1))
    ours = np.array(field.compute_surface_interaction(ray, pi).sh_frame.n).T
    matrix = np.array(MIRRORED.matrix, dtype=np.float64)
    np.testing.assert_allclose(smooth_normals(heights, scale, matrix, k), ours, atol=2e-6)


def test_smooth_flipped_field_matches_its_fine_mesh():
    """Shading and geometric normals of a flipped, mirrored field against its k = 16 mesh."""
    heights = fbm(17, 23, seed=5, amplitude=0.4)
    field = heightfield(heights, to_world=MIRRORED, flip_normals=True)
    mesh = mi.load_dict({'type': 'scene', 'mesh': tessellate(
        heights, 1.0, MIRRORED, 16, normals='smooth', flip_normals=True)})
    ray = camera_rays([1.2, -1.4, 1.3], [0, 0, 0], 64)
    ours = field.compute_surface_interaction(ray, field.ray_intersect_preliminary(ray))
    theirs = mesh.ray_intersect(ray)
    hit = np.isfinite(ours.t.numpy()) & np.isfinite(theirs.t.numpy())
    assert hit.mean() > 0.5
    def normals(si):
        return np.array(si.n).T[hit], np.array(si.sh_frame.n).T[hit]
    (n, sh), (n_mesh, sh_mesh) = normals(ours), normals(theirs)
    assert np.median(np.abs(sh - sh_mesh).max(1)) < 1e-4
    assert (np.sum(n * n_mesh, 1) > 0.99).all()


def test_bilinear_mesh_normals_are_the_patches_own_at_any_subdivision():
    """normals='bilinear': a flat-normal bilinear field's shading normal, exactly, even on
    the k = 1 mesh. Vertical rays meet both surfaces at the same (x, y) (MIRRORED keeps z
    apart from x and y), where the patch's normal is the same on both."""
    heights = fbm(17, 23, seed=5, amplitude=0.4)
    field = heightfield(heights, scale=0.7, to_world=MIRRORED, normals='flat',
                        flip_normals=True)
    rng = np.random.default_rng(3)
    xy = rng.uniform(-1, 1, (2, 4096)) * 0.98
    matrix = np.array(MIRRORED.matrix, dtype=np.float64)
    origins = matrix[:3, :2] @ xy + np.array([[0], [0], [5]])
    ray = mi.Ray3f(mi.Point3f(origins.astype(np.float32)), mi.Vector3f(0, 0, -1))
    ours = field.compute_surface_interaction(ray, field.ray_intersect_preliminary(ray))
    expected = np.array(ours.sh_frame.n).T
    for k in (1, 3):
        mesh = mi.load_dict({'type': 'scene', 'mesh': tessellate(
            heights, 0.7, MIRRORED, k, normals='bilinear', flip_normals=True)})
        theirs = np.array(mesh.ray_intersect(ray).sh_frame.n).T
        np.testing.assert_allclose(theirs, expected, atol=1e-6)
    faces = np.array(mesh.ray_intersect(ray).n).T  # the k = 3 facets: first order only
    assert np.abs(faces - expected).max() > 1e-3
