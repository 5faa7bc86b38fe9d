"""Local geometry of a hit: position, tangents and normal on the leaf's surface.

Given the cell ``(ix, iy)`` and in-cell ``(u, v)`` of a hit, this evaluates the very surface
the leaf intersected (the bilinear patch, or the cell's triangle for the ``triangles``
leaf) in object space, where ``x = -1 + 2 gx / nx``, ``y = -1 + 2 gy / ny`` and
``z = scale * h``. Derivatives are with respect to the field's texture coordinates
``U = gx / nx`` and ``V = gy / ny``, so ``dp_du`` and ``dp_dv`` follow bitmap textures.
"""

import drjit as dr
import mitsuba as mi

from .leaf import bilinear_coefficients, bilinear_height


def cell_corners(heights, cols, ix, iy, active=True):
    """Corner heights ``(h00, h10, h01, h11)`` of cell ``(ix, iy)`` of a ``cols``-wide grid."""
    cols = mi.UInt32(cols)
    base = mi.UInt32(iy) * cols + mi.UInt32(ix)
    return tuple(dr.gather(mi.Float, heights, base + offset, active)
                 for offset in (mi.UInt32(0), mi.UInt32(1), cols, cols + 1))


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


def object_geometry(mip, leaf, scale, ix, iy, u, v, active=True):
    """Object-space ``(p, dp_dU, dp_dV, UV)`` of the hit (see the module docstring)."""
    u, v = dr.clip(u, 0, 1), dr.clip(v, 0, 1)
    h, slope_u, slope_v = height_and_slopes(leaf, cell_corners(mip.heights, mip.cols, ix, iy, active),
                                               u, v)
    uv = mi.Point2f((mi.Float(ix) + u) / mip.nx, (mi.Float(iy) + v) / mip.ny)
    p = mi.Point3f(2 * uv.x - 1, 2 * uv.y - 1, scale * h)
    dp_du = mi.Vector3f(2, 0, scale * slope_u * mip.nx)
    dp_dv = mi.Vector3f(0, 2, scale * slope_v * mip.ny)
    return p, dp_du, dp_dv, uv


def _sample(mip, r, c, active):
    return dr.gather(mi.Float, mip.heights, mi.UInt32(r) * mip.cols + mi.UInt32(c), active)


def vertex_normal(mip, scale, r, c, active=True):
    """Object-space unit normal at sample ``(r, c)`` from central differences of heights.

    One-sided differences at the border. ``(-scale dh/dgx nx / 2, -scale dh/dgy ny / 2, 1)``
    is the cross product of the surface's grid-space tangents, scaled to have z = 1.
    """
    c0, c1 = dr.maximum(c - 1, 0), dr.minimum(c + 1, mip.nx)
    r0, r1 = dr.maximum(r - 1, 0), dr.minimum(r + 1, mip.ny)
    slope_x = (_sample(mip, r, c1, active) - _sample(mip, r, c0, active)) / mi.Float(c1 - c0)
    slope_y = (_sample(mip, r1, c, active) - _sample(mip, r0, c, active)) / mi.Float(r1 - r0)
    return dr.normalize(mi.Vector3f(-scale * slope_x * (mip.nx / 2),
                                    -scale * slope_y * (mip.ny / 2), 1))


def smooth_normal(mip, scale, ix, iy, u, v, active=True):
    """Object-space shading normal: the corners' vertex normals interpolated bilinearly."""
    ix, iy = mi.Int32(ix), mi.Int32(iy)
    u, v = dr.clip(u, 0, 1), dr.clip(v, 0, 1)
    n00 = vertex_normal(mip, scale, iy, ix, active)
    n10 = vertex_normal(mip, scale, iy, ix + 1, active)
    n01 = vertex_normal(mip, scale, iy + 1, ix, active)
    n11 = vertex_normal(mip, scale, iy + 1, ix + 1, active)
    return dr.normalize(dr.lerp(dr.lerp(n00, n10, u), dr.lerp(n01, n11, u), v))
