"""The maximum mipmap (MMM): a complete quadtree of maximum heights over the cells.

Grid terms used throughout the package: a field of ``rows x cols`` height samples has
``nx = cols - 1`` by ``ny = rows - 1`` cells; cell ``(ix, iy)`` spans grid coordinates
``[ix, ix+1] x [iy, iy+1]`` and is the bilinear patch over samples
``(iy, ix) .. (iy+1, ix+1)``. Level 0 of the quadtree is the cells themselves; node
``(i, j)`` of level ``L`` covers cells ``[i 2^L, (i+1) 2^L) x [j 2^L, (j+1) 2^L)``
clipped to the grid, so level ``L`` has ``ceil(nx / 2^L) x ceil(ny / 2^L)`` nodes and the
top level ``K = ceil(log2(max(nx, ny)))`` is a single root. Any ``rows x cols`` works:
non-square and non-power-of-two grids need no resampling (their storage is padded to
whole tiles, below).

What is stored, and why:

* ``samples``: the heights themselves, float32, in tiles (:func:`tiled_index`).
  ``heights`` is their row-major view, computed when read.
* ``maxima``: the maxima of the *stored levels* (:func:`stored_levels`: ``2, 4, 6, ...``
  and the top ``K``) one after the other, float32, level ``L`` in tiles at
  ``offsets[L]``. The traversal visits exactly these (its nodes have 4 x 4 children,
  :data:`LEVELS_PER_STEP`). Level 2 is built from the samples directly (5 x 5 of them per
  node), the levels above it each from the one below, the odd ones as temporaries: level 1
  is never built (at 16384^2 its maxima and minima would be 0.5 GiB of temporaries, and
  an update's peak 0.8 GiB instead of 0.3), and the build is as fast.
* ``minima``: the minima of the same levels, same layout, level ``L`` at
  ``offsets[L] - offsets[2]``. With them a ray that travels *under* the surface skips
  empty space too: a camera outside the field sees many rays pass beside its border
  below the surface, and without minima each of those refines into every cell it
  crosses (at 4096^2 they were the p99 of 951 iterations, 54 with minima).

Every grid (the samples and each stored level) is kept in tiles of ``TILE x TILE`` values
(:data:`TILE_SHIFT`), the tiles row-major and the values row-major inside a tile, padded
to whole tiles. A ray moves to neighbouring cells and nodes in every direction, and in
row-major order each step along y (and the second row of a cell's four corners) is a
row away, another cache line; in tiles the neighbours mostly share the lines of a tile.
Measured in one process against the row-major layout, on the same rays with the same hits
and iterations (camera, bounce and shadow rays, AVX-512): 1.21-1.36x (fBm) and 1.19-1.31x
(DEM) at 4096^2, where the samples (64 MiB) do not fit in the caches, 1.01-1.03x at
1024^2 and 0.97-0.99x at 512^2, where everything does and the index arithmetic costs a
few instructions per step. With the samples alone tiled, 8 x 8 tiles ran 1.02-1.12x as
fast as 4 x 4 (one cache line) at 4096^2, 16 x 16 and 32 x 32 at 0.97-1.04x and
0.95-1.02x of 8 x 8; the stored levels' tiles added 1.01-1.08x.

No level-0 bounds (one per cell) are stored: the traversal fetches a cell's four corner
heights anyway to intersect the patch. Levels ``2, 4, ...`` add ``1/16 + 1/256 + ... =
1/15`` of a value per cell for the maxima and as much for the minima, so the whole
structure takes about ``4 + 8/15 = 4.53`` bytes per sample (``bytes_per_sample``; the
padding to whole tiles adds a little to small grids),
against 5.67 for the maxima of every level ``>= 1`` and the minima of every level ``>=
2``, and 9.33 for every bound at every level. Both are built in the same passes, from
the same gathers.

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


# Mipmap levels one traversal step spans: nodes of 4 x 4 children (see
# mi_heightfield.traversal), so only every second level is stored. Measured on the 1024²
# DEM (packet iterations, shadow rays at 15° / 30° / 60° and bounce rays): 1 level (the
# paper's 2 x 2) 71.9 / 46.3 / 23.0 / 39.0, 2 levels 43.3 / 37.1 / 24.8 / 42.4, 3 levels
# (8 x 8) 54.0 / 46.1 / 30.7; the hits are the same bits for all three.
LEVELS_PER_STEP = 2


def stored_levels(top):
    """The levels above the cells that the traversal visits, and so the mipmap stores:
    every ``LEVELS_PER_STEP``-th one and the top (the root, which may be odd)."""
    return list(range(LEVELS_PER_STEP, top, LEVELS_PER_STEP)) + ([top] if top > 0 else [])


def top_level(nx, ny):
    """Index of the single-root level for a grid of ``nx x ny`` cells."""
    return max(max(nx, ny) - 1, 0).bit_length()


def _node_coordinates(width, height):
    """Integer node coordinates ``(i, j)`` of a row-major ``width x height`` level."""
    index = dr.arange(mi.UInt32, width * height)
    j = index // width
    return index - j * width, j


MIN_LEVEL = 2  # lowest level whose minima are stored

# Grids are stored in tiles of 2^TILE_SHIFT x 2^TILE_SHIFT values (8 x 8: 256 bytes, four
# cache lines); see the module docstring.
TILE_SHIFT = 3
TILE = 1 << TILE_SHIFT


def tiles_across(count):
    """Tiles that hold ``count`` values along one axis (a Python or Dr.Jit integer)."""
    return ((count - 1) >> TILE_SHIFT) + 1


def tiled_size(width, height):
    """Values a ``width x height`` grid takes in whole tiles."""
    return tiles_across(width) * tiles_across(height) << (2 * TILE_SHIFT)


def tile_row(y, tiles_x):
    """The part of :func:`tiled_index` that depends on the row ``y`` alone."""
    return (y >> TILE_SHIFT) * (tiles_x << (2 * TILE_SHIFT)) + ((y & (TILE - 1)) << TILE_SHIFT)


def tile_column(x):
    """The part of :func:`tiled_index` that depends on the column ``x`` alone."""
    return ((x >> TILE_SHIFT) << (2 * TILE_SHIFT)) + (x & (TILE - 1))


def tiled_index(x, y, tiles_x):
    """Where value ``(x, y)`` (column, row) of a grid ``tiles_x`` tiles wide is stored:
    the tiles row-major, the values row-major inside a tile. Works on Dr.Jit integers and
    NumPy arrays alike."""
    return tile_row(y, tiles_x) + tile_column(x)


def _tiled(values, width, height):
    """The row-major ``width x height`` grid ``values`` in tiles (padding reads 0)."""
    index = dr.arange(mi.UInt32, tiled_size(width, height))
    within = index & (TILE * TILE - 1)
    tile = index >> (2 * TILE_SHIFT)
    tile_y = tile // tiles_across(width)
    x = (tile - tile_y * tiles_across(width)) * TILE + (within & (TILE - 1))
    y = tile_y * TILE + (within >> TILE_SHIFT)
    return dr.gather(mi.Float, values, y * width + x, (x < width) & (y < height))


def _bounds_over(maxima, minima, index, xs, ys):
    """Max of ``maxima`` and min of ``minima`` at ``index(x, y)`` over all ``xs`` x ``ys``
    (one gather per position when both are the same array)."""
    high = low = None
    for y in ys:
        for x in xs:
            position = index(x, y)
            top = dr.gather(mi.Float, maxima, position)
            bottom = top if minima is maxima else dr.gather(mi.Float, minima, position)
            high = top if high is None else dr.maximum(high, top)
            low = bottom if low is None else dr.minimum(low, bottom)
    return high, low


class MaxMipmap:
    """Maximum and minimum mipmap over a ``rows x cols`` height grid.

    ``heights`` is a flat ``mi.Float`` of ``rows * cols`` finite samples (row-major,
    validated by the caller, see :mod:`mi_heightfield.heightmap`); it is not kept (the
    mipmap holds the samples in tiles).
    """

    def __init__(self, heights, rows, cols):
        if rows < 2 or cols < 2:
            raise ValueError(f"a height field needs at least 2x2 samples, got {rows}x{cols}")
        self.rows, self.cols = int(rows), int(cols)
        self.nx, self.ny = self.cols - 1, self.rows - 1
        self.sample_tiles = tiles_across(self.cols)  # tiles per row of samples
        self.top = top_level(self.nx, self.ny)
        self.shapes = [level_shape(self.nx, self.ny, level) for level in range(self.top + 1)]
        self.stored = stored_levels(self.top)
        # level_offsets[L]: where stored level L starts in `maxima`; level 0's start is
        # virtual (the first stored level's minus the cells' tiled size), so that the
        # traversal steps between levels by adding and subtracting tiled level sizes.
        self.level_offsets, total = {0: -tiled_size(*self.shapes[0])}, 0
        for level in self.stored:
            self.level_offsets[level] = total
            total += tiled_size(*self.shapes[level])
        # Where level L starts in `minima`: level_offsets[L] - minima_shift (L >= MIN_LEVEL).
        self.minima_levels = [level for level in self.stored if level >= MIN_LEVEL]
        self.minima_shift = self.level_offsets[self.minima_levels[0]] if self.minima_levels else 0
        self.update(heights)

    def update(self, heights):
        """Replace the heights (same ``rows x cols``) and rebuild every level in place."""
        heights = mi.Float(heights)
        if dr.width(heights) != self.rows * self.cols:
            raise ValueError(f"update() needs {self.rows}x{self.cols} = {self.rows * self.cols} "
                             f"samples, got {dr.width(heights)}")
        dr.eval(heights)
        self.samples = _tiled(heights, self.cols, self.rows)
        dr.eval(self.samples)
        self.maxima, self.minima, (high, low) = self._build_levels(heights)
        # (lowest, highest) sample: the z extent of the field's bounding box.
        self.height_range = (float(low[0]), float(high[0]))

    @property
    def heights(self):
        """The samples row-major (``rows * cols`` values), gathered from the tiles when
        evaluated (an unevaluated view holds no memory)."""
        index = dr.arange(mi.UInt32, self.rows * self.cols)
        row = index // self.cols
        return dr.gather(mi.Float, self.samples,
                         tiled_index(index - row * self.cols, row, self.sample_tiles))

    def _build_levels(self, heights):
        """``(maxima, minima, (highest, lowest))``: the stored levels' bounds, each in one
        flat array (see the module docstring), and the root's, the highest and lowest of
        all ``heights`` (one value each). The first stored level (2, or the top below it)
        is built from the row-major heights directly (a node's five rows of five
        consecutive samples; from the samples' tiles the kernel took 35 ms instead of 19 at
        4096^2, Zen 5 EPYC), each level above row-major from the one below (the odd ones as
        temporaries), then tiled. The root's bounds are the reductions of the heights,
        without the two passes over every sample that ``dr.max`` and ``dr.min`` took (12
        ms)."""
        if self.top == 0:  # a single cell
            return dr.zeros(mi.Float, 1), dr.zeros(mi.Float, 1), (dr.max(heights),
                                                                  dr.min(heights))
        first = min(self.top, LEVELS_PER_STEP)
        width, height = self.shapes[first]
        i, j = _node_coordinates(width, height)
        # A node of level L covers cells 2^L i .. 2^L (i + 1) - 1, so the samples up to
        # 2^L (i + 1) (clipped to the grid).
        span = 1 << first
        xs = [dr.minimum(span * i + k, self.nx) for k in range(span + 1)]
        ys = [dr.minimum(span * j + k, self.ny) for k in range(span + 1)]
        level = _bounds_over(heights, heights, lambda x, y: y * self.cols + x, xs, ys)
        dr.eval(level)
        levels = {first: level}
        for below in range(first, self.top):
            below_width, below_height = self.shapes[below]
            width, height = self.shapes[below + 1]
            i, j = _node_coordinates(width, height)
            xs = [2 * i, dr.minimum(2 * i + 1, below_width - 1)]
            ys = [2 * j, dr.minimum(2 * j + 1, below_height - 1)]
            level = _bounds_over(*levels[below], lambda x, y: y * below_width + x, xs, ys)
            dr.eval(level)
            levels[below + 1] = level
            if below not in self.stored:
                del levels[below]  # an odd level, only the next one's source
        highs = [_tiled(levels[level][0], *self.shapes[level]) for level in self.stored]
        lows = [_tiled(levels[level][1], *self.shapes[level]) for level in self.minima_levels]
        maxima = dr.concat(highs) if len(highs) > 1 else highs[0]
        minima = dr.concat(lows) if len(lows) > 1 else lows[0] if lows else dr.zeros(mi.Float, 1)
        root = levels[self.top]
        dr.eval(maxima, minima, root)
        return maxima, minima, root

    @property
    def nbytes(self):
        """Bytes held on the device: the samples and every stored level (in tiles)."""
        return 4 * (dr.width(self.samples) + dr.width(self.maxima) + dr.width(self.minima))

    @property
    def bytes_per_sample(self):
        return self.nbytes / (self.rows * self.cols)

    def level(self, index, minimum=False):
        """Level ``index`` of the max (or min) mipmap as a NumPy ``(height, width)`` array.

        Level 0 is computed from the heights; the others exist where they are stored
        (:func:`stored_levels`), minima from ``MIN_LEVEL`` up."""
        width, height = self.shapes[index]
        if index and index not in self.stored:
            raise ValueError(f"level {index} is not stored (the stored levels are "
                             f"{self.stored})")
        if index == 0:
            h = self.heights.numpy().reshape(self.rows, self.cols)
            reduce = np.minimum if minimum else np.maximum
            return reduce.reduce([h[:-1, :-1], h[:-1, 1:], h[1:, :-1], h[1:, 1:]])
        if minimum and index < MIN_LEVEL:
            raise ValueError(f"minima are stored from level {MIN_LEVEL} up, not {index}")
        values, start = ((self.minima, self.level_offsets[index] - self.minima_shift) if minimum
                         else (self.maxima, self.level_offsets[index]))
        y, x = np.mgrid[:height, :width]
        return values.numpy()[start + tiled_index(x, y, tiles_across(width))]


def pooled(mips, name):
    """The ``name`` arrays of ``mips`` (their tiled samples, maxima or minima) one after the
    other in one pool, and the start of each in it; each mipmap then holds a view of its
    part of the pool instead of its own array, which is freed.

    Copied through NumPy: ``dr.concat`` compiles a kernel for every layout of sizes, so
    that a tile updated to another size would compile one anew. On the LLVM backend a
    ``mi.Float`` made from a contiguous NumPy array maps that memory and keeps the array
    alive, and ``.numpy()`` of an evaluated array is a view of its memory: the pool and the
    fields' views are one copy of the values, and a mipmap's next update builds arrays of
    its own again (:meth:`MaxMipmap.update`, after which the table
    is made anew; :mod:`mi_heightfield.field_table`)."""
    arrays = [getattr(mip, name) for mip in mips]
    starts = [int(start) for start in np.cumsum([0] + [dr.width(a) for a in arrays])[:-1]]
    pool = np.concatenate([array.numpy() for array in arrays])
    for mip, start, array in zip(mips, starts, arrays):
        setattr(mip, name, mi.Float(pool[start:start + dr.width(array)]))
    return mi.Float(pool), starts
