"""The real-DEM workload of any size: resampling, mirrored tiles and fine detail."""

import numpy as np
import pytest

from mi_heightfield import terrain
from mi_heightfield.terrain import jacksboro_dem, jacksboro_terrain

DEM = jacksboro_dem()


def test_shipped_dem_is_matplotlibs_sample_data():
    from matplotlib import cbook
    data = cbook.get_sample_data('jacksboro_fault_dem.npz')  # an NpzFile in matplotlib >= 3.8
    data = data if hasattr(data, 'files') else np.load(data)
    shipped = np.load(terrain.DEM_FILE)
    assert sorted(shipped.files) == sorted(data.files)
    for key in data.files:
        assert shipped[key].dtype == data[key].dtype and np.array_equal(shipped[key], data[key])


def test_the_dem_size_reproduces_the_dem():
    heights = jacksboro_terrain(*DEM.shape)
    assert heights.dtype == np.float32 and np.array_equal(heights, DEM)


@pytest.mark.parametrize('rows, cols', [(257, 257), (1025, 1025), (513, 2049)])
def test_shape_dtype_finite_and_range(rows, cols):
    heights = jacksboro_terrain(rows, cols)
    assert heights.shape == (rows, cols) and heights.dtype == np.float32
    assert np.isfinite(heights).all()
    # Cubic overshoot and the fine detail stay within a few tens of metres of the DEM's range.
    assert DEM.min() - 40 < heights.min() and heights.max() < DEM.max() + 40


def test_deterministic_and_seeded():
    a, b = jacksboro_terrain(1025), jacksboro_terrain(1025)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, jacksboro_terrain(1025, seed=1))


def test_downsampling_keeps_the_mean_height():
    assert abs(jacksboro_terrain(257).mean() - DEM.mean()) < 2.0


def test_tiles_and_extent_follow_the_upsampling_limit():
    sizes = (256, 1024, 2048, 4096, 16384)
    assert [terrain.jacksboro_tiles(n + 1) for n in sizes] == [1, 1, 2, 3, 12]
    east_west, north_south = terrain.jacksboro_extent()
    one = terrain.jacksboro_terrain_extent(*DEM.shape)
    assert one == pytest.approx((east_west * 402 / 403, north_south * 343 / 344))
    assert terrain.jacksboro_terrain_extent(4097) == pytest.approx((3 * one[0], 3 * one[1]))


def test_mirrored_tiles_meet_without_seams():
    # Two tiles per axis at exactly 2 samples per DEM sample: the mirror lines fall on
    # row and column 686, and the field is symmetric about them.
    heights = jacksboro_terrain(1373, detail=0, max_upsampling=2)
    assert terrain.jacksboro_tiles(1373, max_upsampling=2) == 2
    offsets = np.arange(1, 200)
    np.testing.assert_allclose(heights[686 + offsets], heights[686 - offsets], atol=1e-3)
    np.testing.assert_allclose(heights[:, 686 + offsets], heights[:, 686 - offsets], atol=1e-3)
    # No step across the mirror line larger than inside the first tile.
    step = np.abs(np.diff(heights, axis=0))
    assert step[685:687].max() <= step[:685].max()


def test_detail_is_fine_fbm_of_the_stated_deviation():
    rows = 1025
    detail = jacksboro_terrain(rows) - jacksboro_terrain(rows, detail=0)
    upsampling = (rows - 1) / (DEM.shape[1] - 1)  # the smaller factor: along the columns
    expected = terrain.DEM_DETAIL * np.sqrt(1 - upsampling ** (-2 * (terrain.DEM_ROUGHNESS - 1)))
    assert detail.std() == pytest.approx(expected, rel=0.02)
    # Only wavelengths shorter than two DEM samples: means over 32 x 32 blocks are ~0.
    blocks = detail[:1024, :1024].reshape(32, 32, 32, 32).mean(axis=(1, 3))
    assert np.abs(blocks).max() < 0.05 * detail.std()
    # Periodic, so it has no seams either.
    np.testing.assert_allclose(detail[1024], detail[0], atol=1e-3)


def test_fbm_default_is_unchanged_by_the_cutoff_option():
    assert np.array_equal(terrain.fbm(65, seed=3), terrain.fbm(65, seed=3, cutoff=0.0))
    fine = terrain.fbm(64, seed=3, cutoff=0.25)
    spectrum = np.abs(np.fft.rfft2(fine - fine.mean()))
    assert spectrum[:8, :8].max() < 1e-3 * spectrum.max()
