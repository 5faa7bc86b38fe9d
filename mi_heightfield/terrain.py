"""Synthetic and sample terrain: fBm noise and a real DEM shipped with the package.

Used by the tests, benchmarks and example scenes, so every one of them sees the same
fields for the same arguments. :func:`jacksboro_terrain` makes the real DEM into a
workload of any size: resampled, mirrored into tiles and given fractal detail below its
own resolution.
"""

from pathlib import Path

import numpy as np

from .geotiff import degree_lengths


def fbm(rows, cols=None, amplitude=0.3, roughness=1.8, seed=0, cutoff=0.0):
    """Fractional Brownian motion heights in ``[0, amplitude]``, shape ``(rows, cols)``.

    Spectral synthesis: white Gaussian noise shaped by a ``1 / f^roughness`` amplitude
    spectrum and transformed back with a real FFT. ``roughness`` 1.8 gives natural-looking
    relief; lower is rougher. Frequencies below ``cutoff`` (cycles per sample) are left
    out, which makes fine detail to add to a smoother field. The result is periodic
    (``h[rows] = h[0]``, likewise along columns), so it tiles without seams.
    Deterministic for a given ``seed``.
    """
    cols = rows if cols is None else cols
    rng = np.random.default_rng(seed)
    fy, fx = np.fft.fftfreq(rows)[:, None], np.fft.rfftfreq(cols)[None, :]
    frequency = np.hypot(fx, fy)
    frequency[0, 0] = 1
    spectrum = (rng.standard_normal(frequency.shape) + 1j * rng.standard_normal(frequency.shape))
    spectrum /= frequency ** roughness
    spectrum[0, 0] = 0
    if cutoff > 0:
        spectrum[frequency < cutoff] = 0
    h = np.fft.irfft2(spectrum, s=(rows, cols))
    h -= h.min()
    return (h * (amplitude / h.max())).astype(np.float32)


DEM_FILE = Path(__file__).resolve().parent / 'data' / 'jacksboro_fault_dem.npz'
"""The Jacksboro fault DEM of matplotlib's sample data (``jacksboro_fault_dem.npz``, byte
for byte the same arrays), shipped in the package so that the default example needs
nothing beyond the package's own dependencies."""


def _jacksboro():
    return np.load(DEM_FILE)


def jacksboro_dem():
    """The Jacksboro fault DEM: int16 elevations in metres, shape (344, 403), 236..1076.

    3 arc-seconds per pixel in both directions, which is about 92 m north-south but
    74 m east-west: its pixels are not square, see :func:`jacksboro_extent`.
    """
    return np.asarray(_jacksboro()['elevation'])


def jacksboro_extent():
    """Ground size ``(east_west, north_south)`` in metres of :func:`jacksboro_dem`.

    From the file's own spacing (``dx``, ``dy`` in degrees) and latitude, with the WGS 84
    lengths of a degree there (:func:`mi_heightfield.geotiff.degree_lengths`).
    """
    data = _jacksboro()
    rows, cols = data['elevation'].shape
    east, north = degree_lengths(0.5 * (float(data['ymin']) + float(data['ymax'])))
    return cols * float(data['dx']) * east, rows * float(data['dy']) * north


DEM_ROUGHNESS = 1.8
"""fBm ``roughness`` of the DEM: its height differences grow as lag^0.8 (18.6, 34.7 and
59.8 m at 1, 2 and 4 samples north-south), which is fBm with Hurst exponent
``roughness - 1``."""

DEM_DETAIL = 3.0
"""Metres: standard deviation of the DEM's relief finer than its samples, extrapolated
from its height differences by the fractal law above (the part of an fBm spectrum beyond
a grid's Nyquist frequency has 0.16 times the standard deviation of differences between
neighbouring samples)."""


def jacksboro_tiles(rows, cols=None, max_upsampling=4.0):
    """Mirrored copies of the DEM per axis in :func:`jacksboro_terrain` ``(rows, cols)``.

    The fewest whole tiles such that no axis has more than ``max_upsampling`` output
    samples per DEM sample spacing: beyond that, interpolation only adds smoothness, so
    larger grids cover more ground instead. The same on both axes, so the ground keeps
    the DEM's proportions.
    """
    cols = rows if cols is None else cols
    dem_rows, dem_cols = jacksboro_dem().shape
    upsampling = max((rows - 1) / (dem_rows - 1), (cols - 1) / (dem_cols - 1))
    return max(1, int(np.ceil(upsampling / max_upsampling)))


def jacksboro_terrain_extent(rows, cols=None, max_upsampling=4.0):
    """Ground ``(east_west, north_south)`` in metres spanned by :func:`jacksboro_terrain`.

    The distance between the first and last sample of a row and of a column: the tiles
    times the DEM's span, which is one sample spacing less than :func:`jacksboro_extent`
    (the ground its pixels cover): 29.94 km x 31.61 km per tile. Mapping the field's
    ``[-1, 1]^2`` to half these lengths (and heights, which are metres, by the same unit)
    keeps the real aspect.
    """
    tiles = jacksboro_tiles(rows, cols, max_upsampling)
    dem_rows, dem_cols = jacksboro_dem().shape
    east_west, north_south = jacksboro_extent()
    return (tiles * east_west * (dem_cols - 1) / dem_cols,
            tiles * north_south * (dem_rows - 1) / dem_rows)


def jacksboro_terrain(rows, cols=None, detail=DEM_DETAIL, max_upsampling=4.0, seed=0):
    """The Jacksboro DEM as float32 heights in metres on a ``(rows, cols)`` grid.

    The grid's corner samples are the corners of ``T x T`` copies of the DEM
    (:func:`jacksboro_tiles`), mirrored so that neighbouring copies meet without seams
    (the copy right of or below the original is its mirror image, and so on): row 0 is
    the northern and column 0 the western edge of the original, as in
    :func:`jacksboro_dem`, and :func:`jacksboro_terrain_extent` gives the ground covered.
    The heights are Catmull-Rom (bicubic) interpolation of the mirrored DEM, which
    reproduces its samples where the grid falls on them (``jacksboro_terrain(344, 403)``
    is the DEM) and, being even about every mirror line, has continuous heights and
    slopes across them (where the DEM's edge is steep, it and its mirror image make a
    valley or ridge about one DEM sample wide); downsampling widens the kernel in
    proportion, so that it averages instead of aliasing. Cubic interpolation may overshoot
    the samples' range by a few metres.

    Where the grid is finer than the DEM (``u`` output samples per DEM sample, the
    smaller of the two axes' factors, above 1) fBm detail is added: wavelengths shorter
    than two DEM samples only, with the DEM's roughness, and the standard deviation
    ``detail * sqrt(1 - u^(-2 H))`` metres (H = 0.8) of the part of that relief the grid
    resolves (``detail`` is the whole of it, :data:`DEM_DETAIL`). The detail is a
    periodic 1024^2 fBm tile repeated, so it too has no seams. ``detail=0`` gives the
    interpolation alone. Deterministic for a given ``seed``.

    Vectorised and memory-aware: separable (columns, then rows), the rows pass in blocks
    written into the float32 result, so the largest temporaries beyond the result are the
    DEM's rows and the detail tile's at the output width (``344 x cols`` and
    ``1024 x cols`` floats). 16385^2 samples (1 GiB) take about 2.5 s here.
    """
    cols = rows if cols is None else cols
    if min(rows, cols) < 2:
        raise ValueError(f"jacksboro_terrain needs at least 2 x 2 samples, got {rows} x {cols}")
    dem = jacksboro_dem().astype(np.float32)
    tiles = jacksboro_tiles(rows, cols, max_upsampling)
    across = _resample_rows(dem.T, *_mirrored_taps(cols, dem.shape[1], tiles))
    heights = _resample_rows(np.ascontiguousarray(across.T),
                             *_mirrored_taps(rows, dem.shape[0], tiles))
    upsampling = min((rows - 1) / (dem.shape[0] - 1), (cols - 1) / (dem.shape[1] - 1)) / tiles
    if detail > 0 and upsampling > 1:
        resolved = np.sqrt(1 - upsampling ** (-2 * (DEM_ROUGHNESS - 1)))
        _add_periodic(heights, _detail_tile(detail * resolved, 0.5 / upsampling, seed))
    return heights


def _catmull_rom(x):
    """Keys' cubic convolution kernel with a = -1/2: 1 at 0, 0 at the other integers, C1."""
    x = np.abs(x)
    near = (1.5 * x - 2.5) * x * x + 1
    far = ((-0.5 * x + 2.5) * x - 4) * x + 2
    return np.where(x < 1, near, np.where(x < 2, far, 0.0))


def _mirror(index, count):
    """Sample indices of an axis of ``count`` samples reflected at both of its ends.

    Period ``2 (count - 1)``: the edge samples are not repeated, so the mirrored
    sequence is the axis, then the axis backwards, and so on.
    """
    period = 2 * (count - 1)
    index = np.mod(index, period)
    return np.where(index < count, index, period - index)


def _mirrored_taps(samples, source, tiles):
    """Source indices and weights, ``(samples, K)``, resampling an axis into ``samples``.

    Output sample ``i`` lies at source position ``i tiles (source - 1) / (samples - 1)``
    of the mirrored axis (:func:`_mirror`), exactly on the source sample where the
    grids coincide. The Catmull-Rom kernel is stretched by the source samples per
    output sample when that exceeds 1 (an antialiasing low-pass) and the weights of
    each output sample are normalised to sum to 1.
    """
    position = np.arange(samples) * float(tiles * (source - 1)) / (samples - 1)
    width = max(1.0, tiles * (source - 1) / (samples - 1))
    first = np.floor(position - 2 * width) + 1
    taps = first[:, None] + np.arange(int(np.ceil(4 * width)))[None, :]
    weight = _catmull_rom((taps - position[:, None]) / width)
    weight /= weight.sum(axis=1, keepdims=True)
    return _mirror(taps.astype(np.int64), source), weight.astype(np.float32)


def _resample_rows(data, index, weight, block_elements=1 << 18):
    """``out[i] = sum_k weight[i, k] * data[index[i, k]]`` as float32, in row blocks.

    Blocks of about ``block_elements`` values keep every temporary in cache.
    """
    out = np.empty((len(index), data.shape[1]), dtype=np.float32)
    step = max(1, block_elements // data.shape[1])
    for start in range(0, len(index), step):
        rows = slice(start, start + step)
        block, taps, weights = out[rows], index[rows], weight[rows]
        np.multiply(data[taps[:, 0]], weights[:, 0, None], out=block)
        for k in range(1, taps.shape[1]):
            block += data[taps[:, k]] * weights[:, k, None]
    return out


def _detail_tile(deviation, cutoff, seed, size=1024):
    """A periodic ``size^2`` fBm tile with zero mean and standard deviation ``deviation``,
    of frequencies above ``cutoff`` cycles per sample only."""
    tile = fbm(size, amplitude=1.0, roughness=DEM_ROUGHNESS, seed=seed, cutoff=cutoff)
    tile -= tile.mean()
    return tile * np.float32(deviation / tile.std())


def _add_periodic(heights, tile):
    """Add ``tile`` repeated periodically over ``heights``, in place.

    The tile is first repeated across the width (``tile rows x width`` floats), then
    added to each band of that many rows without further temporaries.
    """
    size_y, size_x = tile.shape
    wide = np.tile(tile, (1, -(-heights.shape[1] // size_x)))[:, :heights.shape[1]]
    for start in range(0, heights.shape[0], size_y):
        band = heights[start:start + size_y]
        band += wide[:len(band)]
