"""A height field as an ordinary Mitsuba triangle mesh (the Embree reference).

``tessellate(heights, scale, to_world, subdivision=k)`` samples the field's bilinear
surface on a grid ``k`` times finer than the samples and splits every resulting quad
along the diagonal from ``(r, c)`` to ``(r+1, c+1)``. With ``k = 1`` the mesh is exactly the
surface of the ``triangles`` leaf; as ``k`` grows it converges to the ``bilinear`` leaf.
Vertices are in world space (``to_world`` applied in float64 before rounding to
float32), with texture coordinates ``uv = ((x + 1) / 2, (y + 1) / 2)`` as on the shape.
``normals='smooth'`` gives the mesh the shape's smooth shading normals as vertex normals
(computed here in float64, independently of the shape's kernels), and ``flip_normals``
flips them and the faces' normals as the shape's parameter of the same name does.
"""

import numpy as np
import mitsuba as mi


def bilinear_samples(heights, subdivision):
    """The bilinear surface of ``heights`` resampled ``subdivision`` times finer (float64)."""
    h = np.asarray(heights, dtype=np.float64)
    if subdivision == 1:
        return h
    rows, cols = h.shape
    fy = np.linspace(0, rows - 1, (rows - 1) * subdivision + 1)
    fx = np.linspace(0, cols - 1, (cols - 1) * subdivision + 1)
    r0 = np.minimum(fy.astype(np.int64), rows - 2)
    c0 = np.minimum(fx.astype(np.int64), cols - 2)
    v, u = (fy - r0)[:, None], (fx - c0)[None, :]
    h00, h10 = h[r0][:, c0], h[r0][:, c0 + 1]
    h01, h11 = h[r0 + 1][:, c0], h[r0 + 1][:, c0 + 1]
    return (h00 * (1 - u) * (1 - v) + h10 * u * (1 - v) + h01 * (1 - u) * v + h11 * u * v)


def grid_triangles(rows, cols):
    """Vertex indices of the two triangles per quad of a ``rows x cols`` vertex grid.

    Quad ``(r, c)`` becomes ``(r, c), (r, c+1), (r+1, c+1)`` and
    ``(r, c), (r+1, c+1), (r+1, c)``: counter-clockwise seen from +z, so the geometric
    normal points up, and split along the same diagonal as the ``triangles`` leaf.
    """
    r, c = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing='ij')
    v00 = (r * cols + c).ravel()
    v10, v01, v11 = v00 + 1, v00 + cols, v00 + cols + 1
    return np.stack([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)], 1).reshape(-1, 3)


def _unit(vectors):
    return vectors / np.linalg.norm(vectors, axis=-1, keepdims=True)


def sample_normals(heights, scale):
    """Object-space unit normals at the samples, as the shape's ``vertex_normal``.

    Central differences of the heights (one-sided at the border), so the normal at sample
    ``(r, c)`` is ``(-dz/dx, -dz/dy, 1)`` normalised, with ``dx = 2 / (cols - 1)`` and
    ``dy = 2 / (rows - 1)`` between samples: shape (rows, cols, 3), float64.
    """
    h = np.asarray(heights, dtype=np.float64)
    rows, cols = h.shape
    dz_dx = scale * np.gradient(h, axis=1) * (cols - 1) / 2
    dz_dy = scale * np.gradient(h, axis=0) * (rows - 1) / 2
    return _unit(np.stack([-dz_dx, -dz_dy, np.ones_like(h)], -1))


def smooth_normals(heights, scale, matrix, subdivision):
    """World-space vertex normals of the subdivided mesh: the shape's smooth normals.

    The shape interpolates the samples' normals bilinearly and normalises; here the same
    is evaluated at every vertex, then mapped to world space by the inverse transpose of
    ``matrix`` and turned with its determinant's sign, as the geometric normal turns.
    """
    samples = sample_normals(heights, scale)
    local = _unit(np.stack([bilinear_samples(samples[..., axis], subdivision)
                            for axis in range(3)], -1)).reshape(-1, 3)
    linear = matrix[:3, :3]
    return np.sign(np.linalg.det(linear)) * _unit(local @ np.linalg.inv(linear))


def tessellate(heights, scale=1.0, to_world=None, subdivision=1, bsdf=None,
               name='heightfield_mesh', normals='flat', flip_normals=False):
    """A ``mi.Mesh`` of the field ``heights`` (rows, cols) in world space.

    ``normals`` is ``'flat'`` (no vertex normals: shading by the faces' normals) or
    ``'smooth'`` (the shape's smooth normals as vertex normals).
    """
    if subdivision < 1:
        raise ValueError(f"subdivision must be >= 1, got {subdivision}")
    if normals not in ('flat', 'smooth'):
        raise ValueError(f"normals must be 'flat' or 'smooth', got '{normals}'")
    z = scale * bilinear_samples(heights, subdivision)
    rows, cols = z.shape
    u, v = np.meshgrid(np.linspace(0, 1, cols), np.linspace(0, 1, rows))
    points = np.stack([2 * u - 1, 2 * v - 1, z, np.ones_like(z)], -1).reshape(-1, 4)
    matrix = np.eye(4) if to_world is None else np.array(mi.ScalarTransform4f(to_world).matrix,
                                                         dtype=np.float64)
    world = (points @ matrix.T)[:, :3]
    faces = grid_triangles(rows, cols)
    props = mi.Properties()
    props['flip_normals'] = bool(flip_normals)
    if bsdf is not None:
        props['bsdf'] = bsdf
    smooth = normals == 'smooth'
    mesh = mi.Mesh(name, rows * cols, len(faces), props, has_vertex_normals=smooth,
                   has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params['vertex_positions'] = mi.Float(world.astype(np.float32).ravel())
    params['vertex_texcoords'] = mi.Float(np.stack([u, v], -1).astype(np.float32).ravel())
    params['faces'] = mi.UInt32(faces.astype(np.uint32).ravel())
    if smooth:
        params['vertex_normals'] = mi.Float(
            smooth_normals(heights, scale, matrix, subdivision).astype(np.float32).ravel())
    params.update()
    return mesh
