"""Minimum, maximum and clamping of floats that compile to one instruction each.

Dr.Jit lowers ``dr.minimum`` and ``dr.maximum`` of floats to LLVM's IEEE 754-2019
``llvm.minimum`` / ``llvm.maximum``, which propagate NaN and order -0 below +0. x86 has
no instruction for that (before AVX10.2): each becomes five (a sign-mask move, two
blends, ``vminps`` and an unordered compare to restore NaN), and the traversal's loop
body has about twenty of them. A comparison and a select of the same two operands
lowers to a single ``vminps`` / ``vmaxps`` instead.

The difference is only in corner cases: where an operand is NaN these return the
*second* one, and -0 and +0 count as equal. The traversal never feeds them NaN (ray
directions have no zero components, see :data:`mi_heightfield.traversal.TINY_FLOOR`, and all
other operands are finite or +-inf). Integers need none of this (``dr.minimum`` of
``Int32`` is already one ``vpminsd``).
"""

import drjit as dr


def fast_min(a, b):
    """``min(a, b)``; ``b`` where either is NaN."""
    return dr.select(a < b, a, b)


def fast_max(a, b):
    """``max(a, b)``; ``b`` where either is NaN."""
    return dr.select(a > b, a, b)


def fast_clip(value, lo, hi):
    """``value`` clamped to ``[lo, hi]``."""
    return fast_min(fast_max(value, lo), hi)
