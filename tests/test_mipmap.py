"""The maximum mipmap: every level against the float64 reference, updates, memory."""

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield.mipmap import (MaxMipmap, stored_levels, tiled_index, tiled_size,
                                   tiles_across, top_level)
from mi_heightfield.reference import mipmap_levels
from mi_heightfield.terrain import fbm

from conftest import camera_rays, heightfield

SHAPES = [(2, 2), (2, 3), (3, 2), (2, 9), (3, 5), (17, 33), (64, 65), (100, 37), (129, 129),
          (344, 403)]


def build(heights):
    return MaxMipmap(mi.Float(heights.ravel()), *heights.shape)


@pytest.mark.parametrize('shape', SHAPES)
def test_every_level_matches_reference(shape):
    heights = fbm(*shape, seed=sum(shape)) - 0.1  # negative heights too
    mip = build(heights)
    reference = mipmap_levels(heights)
    assert mip.top + 1 == len(reference)
    assert mip.top == top_level(shape[1] - 1, shape[0] - 1)
    assert mip.stored == stored_levels(mip.top)
    for level in [0] + mip.stored:
        np.testing.assert_array_equal(mip.level(level), reference[level].astype(np.float32))
    for level in set(range(1, mip.top)) - set(mip.stored):
        with pytest.raises(ValueError, match='not stored'):
            mip.level(level)
    minima = mipmap_levels(heights, minimum=True)
    for level in mip.minima_levels:
        np.testing.assert_array_equal(mip.level(level, minimum=True),
                                      minima[level].astype(np.float32))
    assert dr.width(mip.minima) == max(1, sum(tiled_size(*mip.shapes[level])
                                              for level in mip.minima_levels))
    assert mip.height_range == (float(heights.min()), float(heights.max()))


@pytest.mark.parametrize('width, height', [(1, 1), (8, 8), (9, 17), (403, 344)])
def test_tiles_hold_every_value_once(width, height):
    y, x = np.mgrid[:height, :width]
    index = tiled_index(x, y, tiles_across(width))
    assert len(np.unique(index)) == width * height
    assert 0 <= index.min() and index.max() < tiled_size(width, height)
    # A cell's four corners: in one tile of 8 x 8 samples unless on a tile's last row or
    # column (the layout's point: neighbours share cache lines).
    same_tile = index[:-1, :-1] >> 6 == index[1:, 1:] >> 6
    np.testing.assert_array_equal(same_tile, (x[:-1, :-1] % 8 < 7) & (y[:-1, :-1] % 8 < 7))
    heights = fbm(height + 1, width + 1, seed=width)
    np.testing.assert_array_equal(build(heights).heights.numpy(), heights.ravel())


def test_update_equals_fresh_build():
    first, second = fbm(77, 50, seed=1), fbm(77, 50, seed=2) * 3 - 1
    mip = build(first)
    mip.update(mi.Float(second.ravel()))
    fresh = build(second)
    np.testing.assert_array_equal(mip.maxima.numpy(), fresh.maxima.numpy())
    np.testing.assert_array_equal(mip.minima.numpy(), fresh.minima.numpy())
    np.testing.assert_array_equal(mip.heights.numpy(), fresh.heights.numpy())
    assert mip.height_range == fresh.height_range
    with pytest.raises(ValueError, match='77x50'):
        mip.update(mi.Float(np.zeros(10, np.float32)))


@pytest.mark.parametrize('n', [257, 1025])
def test_memory_per_sample(n):
    mip = build(fbm(n, seed=n))
    stored = 4 * (tiled_size(n, n) + 2 * sum(tiled_size(*mip.shapes[level])
                                             for level in mip.stored))
    assert mip.nbytes == stored
    # heights (4 B) and 1/16 + 1/256 + ... = 1/15 of a value per cell for the maxima of
    # levels 2, 4, ... (and the top), as much for their minima, all padded to whole tiles
    # of 8 x 8 (257 samples take 264 across)
    assert 4.5 < mip.bytes_per_sample <= 4.56 * tiled_size(n, n) / (n * n)
    assert mip.bytes_per_sample <= 6.0


def test_update_reuses_the_traversal_kernel():
    shape = heightfield(fbm(65, 80, seed=5))
    ray = camera_rays([2.5, -2.5, 1.5], [0, 0, 0], 64)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        def traversal_kernels():
            dr.kernel_history_clear()
            dr.eval(shape.trace(ray).t)
            return [k for k in dr.kernel_history() if k['type'] == dr.KernelType.JIT]
        before = traversal_kernels()
        shape.mipmap.update(mi.Float(fbm(65, 80, seed=6).ravel() * 2))
        after = traversal_kernels()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert len(after) == 1
    assert after[0]['hash'] == before[-1]['hash']
    assert after[0]['cache_hit']
