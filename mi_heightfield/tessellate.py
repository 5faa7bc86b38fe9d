"""A height field as an ordinary Mitsuba triangle mesh (the Embree reference).

``tessellate(heights, scale, to_world, subdivision=k)`` samples the field's bilinear
surface on a grid ``k`` times finer than the samples and splits every resulting quad
along the diagonal from ``(r, c)`` to ``(r+1, c+1)``. With ``k = 1`` the mesh is exactly the
surface of the ``triangles`` leaf; as ``k`` grows it converges to the ``bilinear`` leaf.
Vertices are in world space (``to_world`` applied in float64 before rounding to
float32), with texture coordinates ``uv = ((x + 1) / 2, (y + 1) / 2)`` as on the shape.

The mesh's shading normals are those of a field with the same parameters
(``normals``, ``flip_normals``), computed here in float64, independently of the shape's
kernels:

* ``'flat'``: none (shading by the faces' normals), as the ``triangles`` leaf with
  ``normals='flat'``;
* ``'smooth'``: the shape's smooth shading normals as vertex normals;
* ``'bilinear'``: the bilinear patches' own normals, as the ``bilinear`` leaf with
  ``normals='flat'``. A patch's normal ``(-dz/dx, -dz/dy, 1)`` is affine in the in-cell
  ``(u, v)`` (``dz/dx`` varies with ``v`` only, ``dz/dy`` with ``u``), and so is its
  image under the inverse transpose of ``to_world``, so the mesh's barycentric
  interpolation of these unnormalised vertex normals is the patch's normal exactly, at
  any ``k``. It jumps across cell edges, so every cell has vertices of its own
  (``(k + 1)^2`` per cell instead of about ``k^2``).

``flip_normals`` flips the vertex and face normals as the shape's parameter of the same
name does. ``interior`` and ``exterior`` media are attached as on the shape, so the
mesh's ``si.target_medium`` is the field's.
"""

import numpy as np
import mitsuba as mi

NORMALS = ('flat', 'smooth', 'bilinear')


def _patches(h, fy, fx, r0, c0):
    """Height and slopes ``dh/dgx``, ``dh/dgy`` (per cell) of the bilinear surface of ``h``
    at grid coordinates ``(fy, fx)`` of cells ``(r0, c0)`` (arrays that broadcast)."""
    v, u = fy - r0, fx - c0
    h00, h10 = h[r0, c0], h[r0, c0 + 1]
    h01, h11 = h[r0 + 1, c0], h[r0 + 1, c0 + 1]
    slope_x = (h10 - h00) * (1 - v) + (h11 - h01) * v
    slope_y = (h01 - h00) * (1 - u) + (h11 - h10) * u
    height = h00 * (1 - u) * (1 - v) + h10 * u * (1 - v) + h01 * (1 - u) * v + h11 * u * v
    return height, slope_x, slope_y


def _fine_grid(rows, cols, subdivision):
    """Grid coordinates ``(fy, fx)`` of the shared vertices of the ``k``-times finer grid and
    the cells ``(r0, c0)`` that hold them (the last cell on the far borders)."""
    fy = np.linspace(0, rows - 1, (rows - 1) * subdivision + 1)[:, None]
    fx = np.linspace(0, cols - 1, (cols - 1) * subdivision + 1)[None, :]
    return fy, fx, np.minimum(fy.astype(np.int64), rows - 2), np.minimum(fx.astype(np.int64),
                                                                         cols - 2)


def bilinear_samples(heights, subdivision):
    """The bilinear surface of ``heights`` resampled ``subdivision`` times finer (float64)."""
    h = np.asarray(heights, dtype=np.float64)
    return _patches(h, *_fine_grid(*h.shape, subdivision))[0]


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


def _world_normals(local, matrix):
    """Object-space normals ``(..., 3)`` in world space: the inverse transpose of
    ``matrix``, turned with its determinant's sign, as the geometric normal turns."""
    linear = matrix[:3, :3]
    return np.sign(np.linalg.det(linear)) * local @ np.linalg.inv(linear)


def _normal(scale, slope_x, slope_y, rows, cols):
    """``(-dz/dx, -dz/dy, 1)`` from slopes per cell: ``dx = 2 / (cols - 1)`` and
    ``dy = 2 / (rows - 1)`` in object space."""
    return np.stack([-scale * slope_x * (cols - 1) / 2, -scale * slope_y * (rows - 1) / 2,
                     np.ones(np.broadcast(slope_x, slope_y).shape)], -1)


def sample_normals(heights, scale):
    """Object-space unit normals at the samples, as the shape's ``vertex_normal``.

    Central differences of the heights (one-sided at the border), so the normal at sample
    ``(r, c)`` is ``(-dz/dx, -dz/dy, 1)`` normalised: shape (rows, cols, 3), float64.
    """
    h = np.asarray(heights, dtype=np.float64)
    return _unit(_normal(scale, np.gradient(h, axis=1), np.gradient(h, axis=0), *h.shape))


def smooth_normals(heights, scale, matrix, subdivision):
    """World-space vertex normals of the subdivided mesh: the shape's smooth normals.

    The shape interpolates the samples' normals bilinearly and normalises; here the same
    is evaluated at every vertex, then mapped to world space (:func:`_world_normals`).
    """
    samples = sample_normals(heights, scale)
    local = _unit(np.stack([bilinear_samples(samples[..., axis], subdivision)
                            for axis in range(3)], -1)).reshape(-1, 3)
    return _unit(_world_normals(local, matrix))


def _cell_vertices(rows, cols, subdivision):
    """Grid coordinates, cells and faces of a mesh whose cells have vertices of their own:
    ``(fy, fx, r0, c0)`` of shape (cells, (k+1)^2) and the faces' vertex indices."""
    k = subdivision
    steps = np.linspace(0, 1, k + 1)
    r0, c0 = (a.reshape(-1, 1) for a in np.meshgrid(np.arange(rows - 1), np.arange(cols - 1),
                                                     indexing='ij'))
    t, s = (a.reshape(1, -1) for a in np.meshgrid(steps, steps, indexing='ij'))
    faces = grid_triangles(k + 1, k + 1)[None] + ((k + 1) ** 2 * np.arange(r0.size))[:, None, None]
    return r0 + t, c0 + s, r0, c0, faces.reshape(-1, 3)


def tessellate(heights, scale=1.0, to_world=None, subdivision=1, bsdf=None,
               name='heightfield_mesh', normals='flat', flip_normals=False, interior=None,
               exterior=None, emitter=None):
    """A ``mi.Mesh`` of the field ``heights`` (rows, cols) in world space.

    ``normals``: ``'flat'``, ``'smooth'`` or ``'bilinear'`` (see the module docstring);
    ``bsdf``, ``interior``, ``exterior`` and ``emitter``: the mesh's BSDF, media and area
    light (``mi.BSDF``, ``mi.Medium``, ``mi.Emitter`` objects, or ``None``; an emitter must
    not be another shape's already).
    """
    if subdivision < 1:
        raise ValueError(f"subdivision must be >= 1, got {subdivision}")
    if normals not in NORMALS:
        raise ValueError(f"normals must be one of {', '.join(NORMALS)}, got '{normals}'")
    h = np.asarray(heights, dtype=np.float64)
    rows, cols = h.shape
    if normals == 'bilinear':
        fy, fx, r0, c0, faces = _cell_vertices(rows, cols, subdivision)
    else:
        fy, fx, r0, c0 = _fine_grid(rows, cols, subdivision)
        faces = grid_triangles(fy.size, fx.size)
    z, slope_x, slope_y = _patches(h, fy, fx, r0, c0)
    u, v = np.broadcast_arrays(fx / (cols - 1), fy / (rows - 1))
    points = np.stack([2 * u - 1, 2 * v - 1, scale * z, np.ones_like(z)], -1).reshape(-1, 4)
    matrix = np.eye(4) if to_world is None else np.array(mi.ScalarTransform4f(to_world).matrix,
                                                         dtype=np.float64)
    world = (points @ matrix.T)[:, :3]
    props = mi.Properties()
    props['flip_normals'] = bool(flip_normals)
    for key, value in (('bsdf', bsdf), ('interior', interior), ('exterior', exterior),
                       ('emitter', emitter)):
        if value is not None:
            props[key] = value
    mesh = mi.Mesh(name, len(world), len(faces), props, has_vertex_normals=normals != 'flat',
                   has_vertex_texcoords=True)
    params = mi.traverse(mesh)
    params['vertex_positions'] = mi.Float(world.astype(np.float32).ravel())
    params['vertex_texcoords'] = mi.Float(np.stack([u, v], -1).astype(np.float32).ravel())
    params['faces'] = mi.UInt32(faces.astype(np.uint32).ravel())
    if normals == 'smooth':
        params['vertex_normals'] = mi.Float(
            smooth_normals(h, scale, matrix, subdivision).astype(np.float32).ravel())
    elif normals == 'bilinear':
        local = _normal(scale, slope_x, slope_y, rows, cols).reshape(-1, 3)
        params['vertex_normals'] = mi.Float(
            _world_normals(local, matrix).astype(np.float32).ravel())
    params.update()
    return mesh
