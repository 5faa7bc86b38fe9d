import re
import struct
import tracemalloc
import zlib

import numpy as np
import pytest

import mitsuba as mi

mi.set_variant('llvm_ad_rgb')

import OpenEXR  # noqa: E402

from mi_heightfield import heightmap, tensor  # noqa: E402
from mi_heightfield.terrain import jacksboro_dem  # noqa: E402
from mi_heightfield.heightmap import (  # noqa: E402
    MAX_SAMPLES, MIN_SAMPLES, HeightMapError, as_height_grid, load_height_file)

RNG = np.random.default_rng(1)


def _write_exr(path, channels):
    header = {'compression': OpenEXR.ZIP_COMPRESSION, 'type': OpenEXR.scanlineimage}
    OpenEXR.File(header, channels).write(str(path))


def _check_grid(grid, expected):
    assert grid.dtype == np.float32 and grid.flags.c_contiguous
    assert grid.shape == expected.shape
    np.testing.assert_array_equal(grid, expected)


# --- file round trips -------------------------------------------------------

@pytest.mark.parametrize('shape', [(5, 7), (344, 403), (2, 2)])
def test_exr_single_channel_round_trip(tmp_path, shape):
    heights = RNG.uniform(-100, 3000, shape).astype(np.float32)
    _write_exr(tmp_path / 'h.exr', {'Y': heights})
    _check_grid(load_height_file(tmp_path / 'h.exr'), heights)


def test_exr_multi_channel_needs_channel(tmp_path):
    r, z = (RNG.uniform(0, 10, (6, 9)).astype(np.float32) for _ in range(2))
    path = tmp_path / 'multi.exr'
    _write_exr(path, {'R': r, 'G': r + 1, 'B': r + 2, 'Z': z})
    _check_grid(load_height_file(path, channel='Z'), z)
    _check_grid(load_height_file(str(path), channel='R'), r)
    with pytest.raises(HeightMapError, match=r'multi\.exr.*B, G, R, Z.*channel='):
        load_height_file(path)
    with pytest.raises(HeightMapError, match=r"multi\.exr.*channel='Q'.*B, G, R, Z"):
        load_height_file(path, channel='Q')


def test_exr_float16_and_mitsuba_writer(tmp_path):
    half = np.arange(12, dtype=np.float16).reshape(3, 4) / 4
    _write_exr(tmp_path / 'half.exr', {'Z': half})
    _check_grid(load_height_file(tmp_path / 'half.exr'), half.astype(np.float32))
    heights = RNG.uniform(0, 1, (4, 5)).astype(np.float32)
    mi.Bitmap(heights).write(str(tmp_path / 'mi.exr'))
    _check_grid(load_height_file(tmp_path / 'mi.exr'), heights)


@pytest.mark.parametrize('dtype', [np.uint8, np.uint16])
def test_png_raw_integer_codes(tmp_path, dtype):
    """The full range: in a PNG, 65535 is white, the top, not uint16's no-data value."""
    top = np.iinfo(dtype).max
    codes = RNG.integers(0, top, (5, 7), endpoint=True).astype(dtype)
    codes[0, 0], codes[-1, -1] = 0, top
    mi.Bitmap(codes).write(str(tmp_path / 'h.png'))
    _check_grid(load_height_file(tmp_path / 'h.png'), codes.astype(np.float32))
    np.save(tmp_path / 'h.npy', codes)  # a raw raster, where uint16's 65535 is a void
    if dtype is np.uint16:
        with pytest.raises(HeightMapError, match=r'h\.npy: 1 samples equal 65535, the '
                                                 r'conventional uint16 no-data value'):
            load_height_file(tmp_path / 'h.npy')


def test_png_rgb_needs_channel(tmp_path):
    rgb = RNG.integers(0, 255, (4, 6, 3)).astype(np.uint8)
    path = tmp_path / 'rgb.png'
    mi.Bitmap(rgb).write(str(path))
    _check_grid(load_height_file(path, channel='G'), rgb[..., 1].astype(np.float32))
    with pytest.raises(HeightMapError, match=r'rgb\.png.*R, G, B.*channel='):
        load_height_file(path)


def test_pfm_and_npy_round_trip(tmp_path):
    heights = RNG.uniform(-5, 5, (7, 5)).astype(np.float32)
    mi.Bitmap(heights).write(str(tmp_path / 'h.pfm'))
    _check_grid(load_height_file(tmp_path / 'h.pfm'), heights)
    np.save(tmp_path / 'h.npy', heights.astype(np.float64))
    _check_grid(load_height_file(tmp_path / 'h.npy'), heights)
    with pytest.raises(HeightMapError, match=r"h\.npy.*channel='Y'"):
        load_height_file(tmp_path / 'h.npy', channel='Y')


def test_file_nodata_options_are_forwarded(tmp_path):
    heights = np.array([[1, -9999], [3, 4]], np.float32)
    np.save(tmp_path / 'hole.npy', heights)
    with pytest.raises(HeightMapError, match=r'hole\.npy.*nodata=-9999'):
        load_height_file(tmp_path / 'hole.npy', nodata=-9999)
    grid = load_height_file(tmp_path / 'hole.npy', nodata=-9999, nodata_fill='min')
    _check_grid(grid, np.array([[1, 1], [3, 4]], np.float32))


# --- file errors -------------------------------------------------------------

def test_missing_file(tmp_path):
    with pytest.raises(HeightMapError, match=r'nope\.exr does not exist; check the path'):
        load_height_file(tmp_path / 'nope.exr')


@pytest.mark.parametrize('name', ['bad.exr', 'bad.png', 'bad.npy', 'bad.pfm', 'bad.tif',
                                  'bad.TIFF'])
def test_corrupt_file(tmp_path, name):
    (tmp_path / name).write_bytes(b'\x00garbage, not an image\xff' * 20)
    with pytest.raises(HeightMapError, match=rf'cannot read .*{name}: .+corrupt'):
        load_height_file(tmp_path / name)


def test_npy_pickle_is_refused(tmp_path):
    np.save(tmp_path / 'obj.npy', np.array([[{}, {}], [{}, {}]], dtype=object))
    with pytest.raises(HeightMapError, match=r'cannot read .*obj\.npy'):
        load_height_file(tmp_path / 'obj.npy')


def test_unsupported_extension(tmp_path):
    (tmp_path / 'dem.jpg').write_bytes(b'')
    with pytest.raises(HeightMapError, match=r"dem\.jpg.*'\.jpg'.*\.exr, \.png, \.pfm, \.npy"):
        load_height_file(tmp_path / 'dem.jpg')


# --- arrays ------------------------------------------------------------------

def test_real_dem_unchanged():
    dem = jacksboro_dem()
    assert dem.dtype == np.int16 and dem.shape == (344, 403)
    before = dem.copy()
    grid = as_height_grid(dem)
    _check_grid(grid, dem.astype(np.float32))
    assert grid.min() == 236 and grid.max() == 1076
    np.testing.assert_array_equal(dem, before)


def test_inputs_lists_tensors_and_copies():
    _check_grid(as_height_grid([[1, 2, 3], [4, 5, 6]]),
                np.array([[1, 2, 3], [4, 5, 6]], np.float32))
    heights = RNG.uniform(0, 1, (3, 4, 1)).astype(np.float32)
    _check_grid(as_height_grid(mi.TensorXf(heights)), heights[..., 0])
    _check_grid(as_height_grid(heights), heights[..., 0])

    class Torchish:  # only a .numpy() method, like a CPU torch tensor
        def numpy(self):
            return heights[..., 0]
    _check_grid(as_height_grid(Torchish()), heights[..., 0])

    strided = np.asfortranarray(heights[::-1, ::2, 0])
    grid = as_height_grid(strided)
    _check_grid(grid, strided)
    assert not np.shares_memory(grid, strided)
    same = heights[..., 0].copy()
    assert not np.shares_memory(as_height_grid(same), same)


def test_copy_false_keeps_a_valid_float32_grid_and_copies_the_rest():
    valid = RNG.uniform(0, 1, (5, 7)).astype(np.float32)
    assert np.shares_memory(as_height_grid(valid, copy=False), valid)
    for other in (valid.astype(np.float64), np.asfortranarray(valid), valid[:, ::2]):
        grid = as_height_grid(other, copy=False)
        _check_grid(grid, other.astype(np.float32))
        assert not np.shares_memory(grid, other)
    holes = valid.copy()
    holes[2, 3] = np.nan
    before = holes.copy()
    grid = as_height_grid(holes, nodata_fill='nearest', copy=False)
    assert not np.shares_memory(grid, holes) and np.isfinite(grid).all()
    np.testing.assert_array_equal(holes, before)  # NaN where it was: the fill is a copy's


def test_valid_grids_load_without_a_mask_of_the_whole_grid():
    """A valid grid's scan for invalid samples and sentinels allocates blocks, not a mask of
    a byte per sample (4 MiB here); the result is the float32 grid (a view where no copy is
    needed)."""
    heights = RNG.uniform(100, 900, (2049, 2049)).astype(np.float32)
    for values, result_bytes in ((heights, 0), (heights.astype(np.int16), heights.nbytes)):
        tracemalloc.start()
        try:
            grid = as_height_grid(values, copy=False)
            peak = tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()
        _check_grid(grid, values.astype(np.float32))
        assert peak - result_bytes < heights.size // 2, (values.dtype, peak)


@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf, -9999.0])
def test_an_invalid_sample_in_the_last_block_is_found(bad):
    """Invalid samples and sentinels are found wherever they are, in the blocks after the
    first as well (the grid spans several blocks of the scan)."""
    heights = RNG.uniform(100, 900, (1100, 1100)).astype(np.float32)
    assert heights.size > heightmap._SCAN_BLOCK
    heights[-1, -1] = bad
    with pytest.raises(HeightMapError, match=r'\b1 (invalid )?samples?\b'):
        as_height_grid(heights)
    filled = as_height_grid(heights, nodata=-9999.0 if bad == -9999.0 else None,
                            nodata_fill='nearest')
    assert filled[-1, -1] == heights[-2, -1]  # from the sample above, the first neighbour


@pytest.mark.parametrize('values, shape', [
    (np.zeros(5), r'\(5,\)'),
    (np.zeros((3, 4, 3)), r'\(3, 4, 3\)'),
    (np.zeros((2, 3, 4, 1)), r'\(2, 3, 4, 1\)'),
    (np.float32(1), r'\(\)'),
])
def test_bad_shapes(values, shape):
    with pytest.raises(HeightMapError, match=rf'grid7: got an array of shape {shape}; expected'):
        as_height_grid(values, source='grid7')


@pytest.mark.parametrize('shape', [(1, 9), (9, 1), (0, 0), (1, 1, 1)])
def test_too_few_samples(shape):
    with pytest.raises(HeightMapError, match=r'tiny: .*at least 2x2 samples \(one cell\)'):
        as_height_grid(np.zeros(shape), source='tiny')
    assert MIN_SAMPLES == 2


@pytest.mark.parametrize('values', [
    np.ones((2, 2), bool), np.ones((2, 2), complex),
    np.array([['a', 'b'], ['c', 'd']]), np.ones((2, 2), object)])
def test_bad_dtypes(values):
    with pytest.raises(HeightMapError, match=r'data: unsupported dtype'):
        as_height_grid(values)


def test_ragged_list():
    with pytest.raises(HeightMapError, match=r'data: cannot convert list'):
        as_height_grid([[1, 2], [3]])


def test_absurd_size_never_allocates():
    huge = np.broadcast_to(np.float32(0), (200000, 200000))
    with pytest.raises(HeightMapError, match=r'200000 x 200000 = 40000000000 samples '
                       r'\(~\d+\.\d GiB needed\) is too large.*MAX_SAMPLES.*downsample or tile'):
        as_height_grid(huge)
    assert MAX_SAMPLES == 2**31 - 1


def test_a_thin_grid_is_measured_as_stored():
    """2 x (2^30 - 1) samples are fewer than MAX_SAMPLES, but in whole tiles of 8 x 8 they
    would take 8 x 2^30 values, past 32-bit indices."""
    thin = np.broadcast_to(np.float32(0), (2, 2**30 - 1))
    with pytest.raises(HeightMapError, match=r'2 x 1073741823 = 2147483646 samples .*'
                       r'MAX_SAMPLES.*8589934592 stored in whole tiles of 8 x 8'):
        as_height_grid(thin)


def _declaring(path, rows, cols):
    """A file ``path`` whose header declares ``rows`` x ``cols`` samples it does not hold."""
    suffix = path.suffix
    if suffix == '.npy':
        with open(path, 'wb') as file:
            np.lib.format.write_array_header_1_0(
                file, {'descr': '<f4', 'fortran_order': False, 'shape': (rows, cols)})
    elif suffix == '.png':
        def chunk(kind, data):
            return (len(data).to_bytes(4, 'big') + kind + data
                    + zlib.crc32(kind + data).to_bytes(4, 'big'))
        path.write_bytes(b'\x89PNG\r\n\x1a\n' + chunk(b'IHDR', struct.pack(
            '>IIBBBBB', cols, rows, 16, 0, 0, 0, 0)) + chunk(b'IEND', b''))
    elif suffix == '.pfm':
        path.write_bytes(f'Pf\n{cols} {rows}\n-1.0\n'.encode() + bytes(16))
    else:  # an EXR of 2 x 2 samples whose data window says rows x cols
        _write_exr(path, {'Z': np.zeros((2, 2), np.float32)})
        data = path.read_bytes()
        at = data.index(b'dataWindow\0box2i\0') + len(b'dataWindow\0box2i\0') + 4
        path.write_bytes(data[:at] + struct.pack('<4i', 0, 0, cols - 1, rows - 1)
                         + data[at + 16:])
    return path


@pytest.mark.parametrize('suffix', ['.npy', '.png', '.pfm', '.exr'])
def test_a_file_too_large_is_refused_by_its_header(tmp_path, monkeypatch, suffix):
    """Refused by the size its header declares, before its samples are decoded: these
    headers hold none, and had been refused as unreadable (a real file of as many samples
    had been decoded, into gigabytes, before it was refused)."""
    path = _declaring(tmp_path / f'huge{suffix}', 2000, 3000)
    monkeypatch.setattr(heightmap.os, 'sysconf', lambda name: 1024)  # 1 MiB "machine"
    with pytest.raises(HeightMapError, match=r'huge\.\w+: 2000 x 3000 = 6000000 samples .*'
                                             r'physical memory; downsample or tile'):
        load_height_file(path)


def test_more_than_physical_memory(monkeypatch):
    monkeypatch.setattr(heightmap.os, 'sysconf', lambda name: 1024)  # 1 MiB "machine"
    lazy = np.broadcast_to(np.float32(0), (1000, 1000))
    with pytest.raises(HeightMapError, match=r'1000 x 1000 = 1000000 samples .*GiB.*'
                       r'physical memory; downsample or tile'):
        as_height_grid(lazy)


# --- no-data -----------------------------------------------------------------

@pytest.mark.parametrize('bad', [np.nan, np.inf, -np.inf])
def test_non_finite_is_an_error(bad):
    values = np.arange(12, dtype=np.float64).reshape(3, 4)
    values[1, 2] = values[2, 3] = bad
    with pytest.raises(HeightMapError, match=r"scan: 2 invalid samples .*\(row, col\) = \(1, 2\).*"
                       r"nodata_fill='min' or 'nearest'"):
        as_height_grid(values, source='scan')


@pytest.mark.parametrize('dtype, sentinel', [
    (np.int16, -32768), (np.uint16, 65535),
    (np.float32, -3.4028235e38), (np.float64, -1.7976931348623157e308)])
def test_sentinels_need_nodata(dtype, sentinel):
    values = np.array([[10, 20, 30], [40, sentinel, 60]], dtype=dtype)
    with pytest.raises(HeightMapError, match=r'dem: 1 samples equal .*no-data value; pass nodata='):
        as_height_grid(values, source='dem', nodata_fill='nearest')
    grid = as_height_grid(values, nodata=values[1, 1].item(), nodata_fill='min')
    _check_grid(grid, np.array([[10, 20, 30], [40, 10, 60]], np.float32))


def test_int16_sentinel_message():
    dem = np.full((4, 4), 100, np.int16)
    dem[0, :3] = -32768
    with pytest.raises(HeightMapError,
                       match=r'3 samples equal -32768.*int16.*nodata=-32768.*nodata_fill'):
        as_height_grid(dem)


def dem_with_sentinels(dtype, sentinel, row, columns):
    """The sample DEM as ``dtype`` with ``sentinel`` at ``row``, ``columns``, and the
    sentinel's value in that type."""
    dem = jacksboro_dem().astype(dtype)
    dem[row, columns] = sentinel
    return dem, dem[row, columns][0].item()


@pytest.mark.parametrize('dtype, sentinel', [
    (np.float32, -32768), (np.float32, -9999), (np.float64, -99999), (np.int16, -9999)])
def test_sentinels_far_below_the_others_are_voids(dtype, sentinel):
    """A DEM of 236..1076 m with a few sentinels: refused as an int16 raster's -32768 is,
    unless they are declared (nodata) or said to be real (nodata_fill='keep')."""
    dem, value = dem_with_sentinels(dtype, sentinel, 100, slice(200, 203))
    with pytest.raises(HeightMapError, match=(
            rf"dem: 3 samples equal {re.escape(repr(value))}, a conventional no-data value, "
            rf"far below the other samples \(236 \.\. 1076\); pass nodata={re.escape(repr(value))}"
            r" together with nodata_fill='min' or 'nearest' to fill them, or "
            r"nodata_fill='keep' if they are real heights")):
        as_height_grid(dem, source='dem')
    assert as_height_grid(dem, nodata_fill='keep')[100, 200] == np.float32(value)
    filled = as_height_grid(dem, nodata=value, nodata_fill='nearest')
    np.testing.assert_array_equal(filled[100, 200:203], dem[99, 200:203])


@pytest.mark.parametrize('dtype, sentinel, nodata', [
    (np.int16, -32768, -9999), (np.float32, -3.4028235e38, -9999),
    (np.float32, -9999, -3.4028234663852886e38)])
def test_a_second_sentinel_beside_nodata_is_refused(dtype, sentinel, nodata):
    """A declared nodata covers its own value only; another conventional one is still a pit
    (an explicit nodata turned the check off)."""
    dem, value = dem_with_sentinels(dtype, sentinel, 7, slice(9, 11))
    with pytest.raises(HeightMapError, match=(
            rf"dem: 2 samples equal {re.escape(repr(value))}, .*; only samples equal to "
            rf"nodata={re.escape(repr(nodata))} are declared missing: pass "
            rf"nodata={re.escape(repr(value))} instead")):
        as_height_grid(dem, nodata=nodata, nodata_fill='nearest', source='dem')
    filled = as_height_grid(dem, nodata=value, nodata_fill='nearest')
    np.testing.assert_array_equal(filled[7, 9:11], dem[6, 9:11])


def test_sentinel_values_within_the_range_are_heights():
    """Bathymetry down to -11000 m: -9999 is a depth; a field of nothing but -9999 too."""
    depths = np.linspace(-11000, 8800, 40 * 50, dtype=np.float32).reshape(40, 50)
    depths[3, 4] = -9999
    np.testing.assert_array_equal(as_height_grid(depths), depths)
    np.testing.assert_array_equal(as_height_grid(np.full((3, 3), -9999.0)), -9999)


def test_sentinels_in_a_data_tensor():
    dem = jacksboro_dem().astype(np.float32)
    dem[0, 0] = -9999
    with pytest.raises(Exception, match=r"heightfield 'data': 1 samples equal -9999\.0, .*"
                                        r"pass nodata=-9999\.0 .*nodata_fill='keep'"):
        mi.load_dict({'type': 'heightfield', 'data': tensor(dem)})
    field = mi.load_dict({'type': 'heightfield', 'data': tensor(dem), 'nodata_fill': 'keep'})
    assert mi.traverse(field)['data'].numpy().min() == -9999


def test_keep_refuses_non_finite_and_nodata():
    with pytest.raises(HeightMapError, match=r"1 invalid samples \(NaN/Inf\).*nodata_fill='min'"):
        as_height_grid(np.array([[1, np.nan], [2, 3]]), nodata_fill='keep')
    with pytest.raises(HeightMapError, match=r"nodata=0 declares samples missing, "
                                             r"nodata_fill='keep' takes every sample"):
        as_height_grid(np.zeros((2, 2)), nodata=0, nodata_fill='keep')


HOLES = np.array([[1, np.nan, np.nan, 4, 5],
                  [1, np.nan, np.nan, 4, 5],
                  [2, 2, np.nan, 3, -7]])


def test_fill_min():
    expected = np.where(np.isnan(HOLES), -7, HOLES).astype(np.float32)
    _check_grid(as_height_grid(HOLES, nodata_fill='min'), expected)


def test_fill_nearest():
    # Each hole takes the value of a valid sample at the fewest 4-neighbour
    # steps; ties go to the neighbour above, then below, left, right:
    # (1, 1) has 2 below and 1 left -> 2; (2, 2) has 2 left and 3 right -> 2.
    expected = np.array([[1, 1, 4, 4, 5],
                         [1, 2, 4, 4, 5],
                         [2, 2, 2, 3, -7]], np.float32)
    _check_grid(as_height_grid(HOLES, nodata_fill='nearest'), expected)


def test_fill_nearest_large_hole_and_nodata():
    values = np.full((30, 41), -9999.0)  # odd corner-to-corner distance: no ties
    values[29, 40] = 7.5
    values[0, 0] = 2.5
    grid = as_height_grid(values, nodata=-9999, nodata_fill='nearest')
    rows, cols = np.indices(values.shape)
    expected = np.where(rows + cols < (29 - rows) + (40 - cols), 2.5, 7.5)
    _check_grid(grid, expected.astype(np.float32))
    assert np.count_nonzero(values == -9999) == 30 * 41 - 2  # caller's array untouched


def test_a_mask_declares_samples_missing_whatever_they_hold():
    values = np.array([[1, -32768, 3], [4, 5, 6]], np.int16)
    valid = values != -32768
    with pytest.raises(HeightMapError, match=r"m: 1 invalid samples \(masked out by the "
                                             r"file's mask\), first at .* \(0, 1\)"):
        as_height_grid(values, valid=valid, source='m')
    _check_grid(as_height_grid(values, valid=valid, nodata_fill='min'),
                np.array([[1, 1, 3], [4, 5, 6]], np.float32))
    with pytest.raises(HeightMapError, match=r"valid declares samples missing, "
                                             r"nodata_fill='keep' takes every sample"):
        as_height_grid(values, valid=valid, nodata_fill='keep')
    with pytest.raises(HeightMapError, match=r"valid has shape \(3, 2\), the heights "
                                             r"\(2, 3\)"):
        as_height_grid(values, valid=valid.T)


def _grown(values):
    """'nearest' by its definition: the valid region grown by one 4-neighbour step per pass,
    each new sample taking the neighbour above, else below, left, right."""
    heights, valid = values.copy(), np.isfinite(values)
    neighbours = ((np.s_[1:, :], np.s_[:-1, :]), (np.s_[:-1, :], np.s_[1:, :]),
                  (np.s_[:, 1:], np.s_[:, :-1]), (np.s_[:, :-1], np.s_[:, 1:]))
    while not valid.all():
        grown = valid.copy()
        for dst, src in neighbours:
            take = ~grown[dst] & valid[src]
            heights[dst][take] = heights[src][take]
            grown[dst] |= take
        valid = grown
    return heights.astype(np.float32)


@pytest.mark.parametrize('block', [1 << 20, 7])
def test_fill_nearest_is_the_growth_by_steps(monkeypatch, block):
    """Random voids, sparse to nearly total, in whole-grid and in tiny blocks."""
    monkeypatch.setattr(heightmap, '_SCAN_BLOCK', block)
    rng = np.random.default_rng(5)
    for density in np.repeat((0.02, 0.1, 0.5, 0.9), 10):
        rows, cols = rng.integers(2, 30, 2)
        values = rng.integers(0, 1000, (rows, cols)).astype(np.float64)
        values[rng.random((rows, cols)) > density] = np.nan
        values.flat[rng.integers(values.size)] = 3.0
        _check_grid(as_height_grid(values, nodata_fill='nearest'), _grown(values))


@pytest.mark.parametrize('fill', ['error', 'min', 'nearest'])
def test_all_invalid(fill):
    with pytest.raises(HeightMapError, match=r'void: all 6 samples are invalid'):
        as_height_grid(np.full((2, 3), np.nan), nodata_fill=fill, source='void')
    with pytest.raises(HeightMapError, match=r'all 4 samples are invalid .*nodata=0'):
        as_height_grid(np.zeros((2, 2), np.int32), nodata=0, nodata_fill=fill)


def test_unknown_nodata_fill():
    with pytest.raises(HeightMapError, match=r"m: unknown nodata_fill='mean'; valid values are "
                       r"'error', 'min', 'nearest', 'keep'"):
        as_height_grid(np.zeros((2, 2)), nodata_fill='mean', source='m')


@pytest.mark.parametrize('nodata', ['-9999', True, [0]])
def test_bad_nodata(nodata):
    with pytest.raises(HeightMapError, match=r'data: nodata must be a real number'):
        as_height_grid(np.zeros((2, 2)), nodata=nodata)


def test_error_is_value_error():
    assert issubclass(HeightMapError, ValueError)


@pytest.mark.parametrize('name', ['notes.exr', 'notes.png', 'notes.pfm', 'notes.npy',
                                  'notes.tif'])
def test_a_file_named_as_a_height_map_that_is_none_fails_its_check(tmp_path, name):
    # check_height_file is what frame sequences run on every file before the first frame: a
    # text file of a height map's extension had passed, and stopped the sequence later.
    (tmp_path / name).write_text('frames 0 and 1: waves')
    with pytest.raises(HeightMapError, match=re.escape(str(tmp_path / name))):
        heightmap.check_height_file(tmp_path / name)


def test_a_png_holding_an_exr_passes_its_check_by_its_header(tmp_path, monkeypatch):
    heights = RNG.uniform(0, 1, (5, 7)).astype(np.float32)
    _write_exr(tmp_path / 'h.png', {'Y': heights})
    monkeypatch.setattr(heightmap, '_read_channels', None)  # checked without decoding it
    assert heightmap.check_height_file(tmp_path / 'h.png') == tmp_path / 'h.png'
    monkeypatch.undo()
    _check_grid(load_height_file(tmp_path / 'h.png'), heights)


def test_the_recursion_limit_met_while_reading_is_no_corrupt_file(tmp_path):
    """Mitsuba's parallel loader nests fields' loads until Python's recursion limit; met
    inside NumPy's reading of a ``.npy`` header it is a SystemError of Python's ``ast``, which
    had been reported as a corrupt file: it stays a recursion error (the shape names the fix),
    and other errors of the readers still name the file."""
    from mi_heightfield.heightmap import _checked_call

    def failing(error):
        raise error

    path = tmp_path / 'h.npy'
    with pytest.raises(RecursionError, match='AST constructor recursion depth mismatch'):
        _checked_call(path, failing, SystemError('AST constructor recursion depth mismatch'))
    with pytest.raises(RecursionError):
        _checked_call(path, failing, RecursionError('maximum recursion depth exceeded'))
    with pytest.raises(HeightMapError, match=r"cannot read .*h\.npy: bad"):
        _checked_call(path, failing, SystemError('bad'))
