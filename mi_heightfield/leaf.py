"""Level-0 intersectors: the ray against the surface inside one grid cell.

All three work in *cell space*: ``u, v`` are grid coordinates relative to the cell's
lower corner (the cell is ``[0, 1]^2``), ``z`` is the raw height (the traversal has
already divided the ray's z by the shape's scale). The ray is ``p + s d`` where ``p`` is
the ray's position at the cell entry, so ``s`` is measured from there in the ray's own
parameter units; ``s_lo <= s <= s_hi`` is the part of the ray that may report a hit and
``s_exit`` is where the ray leaves the cell (only the search needs it: the exact leaves
find the roots of the cell's own surface, wherever the ray is).

The corner heights are ``h00`` at (0, 0), ``h10`` at (1, 0), ``h01`` at (0, 1) and ``h11``
at (1, 1). A hit must lie inside the cell up to ``slack`` (in cell units, see
:func:`mi_heightfield.traversal.grid_slack`): where float32 stepping visits only one of
two cells sharing an edge or a corner, the visited one still reports the hit; the field
thereby overhangs its border by at most the slack. Roots are never restricted to the
cell's own t-range, so a hit just past an edge is still the same surface point.

Each function returns ``(found, s, u, v)``. The exact leaves (attribute ``exact``) are
written type-generically: the traversal calls them in double precision, with the ray's
original origin relative to the cell as ``p`` and its absolute ``[tmin, tmax]``. They
also carry ``gap(p, d, corners, s)``, the ray's height over their surface at ``s``, and
``gap_extremum(p, d, corners)``, the one ``s`` besides the ends of an interval where the
gap can be extreme (it is quadratic for the patch, piecewise linear with one kink for
the triangles): three float32 values that tell most cells the ray cannot hit before the
double-precision solve runs (see :func:`mi_heightfield.traversal.traverse`).
"""

import drjit as dr
import mitsuba as mi

from .minmax import fast_min

LEAVES = ('bilinear', 'triangles', 'search')
CELL_SLACK = 1e-5


def _inside_cell(u, v, slack):
    return (u >= -slack) & (u <= 1 + slack) & (v >= -slack) & (v <= 1 + slack)


def _nearest(found_a, s_a, found_b, s_b):
    """Pick the nearer of two candidate roots: ``(found, s, take_b)``."""
    take_b = found_b & (~found_a | (s_b < s_a))
    return found_a | found_b, dr.select(take_b, s_b, s_a), take_b


def bilinear_coefficients(h00, h10, h01, h11):
    """``h(u, v) = A + B u + C v + D u v`` for the patch over the four corners."""
    return h00, h10 - h00, h01 - h00, h00 - h10 - h01 + h11


def bilinear_height(coefficients, u, v):
    a, b, c, d = coefficients
    return dr.fma(dr.fma(d, u, c), v, dr.fma(b, u, a))


def intersect_bilinear(p, d, h00, h10, h01, h11, s_lo, s_hi, s_exit, slack):
    """Exact ray / bilinear patch intersection (nearest root in the cell).

    Substituting the ray into the patch gives ``a s^2 + b s + c = 0``. The roots are
    computed as ``q / a`` and ``c / q`` with ``q = -(b + sign(b) sqrt(b^2 - 4ac)) / 2``,
    which avoids cancellation and degrades gracefully to the linear root ``-c / b`` when
    ``a`` is (close to) zero: planar cells, or rays along a grid axis (``q / a`` is then
    infinite and rejected). Each root gets one Newton step on the residual
    ``h(u(s), v(s)) - z(s)`` to recover the accuracy float32 loses in ``b^2 - 4ac``.
    """
    coefficients = bilinear_coefficients(h00, h10, h01, h11)
    A, B, C, D = coefficients
    a = D * d.x * d.y
    b = B * d.x + C * d.y + D * (p.x * d.y + p.y * d.x) - d.z
    c = bilinear_height(coefficients, p.x, p.y) - p.z
    disc = b * b - 4 * a * c
    q = -0.5 * (b + dr.copysign(dr.safe_sqrt(disc), b))
    real = disc >= 0

    def candidate(s):
        # One Newton step on f(s) = h(u(s), v(s)) - z(s), f'(s) = 2 a s + b.
        u, v = dr.fma(s, d.x, p.x), dr.fma(s, d.y, p.y)
        f = bilinear_height(coefficients, u, v) - dr.fma(s, d.z, p.z)
        slope = dr.fma(2 * a, s, b)
        s = dr.select(dr.abs(slope) > 0, s - f / slope, s)
        u, v = dr.fma(s, d.x, p.x), dr.fma(s, d.y, p.y)
        ok = real & dr.isfinite(s) & (s >= s_lo) & (s <= s_hi) & _inside_cell(u, v, slack)
        return ok, s

    found_a, s_a = candidate(q / a)
    found_b, s_b = candidate(c / q)
    found, s, _ = _nearest(found_a, s_a, found_b, s_b)
    return found, s, dr.fma(s, d.x, p.x), dr.fma(s, d.y, p.y)


def bilinear_gap(p, d, corners, s):
    """``z(s) - h(u(s), v(s))``: the ray's height over the bilinear patch at ``s``."""
    coefficients = bilinear_coefficients(*corners)
    return dr.fma(s, d.z, p.z) - bilinear_height(coefficients, dr.fma(s, d.x, p.x),
                                                 dr.fma(s, d.y, p.y))


def bilinear_gap_extremum(p, d, corners):
    """Where :func:`bilinear_gap`, a quadratic in ``s``, has its extremum (may be inf/NaN).

    Divided by ``d.x`` before the product with ``d.y``: the product ``d.x d.y`` over- or
    underflows float32 where the direction is far from unit length in grid units (a field
    placed by a ``to_world`` that scales by 1e-20 or 1e20), and the extremum then read as
    0 or inf, so the screen looked at the ray's ends alone and dropped cells it dips
    into. The quotient is non-finite only where the extremum lies far beyond the cell."""
    _, B, C, D = bilinear_coefficients(*corners)
    slope0 = d.z - B * d.x - C * d.y - D * dr.fma(p.x, d.y, p.y * d.x)
    return slope0 / d.x / (2 * D * d.y)


intersect_bilinear.exact = True
intersect_bilinear.gap = bilinear_gap
intersect_bilinear.gap_extremum = bilinear_gap_extremum


def intersect_triangles(p, d, h00, h10, h01, h11, s_lo, s_hi, s_exit, slack):
    """The cell as two triangles split along the (0, 0)-(1, 1) diagonal.

    Lower triangle (0,0),(1,0),(1,1) covers ``v <= u`` and lies in the plane
    ``z = h00 + (h10 - h00) u + (h11 - h10) v``; upper triangle (0,0),(1,1),(0,1) covers
    ``u <= v`` in ``z = h00 + (h11 - h01) u + (h01 - h00) v``. This is the triangulation of
    :func:`mi_heightfield.tessellate.tessellate`, so hits agree with Embree on that mesh.
    """

    def plane(slope_u, slope_v, lower):
        # Solve h00 + slope_u u(s) + slope_v v(s) = z(s) for s.
        numerator = h00 + slope_u * p.x + slope_v * p.y - p.z
        denominator = d.z - slope_u * d.x - slope_v * d.y
        s = numerator / denominator
        u, v = dr.fma(s, d.x, p.x), dr.fma(s, d.y, p.y)
        in_half = (v <= u + slack) if lower else (u <= v + slack)
        ok = ((denominator != 0) & dr.isfinite(s) & (s >= s_lo) & (s <= s_hi)
              & _inside_cell(u, v, slack) & in_half)
        return ok, s

    found_l, s_l = plane(h10 - h00, h11 - h10, True)
    found_u, s_u = plane(h11 - h01, h01 - h00, False)
    found, s, upper = _nearest(found_l, s_l, found_u, s_u)
    u, v = dr.fma(s, d.x, p.x), dr.fma(s, d.y, p.y)
    # Snap a hit within the slack of the diagonal onto its own triangle, so that the
    # surface interaction evaluates the plane that was intersected.
    snapped = fast_min(u, v)
    return found, s, dr.select(upper, snapped, u), dr.select(upper, v, snapped)


def triangles_gap(p, d, corners, s):
    """``z(s)`` minus the height of the cell's triangle under the ray at ``s``."""
    h00, h10, h01, h11 = corners
    u, v = dr.fma(s, d.x, p.x), dr.fma(s, d.y, p.y)
    lower = v <= u
    slope_u = dr.select(lower, h10 - h00, h11 - h01)
    slope_v = dr.select(lower, h11 - h10, h01 - h00)
    return dr.fma(s, d.z, p.z) - dr.fma(slope_v, v, dr.fma(slope_u, u, h00))


def triangles_gap_extremum(p, d, corners):
    """Where the ray crosses the diagonal ``u = v``: :func:`triangles_gap` is piecewise
    linear in ``s`` with its only kink there (may be inf/NaN)."""
    return (p.y - p.x) / (d.x - d.y)


intersect_triangles.exact = True
intersect_triangles.gap = triangles_gap
intersect_triangles.gap_extremum = triangles_gap_extremum


def search_intersector(linear_steps, binary_steps):
    """The paper's linear + binary search over the cell, as a leaf function.

    The ray's stretch inside the cell, ``[max(s_lo, 0), min(s_hi, s_exit)]``, is sampled
    at ``linear_steps`` evenly spaced points; the first sample where the ray has crossed
    the bilinear surface (the sign of ``h - z`` differs from the entry's) brackets the
    hit, which ``binary_steps`` bisections then narrow. Fast and approximate: a ray that
    enters and leaves the surface between two samples is missed, and the hit distance
    is off by at most the bracket width ``span / (linear_steps 2^binary_steps)``.
    """
    if linear_steps < 1 or binary_steps < 0:
        raise ValueError("search needs linear_steps >= 1 and binary_steps >= 0")

    def intersect_search(p, d, h00, h10, h01, h11, s_lo, s_hi, s_exit, slack):
        coefficients = bilinear_coefficients(h00, h10, h01, h11)

        def gap(s):
            return (bilinear_height(coefficients, dr.fma(s, d.x, p.x), dr.fma(s, d.y, p.y))
                    - dr.fma(s, d.z, p.z))

        start = dr.maximum(s_lo, 0)
        end = dr.minimum(s_hi, s_exit)
        step = (end - start) / linear_steps
        # A start on the surface (within float32 rounding of the heights and the ray's
        # height) counts as above it: a ray that goes on below has crossed it there. The
        # traversal starts a cell where the ray enters its parent's height range, which for
        # an exactly flat field is the surface itself.
        entry_gap = gap(start)
        rounding = dr.fma(2.0 ** -22, dr.abs(h00) + dr.abs(h10) + dr.abs(h01) + dr.abs(h11)
                          + dr.abs(dr.fma(start, d.z, p.z)), 2.0 ** -100)
        above = (entry_gap < 0) | (dr.abs(entry_gap) <= rounding)
        found = mi.Bool(False)
        lower, upper = mi.Float(start), mi.Float(start)
        for k in range(1, linear_steps + 1):
            s = dr.fma(mi.Float(k), step, start)
            crossed = ~found & ((gap(s) < 0) != above)
            lower = dr.select(crossed, s - step, lower)
            upper = dr.select(crossed, s, upper)
            found |= crossed
        for _ in range(binary_steps):
            middle = 0.5 * (lower + upper)
            same_side = (gap(middle) < 0) == above
            lower = dr.select(same_side, middle, lower)
            upper = dr.select(same_side, upper, middle)
        s = dr.select(found, upper, start)
        found &= end >= start
        return found, s, dr.fma(s, d.x, p.x), dr.fma(s, d.y, p.y)

    return intersect_search
