"""Float64 NumPy references for the mipmap and the leaf intersectors.

Brute force and obviously correct rather than fast: every ray is checked against every
cell (a slab test of the cell's rectangle, widened, picks the cells its path crosses) and
solved in each of those, so these are meant for small fields (up to a few thousand cells)
in tests and validation. Conventions are those of the package (see
:mod:`mi_heightfield.mipmap` and :mod:`mi_heightfield.shape`): rays in grid space, heights
raw, ``t`` the ray parameter.
"""

import numpy as np

#: In-cell tolerance (cell units) of the reference's inside tests: far tighter than the
#: float32 kernels' slack, it only absorbs float64 rounding on shared edges.
REFERENCE_SLACK = 1e-9


def mipmap_levels(heights, minimum=False):
    """Every level of the maximum (or minimum) mipmap, level 0 (per cell) first."""
    h = np.asarray(heights, dtype=np.float64)
    reduce, pad = (np.minimum, np.inf) if minimum else (np.maximum, -np.inf)
    level = reduce.reduce([h[:-1, :-1], h[:-1, 1:], h[1:, :-1], h[1:, 1:]])
    levels = [level]
    while level.shape != (1, 1):
        rows, cols = level.shape
        padded = np.full((rows + rows % 2, cols + cols % 2), pad)
        padded[:rows, :cols] = level
        blocks = padded.reshape(padded.shape[0] // 2, 2, padded.shape[1] // 2, 2)
        level = reduce.reduce(reduce.reduce(blocks, axis=3), axis=1)
        levels.append(level)
    return levels


def grid_from_world(rows, cols, scale=1.0, to_world=None):
    """The 4x4 float64 matrix taking world-space points to grid space.

    Restated from the documented convention rather than imported from the shape, so
    that a slip in the shape's own transform shows up in the tests.
    """
    nx, ny = cols - 1, rows - 1
    grid_from_object = np.diag([nx / 2, ny / 2, 1 / scale, 1.0])
    grid_from_object[:2, 3] = [nx / 2, ny / 2]
    to_world = np.eye(4) if to_world is None else np.asarray(to_world, dtype=np.float64)
    return grid_from_object @ np.linalg.inv(to_world)


def rays_to_grid(matrix, origins, directions):
    """Apply a 4x4 affine ``matrix`` to (n, 3) ray origins and directions."""
    o = np.asarray(origins, np.float64) @ matrix[:3, :3].T + matrix[:3, 3]
    d = np.asarray(directions, np.float64) @ matrix[:3, :3].T
    return o, d


def _cell_corners(h):
    """Per-cell corner heights (h00, h10, h01, h11) and lower-left corners, flattened."""
    cy, cx = np.meshgrid(np.arange(h.shape[0] - 1), np.arange(h.shape[1] - 1), indexing='ij')
    corners = (h[:-1, :-1], h[:-1, 1:], h[1:, :-1], h[1:, 1:])
    return [c.ravel() for c in corners], cx.ravel(), cy.ravel()


def _inside(u, v):
    lo, hi = -REFERENCE_SLACK, 1 + REFERENCE_SLACK
    return (u >= lo) & (u <= hi) & (v >= lo) & (v <= hi)


def _bilinear_roots(p, d, h00, h10, h01, h11):
    """Both roots in ``s`` of the ray ``p + s d`` against each bilinear patch."""
    B, C, D = h10 - h00, h01 - h00, h00 - h10 - h01 + h11
    a = D * d[..., 0] * d[..., 1]
    b = (B * d[..., 0] + C * d[..., 1] + D * (p[..., 0] * d[..., 1] + p[..., 1] * d[..., 0])
         - d[..., 2])
    c = h00 + B * p[..., 0] + C * p[..., 1] + D * p[..., 0] * p[..., 1] - p[..., 2]
    disc = b * b - 4 * a * c
    root = np.sqrt(np.maximum(disc, 0))
    q = -0.5 * (b + np.where(b >= 0, root, -root))
    with np.errstate(divide='ignore', invalid='ignore'):
        roots = [np.where(a != 0, q / a, np.inf), np.where(q != 0, c / q, np.inf)]
    return [np.where(disc >= 0, r, np.nan) for r in roots]


def _triangle_roots(p, d, h00, h10, h01, h11):
    """The ray against both triangles of each cell (diagonal (0,0)-(1,1))."""
    roots = []
    for slope_u, slope_v, lower in ((h10 - h00, h11 - h10, True), (h11 - h01, h01 - h00, False)):
        numerator = h00 + slope_u * p[..., 0] + slope_v * p[..., 1] - p[..., 2]
        denominator = d[..., 2] - slope_u * d[..., 0] - slope_v * d[..., 1]
        with np.errstate(divide='ignore', invalid='ignore'):
            s = np.where(denominator != 0, numerator / denominator, np.nan)
        u, v = p[..., 0] + s * d[..., 0], p[..., 1] + s * d[..., 1]
        half = (v <= u + REFERENCE_SLACK) if lower else (u <= v + REFERENCE_SLACK)
        roots.append(np.where(half, s, np.nan))
    return roots


#: How far (cell units) the rectangles that pick a ray's candidate cells reach beyond the
#: cells: far wider than the inside test's slack and float64 rounding, so that no cell a root
#: could be accepted in is left out.
CANDIDATE_REACH = 1e-7


def _slab(p, d, lo, hi):
    """Parameter interval of rays ``p + s d`` (a column) inside ``[lo, hi]`` (a row) along
    one axis; a ray parallel to the axis is inside everywhere or nowhere."""
    with np.errstate(divide='ignore', invalid='ignore'):
        a, b = (lo - p) / d, (hi - p) / d
    parallel, between = d == 0, (p >= lo) & (p <= hi)
    near = np.where(parallel, np.where(between, -np.inf, np.inf), np.minimum(a, b))
    far = np.where(parallel, np.where(between, np.inf, -np.inf), np.maximum(a, b))
    return near, far


def _candidates(o, d, tmax, columns, rows):
    """``(ray, cell)`` index pairs (cells row-major, as :func:`_cell_corners` has them)
    where ray ``o + s d`` crosses the cell's rectangle, widened by
    :data:`CANDIDATE_REACH`, at some ``0 <= s <= tmax``: the only cells where a root can
    pass the inside test, so only these are solved. The slabs are per column and per row
    of cells, combined per cell."""
    x, y = np.arange(columns, dtype=np.float64), np.arange(rows, dtype=np.float64)
    near_x, far_x = _slab(o[:, :1], d[:, :1], x - CANDIDATE_REACH, x + 1 + CANDIDATE_REACH)
    near_y, far_y = _slab(o[:, 1:2], d[:, 1:2], y - CANDIDATE_REACH, y + 1 + CANDIDATE_REACH)
    near = np.maximum(np.maximum(near_x[:, None, :], near_y[:, :, None]), 0)
    far = np.minimum(np.minimum(far_x[:, None, :], far_y[:, :, None]), tmax[:, None, None])
    return np.nonzero((near <= far).reshape(len(o), rows * columns))


def intersect(heights, origins, directions, tmax=np.inf, leaf='bilinear', chunk=1 << 22):
    """Nearest hit of grid-space rays with the field: ``(t, cell_x, cell_y, u, v)``.

    ``t`` is ``inf`` for a miss; ``leaf`` is ``'bilinear'`` or ``'triangles'``. Every ray is
    solved against every cell its path crosses (:func:`_candidates`); among equally near
    roots, the lowest cell index wins.
    """
    h = np.asarray(heights, dtype=np.float64)
    o = np.atleast_2d(np.asarray(origins, np.float64))
    d = np.atleast_2d(np.asarray(directions, np.float64))
    tmax = np.broadcast_to(np.asarray(tmax, np.float64), (len(o),))
    roots_of = {'bilinear': _bilinear_roots, 'triangles': _triangle_roots}[leaf]
    corners, cx, cy = _cell_corners(h)
    rows, columns = h.shape[0] - 1, h.shape[1] - 1
    corner = np.stack([cx, cy, np.zeros_like(cx)], -1).astype(np.float64)
    best_t = np.full(len(o), np.inf)
    best = np.zeros((len(o), 4))
    step = max(1, chunk // len(cx))
    for start in range(0, len(o), step):
        rays = np.arange(start, min(start + step, len(o)))
        ray, cell = _candidates(o[rays], d[rays], tmax[rays], columns, rows)
        ray = rays[ray]
        p, dd = o[ray] - corner[cell], d[ray]
        for s in roots_of(p, dd, *(c[cell] for c in corners)):
            with np.errstate(invalid='ignore'):  # inf * 0 for rays along an axis: no root
                u, v = p[:, 0] + s * dd[:, 0], p[:, 1] + s * dd[:, 1]
                ok = _inside(u, v) & (s >= 0) & (s <= tmax[ray])
            s = np.where(ok, s, np.inf)
            if not len(s):
                continue
            # Each ray's nearest root: the pairs come grouped by ray, in cell order, so the
            # first pair of a group that reaches the group's least s.
            starts = np.flatnonzero(np.r_[True, ray[1:] != ray[:-1]])
            least = np.repeat(np.minimum.reduceat(s, starts), np.diff(np.r_[starts, len(s)]))
            first = np.minimum.reduceat(np.where(s == least, np.arange(len(s)), len(s)), starts)
            hit_ray, t = ray[first], s[first]
            closer = t < best_t[hit_ray]
            best_t[hit_ray[closer]] = t[closer]
            found = np.stack([cx[cell[first]], cy[cell[first]], u[first], v[first]], -1)
            best[hit_ray[closer]] = found[closer]
    return best_t, best[:, 0].astype(np.int64), best[:, 1].astype(np.int64), best[:, 2], best[:, 3]
