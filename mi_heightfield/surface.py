"""Local geometry of a hit: position, tangents and normal on the leaf's surface.

Given the cell ``(ix, iy)`` and in-cell ``(u, v)`` of a hit, this evaluates the very surface
the leaf intersected (the bilinear patch, or the cell's triangle for the ``triangles``
leaf) in object space, where ``x = -1 + 2 gx / nx``, ``y = -1 + 2 gy / ny`` and
``z = scale * h``. Derivatives are with respect to the field's texture coordinates
``U = gx / nx`` and ``V = gy / ny``, so ``dp_du`` and ``dp_dv`` follow bitmap textures.

The grid's sizes enter the kernels as opaque values (:func:`grid_sizes`), as they do the
traversal's: a field of another size (a frame of a resized sequence) renders with the
kernels already compiled. The functions read a mipmap, or a table's fields one per lane
(:class:`LaneGrids`).
"""

import drjit as dr
import mitsuba as mi

from .leaf import bilinear_coefficients, bilinear_height
from .mipmap import tile_column, tile_row, tiled_index


class LaneGrids:
    """The samples of a table's fields (:mod:`mi_heightfield.field_table`) as the functions
    here read a mipmap's, each lane in its own field: ``samples`` all fields' tiles one
    after the other, and per lane its field's sizes ``nx``, ``ny`` (floats), sample tiles
    per row (unsigned) and ``base``, where its samples start."""

    def __init__(self, samples, nx, ny, sample_tiles, base):
        self.samples, self.sizes, self.base = samples, (nx, ny, sample_tiles), base


def grid_sizes(mip):
    """``(nx, ny, sample tiles per row)`` of ``mip`` as opaque Dr.Jit values: floats for
    the sizes, an unsigned integer for the tiles (literals would compile a kernel per
    size); a :class:`LaneGrids`' own, per lane."""
    if isinstance(mip, LaneGrids):
        return mip.sizes
    return (dr.opaque(mi.Float, mip.nx), dr.opaque(mi.Float, mip.ny),
            dr.opaque(mi.UInt32, mip.sample_tiles))


def _base(mip):
    """Where ``mip``'s samples start in its ``samples``: a :class:`LaneGrids`' per lane,
    ``None`` (at 0) for a mipmap."""
    return mip.base if isinstance(mip, LaneGrids) else None


def cell_corners(samples, sample_tiles, ix, iy, active=True, base=None):
    """Corner heights ``(h00, h10, h01, h11)`` of cell ``(ix, iy)`` from a mipmap's tiled
    ``samples``, ``sample_tiles`` tiles per row (see :mod:`mi_heightfield.mipmap`), which
    start at ``base`` in ``samples`` (a table of fields'; ``None``: at 0)."""
    ix, iy, sample_tiles = mi.UInt32(ix), mi.UInt32(iy), mi.UInt32(sample_tiles)
    x0, x1 = tile_column(ix), tile_column(ix + 1)
    y0, y1 = tile_row(iy, sample_tiles), tile_row(iy + 1, sample_tiles)
    if base is not None:
        y0, y1 = y0 + base, y1 + base
    return tuple(dr.gather(mi.Float, samples, y + x, active)
                 for y, x in ((y0, x0), (y0, x1), (y1, x0), (y1, x1)))


def hit_corners(mip, ix, iy, active=True, heights=None, sizes=None):
    """Corner heights ``(h00, h10, h01, h11)`` of cell ``(ix, iy)`` for the hit's geometry:
    from the tiles of ``mip`` (a mipmap or :class:`LaneGrids`), or from ``heights`` (the
    row-major ``data`` whose gradients are tracked, see :func:`sample_height`)."""
    if heights is None:
        return cell_corners(mip.samples, (sizes or grid_sizes(mip))[2], ix, iy, active,
                            _base(mip))
    ix, iy = mi.UInt32(ix), mi.UInt32(iy)
    return tuple(sample_height(mip, iy + dy, ix + dx, active, sizes, heights)
                 for dy, dx in ((0, 0), (0, 1), (1, 0), (1, 1)))


def height_and_slopes(leaf, corners, u, v):
    """Raw height and its derivatives ``dh/du``, ``dh/dv`` (per cell unit) at ``(u, v)``."""
    h00, h10, h01, h11 = corners
    if leaf == 'triangles':
        lower = v <= u
        slope_u = dr.select(lower, h10 - h00, h11 - h01)
        slope_v = dr.select(lower, h11 - h10, h01 - h00)
        return dr.fma(slope_v, v, dr.fma(slope_u, u, h00)), slope_u, slope_v
    coefficients = bilinear_coefficients(*corners)
    _, b, c, d = coefficients
    return bilinear_height(coefficients, u, v), dr.fma(d, v, b), dr.fma(d, u, c)


def in_cell(x):
    """The in-cell coordinate ``x`` clamped to ``[0, 1]``, where its derivative is kept:
    the traversal's hits lie up to 2e-5 outside their cell (float rounding), where
    ``dr.clip``'s zero derivative had held the point still while its distance moved along
    the ray (1 hit in 15,000 of a 64^2 field, its point's derivative off by up to 5.7)."""
    if not dr.grad_enabled(x):
        return dr.clip(x, 0, 1)
    return dr.replace_grad(dr.clip(dr.detach(x), 0, 1), x)


def object_geometry(mip, leaf, scale, ix, iy, u, v, active=True, heights=None, corners=None):
    """Object-space ``(p, dp_dU, dp_dV, UV)`` of the hit (see the module docstring);
    ``heights``: see :func:`sample_height`; ``corners``: the cell's :func:`hit_corners`,
    where the caller has them already."""
    u, v = in_cell(u), in_cell(v)
    sizes = grid_sizes(mip)
    nx, ny, _ = sizes
    if corners is None:
        corners = hit_corners(mip, ix, iy, active, heights, sizes)
    h, slope_u, slope_v = height_and_slopes(leaf, corners, u, v)
    uv = mi.Point2f((mi.Float(ix) + u) / nx, (mi.Float(iy) + v) / ny)
    p = mi.Point3f(2 * uv.x - 1, 2 * uv.y - 1, scale * h)
    dp_du = mi.Vector3f(2, 0, scale * slope_u * nx)
    dp_dv = mi.Vector3f(0, 2, scale * slope_v * ny)
    return p, dp_du, dp_dv, uv


def sample_height(mip, r, c, active=True, sizes=None, heights=None):
    """Raw height of sample ``(r, c)`` (row, column) of ``mip``'s grid (``sizes``: its
    :func:`grid_sizes`, where the caller has them already). ``heights``, where given, is
    the same grid row-major with its gradients tracked (a field's ``data`` while it is
    differentiated): the values are the mipmap's, the derivatives flow to ``heights``."""
    sizes = sizes or grid_sizes(mip)
    if heights is not None:
        columns = mi.UInt32(sizes[0]) + 1
        return dr.gather(mi.Float, heights, mi.UInt32(r) * columns + mi.UInt32(c), active)
    index = tiled_index(mi.UInt32(c), mi.UInt32(r), sizes[2])
    base = _base(mip)
    return dr.gather(mi.Float, mip.samples, index if base is None else index + base, active)


def vertex_normal(mip, scale, r, c, active, sizes, heights=None):
    """Object-space unit normal at sample ``(r, c)`` from central differences of heights.

    One-sided differences at the border. ``(-scale dh/dgx nx / 2, -scale dh/dgy ny / 2, 1)``
    is the cross product of the surface's grid-space tangents, scaled to have z = 1.
    ``sizes``: the mipmap's :func:`grid_sizes`; ``heights``: see :func:`sample_height`.
    """
    nx, ny, _ = sizes
    c0, c1 = dr.maximum(c - 1, 0), dr.minimum(c + 1, mi.Int32(nx))
    r0, r1 = dr.maximum(r - 1, 0), dr.minimum(r + 1, mi.Int32(ny))
    def height(r, c):
        return sample_height(mip, r, c, active, sizes, heights)
    slope_x = (height(r, c1) - height(r, c0)) / mi.Float(c1 - c0)
    slope_y = (height(r1, c) - height(r0, c)) / mi.Float(r1 - r0)
    return dr.normalize(mi.Vector3f(-scale * slope_x * (nx / 2), -scale * slope_y * (ny / 2), 1))


def smooth_normal(mip, scale, ix, iy, u, v, active=True, heights=None):
    """Object-space shading normal: the corners' vertex normals interpolated bilinearly
    (``heights``: see :func:`sample_height`)."""
    ix, iy = mi.Int32(ix), mi.Int32(iy)
    u, v = in_cell(u), in_cell(v)
    sizes = grid_sizes(mip)  # once: each opaque value is a parameter of the kernel
    n00 = vertex_normal(mip, scale, iy, ix, active, sizes, heights)
    n10 = vertex_normal(mip, scale, iy, ix + 1, active, sizes, heights)
    n01 = vertex_normal(mip, scale, iy + 1, ix, active, sizes, heights)
    n11 = vertex_normal(mip, scale, iy + 1, ix + 1, active, sizes, heights)
    return dr.normalize(dr.lerp(dr.lerp(n00, n10, u), dr.lerp(n01, n11, u), v))
