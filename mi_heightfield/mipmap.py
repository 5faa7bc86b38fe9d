"""The maximum mipmap (MMM): a complete quadtree of maximum heights over the cells.

Grid terms used throughout the package: a field of ``rows x cols`` height samples has
``nx = cols - 1`` by ``ny = rows - 1`` cells; cell ``(ix, iy)`` spans grid coordinates
``[ix, ix+1] x [iy, iy+1]`` and is the bilinear patch over samples
``(iy, ix) .. (iy+1, ix+1)``. Level 0 of the quadtree is the cells themselves; node
``(i, j)`` of level ``L`` covers cells ``[i 2^L, (i+1) 2^L) x [j 2^L, (j+1) 2^L)``
clipped to the grid, so level ``L`` has ``ceil(nx / 2^L) x ceil(ny / 2^L)`` nodes and the
top level ``K = ceil(log2(max(nx, ny)))`` is a single root. Any ``rows x cols`` works:
non-square and non-power-of-two grids need no padding or resampling.

What is stored, and why:

* ``heights``: the samples themselves, float32, row-major (``rows * cols`` values).
* ``maxima``: the maxima of levels ``1 .. K`` one after the other, float32, level ``L``
  row-major at ``offsets[L]``.
* ``minima`` (only after :meth:`MaxMipmap.enable_minima`): the minima, same layout, for
  rays that travel below the surface.

The level-0 maxima (one per cell) are *not* stored: the traversal fetches a cell's four
corner heights anyway to intersect the patch, and their maximum is the cell's bound.
Levels ``>= 1`` add about a third of a value per cell, so the whole structure takes
about ``4 + 4/3 = 5.33`` bytes per sample (``bytes_per_sample``), against 8 if the
level-0 maxima were stored as well.

Heights are kept in the units they were given (the shape's ``scale`` is applied to the
ray instead), so changing the scale needs no rebuild. ``update()`` rebuilds in place
with Dr.Jit kernels whose sizes are the same for the same grid, so neither the build
kernels nor the traversal kernel (which reads every size as an opaque value) recompile.
"""

import numpy as np
import drjit as dr
import mitsuba as mi


def level_shape(nx, ny, level):
    """Number of nodes ``(width, height)`` of ``level`` for a grid of ``nx x ny`` cells."""
    size = 1 << level
    return (nx + size - 1) // size, (ny + size - 1) // size


def top_level(nx, ny):
    """Index of the single-root level for a grid of ``nx x ny`` cells."""
    return max(max(nx, ny) - 1, 0).bit_length()


def _node_coordinates(width, height):
    """Integer node coordinates ``(i, j)`` of a row-major ``width x height`` level."""
    index = dr.arange(mi.UInt32, width * height)
    j = index // width
    return index - j * width, j


def _reduce_over(reduce, source, source_width, xs, ys):
    """``reduce`` (max or min) of ``source[y * source_width + x]`` over all ``xs`` x ``ys``."""
    result = None
    for y in ys:
        for x in xs:
            value = dr.gather(mi.Float, source, y * source_width + x)
            result = value if result is None else reduce(result, value)
    return result


class MaxMipmap:
    """Maximum (and on demand minimum) mipmap over a ``rows x cols`` height grid.

    ``heights`` is a flat ``mi.Float`` of ``rows * cols`` finite samples (row-major,
    validated by the caller, see :mod:`mi_heightfield.heightmap`).
    """

    def __init__(self, heights, rows, cols):
        if rows < 2 or cols < 2:
            raise ValueError(f"a height field needs at least 2x2 samples, got {rows}x{cols}")
        self.rows, self.cols = int(rows), int(cols)
        self.nx, self.ny = self.cols - 1, self.rows - 1
        self.top = top_level(self.nx, self.ny)
        self.shapes = [level_shape(self.nx, self.ny, level) for level in range(self.top + 1)]
        offsets, total = [0, 0], 0
        for width, height in self.shapes[1:]:
            total += width * height
            offsets.append(total)
        # offsets[L] is where level L starts in `maxima` (levels 1..K; entry 0 is unused).
        self.level_offsets = offsets[:self.top + 1]
        self.update(heights)

    def update(self, heights):
        """Replace the heights (same ``rows x cols``) and rebuild every level in place."""
        heights = mi.Float(heights)
        if dr.width(heights) != self.rows * self.cols:
            raise ValueError(f"update() needs {self.rows}x{self.cols} = {self.rows * self.cols} "
                             f"samples, got {dr.width(heights)}")
        self.heights = heights
        dr.eval(self.heights)
        self.maxima = self._build_levels(dr.maximum)
        if self.minima is not None:
            self.minima = self._build_levels(dr.minimum)
        # (lowest, highest) sample: the z extent of the field's bounding box.
        self.height_range = (float(dr.min(self.heights)[0]), float(dr.max(self.heights)[0]))

    minima = None

    def enable_minima(self):
        """Also build (and keep up to date) a minimum mipmap, in the same layout.

        Only rays that travel *below* the surface (refraction into water, a camera under
        it) need minimum bounds to skip empty space; reflective scenes never pay for them.
        Doubles the levels' share of the memory: about 6.7 bytes per sample in total.
        """
        if self.minima is None:
            self.minima = self._build_levels(dr.minimum)

    def _build_levels(self, reduce):
        """All levels >= 1 of the ``reduce`` (max or min) mipmap in one flat array."""
        if self.top == 0:
            return dr.zeros(mi.Float, 1)  # a single cell: nothing above level 0
        levels = []
        width, height = self.shapes[1]
        i, j = _node_coordinates(width, height)
        # Level-1 node (i, j) covers cells 2i..2i+1, i.e. samples 2i..2i+2 (clipped).
        xs = [dr.minimum(2 * i + k, self.nx) for k in range(3)]
        ys = [dr.minimum(2 * j + k, self.ny) for k in range(3)]
        level = _reduce_over(reduce, self.heights, self.cols, xs, ys)
        dr.eval(level)
        levels.append(level)
        for below in range(1, self.top):
            below_width, below_height = self.shapes[below]
            width, height = self.shapes[below + 1]
            i, j = _node_coordinates(width, height)
            xs = [2 * i, dr.minimum(2 * i + 1, below_width - 1)]
            ys = [2 * j, dr.minimum(2 * j + 1, below_height - 1)]
            level = _reduce_over(reduce, levels[-1], below_width, xs, ys)
            dr.eval(level)
            levels.append(level)
        result = dr.concat(levels) if len(levels) > 1 else levels[0]
        dr.eval(result)
        return result

    @property
    def nbytes(self):
        """Bytes held on the device: the heights and every stored level."""
        stored = dr.width(self.maxima) + (0 if self.minima is None else dr.width(self.minima))
        return 4 * (self.rows * self.cols + stored)

    @property
    def bytes_per_sample(self):
        return self.nbytes / (self.rows * self.cols)

    def level(self, index, minimum=False):
        """Level ``index`` of the max (or min) mipmap as a NumPy ``(height, width)`` array."""
        width, height = self.shapes[index]
        if index == 0:
            h = self.heights.numpy().reshape(self.rows, self.cols)
            reduce = np.minimum if minimum else np.maximum
            return reduce.reduce([h[:-1, :-1], h[:-1, 1:], h[1:, :-1], h[1:, 1:]])
        start = self.level_offsets[index]
        levels = self.minima if minimum else self.maxima
        return levels.numpy()[start:start + width * height].reshape(height, width)
