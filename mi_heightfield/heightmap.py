"""Loading and validation of height grids.

Everything that enters the height-field plugin passes through
:func:`as_height_grid`, which turns files and in-memory arrays into a
C-contiguous ``float32`` NumPy array of shape ``(rows, cols)``.

Conventions
-----------
* Heights are kept exactly as given, in the caller's units (e.g. metres).
  Nothing is resampled or normalised; non-square and non-power-of-two grids
  are first class. The minimum is 2x2 samples, i.e. one cell.
* Axis convention: the row index ``r`` is the first array axis and the column
  index ``c`` the second one; the plugin later maps rows to y and columns to x.
* Integer inputs are converted to ``float32``. Magnitudes above 2**24 lose
  precision in that conversion (``float32`` has a 24-bit significand).
* A GeoTIFF band that GDAL reads through a scale and an offset holds stored
  values, not heights: its heights are ``stored value x scale + offset``,
  computed in float64 and kept as float32, as GDAL's unscaled reading gives them
  (e.g. int16 decimetres with scale 0.1: metres). Its no-data value and the
  sentinels below are of the stored values, as GDAL's no-data value is.
* No-data: NaN, +Inf and -Inf samples are always invalid, and so are samples
  equal to ``nodata`` when it is given (a GeoTIFF's GDAL no-data value gives it
  unless the caller does: an explicit value overrides the file's, as in GDAL).
  Conventional sentinels other than ``nodata`` are refused, because silently
  treating them as heights would dig pits as deep as the sentinel (tens of
  kilometres): -32768 in int16 and 65535 in uint16 rasters (not in PNG images,
  where 65535 is white, the top of the range), values <= -1e38
  (GDAL's float -3.4028235e38) in any, and -99999, -32768, -32767 and -9999 in
  any raster where they lie farther below all other samples than those
  samples' whole range (a DEM of 310..850 m holding -9999: voids; bathymetry
  down to -11000 m holding -9999: a real depth). The error names the value:
  pass ``nodata=<value>`` to declare it missing, or ``nodata_fill='keep'`` if
  such values are real heights; a second sentinel beside a declared ``nodata``
  (a file tagged -32768 loaded with ``nodata=-9999``) is refused too, since
  only one value can be declared. Invalid samples are
  handled by ``nodata_fill``: ``'error'`` (default) raises, ``'min'``
  replaces them with the lowest valid height, ``'nearest'`` with the height of
  the nearest valid sample (4-neighbour distance), and ``'keep'`` takes every
  finite sample as a height: no sentinel is looked for and a file's no-data tag
  and mask are ignored (NaN and Inf, which have no height, are still refused; with an
  explicit ``nodata`` it is a contradiction, refused too). An input without any
  valid sample is always an error.
"""

import numbers
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .files import file_problem, unreadable
from .mipmap import TILE, tiled_size

__all__ = ['HeightMapError', 'HeightFile', 'StoredBand', 'check_height_file',
           'load_height_file', 'read_height_file',
           'as_height_grid', 'checked_grid_shape', 'may_hold_sentinel', 'reject_sentinels',
           'MIN_SAMPLES', 'MAX_SAMPLES']

MIN_SAMPLES = 2          # per axis: one cell needs 2x2 samples
MAX_SAMPLES = 2**31 - 1  # samples as stored (rows x cols padded to whole tiles, see
                         # mi_heightfield.mipmap): addressed with 32-bit indices

# float32 heights + their min/max mipmap (~6 B) plus the float32 copy validation may make.
_BYTES_PER_SAMPLE = 6 + 4
_NODATA_FILLS = ('error', 'min', 'nearest', 'keep')
#: Sentinels refused wherever they occur (see the module docstring): the integer types' own
#: and, for floats, everything at or below _FLOAT_SENTINEL.
_INT_SENTINELS = {np.dtype(np.int16): -32768, np.dtype(np.uint16): 65535}
_FLOAT_SENTINEL = -1e38
#: Sentinels refused where they lie far below the other samples.
_FAR_SENTINELS = (-99999.0, -32768.0, -32767.0, -9999.0)
#: Samples per block of the scans for invalid samples and sentinels (masks of 1 MiB).
_SCAN_BLOCK = 1 << 20
_REMEDY = "pass nodata_fill='min' or 'nearest' to fill them, or clean the data"
#: SRTM tiles' suffixes (:mod:`mi_heightfield.srtm`): plain, zipped, gzipped.
SRTM_SUFFIXES = ('.hgt', '.hgt.zip', '.hgt.gz')
_SUPPORTED = ('.exr', '.png', '.pfm', '.npy', '.tif', '.tiff', *SRTM_SUFFIXES)
#: The ``nodata_fill`` policies that refuse missing samples rather than fill them
#: (``'keep'`` keeps no-data values as heights, but NaN and Inf have none).
REFUSING_FILLS = ('error', 'keep')


class HeightMapError(ValueError):
    """Raised for every problem with a height map file or array."""


def load_height_file(path, *, channel=None, nodata=None, nodata_fill='error'):
    """The validated height grid of a height map file: :func:`read_height_file`'s
    ``heights``."""
    return read_height_file(path, channel=channel, nodata=nodata,
                            nodata_fill=nodata_fill).heights


@dataclass(frozen=True)
class HeightFile:
    """A height map file's validated grid and the no-data value it was read with, in the
    units of the heights: for a band read through a scale and an offset, the stored no-data
    value x scale + offset (what a void reads as through them), which later heights given
    for the same field, heights too, must not hold."""
    heights: np.ndarray  # C-contiguous float32, (rows, cols)
    nodata: object       # the explicit nodata, else the file's no-data value, else None


@dataclass(frozen=True)
class StoredBand:
    """What a file says of a channel's stored values beyond the values themselves: its
    no-data value, as text, and where it comes from, and the scale and offset that make
    them heights (GDAL's, for a GeoTIFF band; see :mod:`mi_heightfield.geotiff`)."""
    nodata: object = None       # the no-data value's text, or None
    nodata_source: str = ''     # where it is, in words: 'GDAL no-data tag', a side-car's
    nodata_fix: str = ''        # how to fix a no-data value that is no number
    scale: float = 1.0          # height = stored value x scale + offset
    offset: float = 0.0
    units: str = None           # of the heights, as GDAL names the band's unit type, or None

    @property
    def unscale(self):
        """``(scale, offset)`` for :func:`as_height_grid`, or None where they change
        nothing."""
        return None if (self.scale, self.offset) == (1.0, 0.0) else (self.scale, self.offset)


def read_height_file(path, *, channel=None, nodata=None, nodata_fill='error',
                     fill=True):
    """Read a height map file and validate it with :func:`as_height_grid`: a
    :class:`HeightFile`.

    Supported formats:

    * ``.exr``: float16/float32 (or uint32) OpenEXR, read with the OpenEXR
      package. Single-channel files need no ``channel``; for multi-channel
      files pass its name, e.g. ``channel='Y'``, ``'R'`` or ``'Z'``.
    * ``.png``: 8-bit or 16-bit PNG, read with ``mitsuba.Bitmap``. The raw
      integer codes (0..255 or 0..65535) are used as heights, NOT normalised
      to [0, 1]; scale the result yourself if the codes encode metres. The top code is
      white, a height like any other: uint16's no-data value 65535 is one in a raster
      (GeoTIFF, ``.npy``), not in an image.
      Grayscale files need no ``channel``; RGB/RGBA files need one of
      ``'R'``, ``'G'``, ``'B'``, ``'A'``.
    * ``.pfm``: portable float map, read with ``mitsuba.Bitmap``.
    * ``.npy``: NumPy array file, read without pickle support.
    * ``.tif``, ``.tiff``: (Geo)TIFF of any sample type, tiled or in strips, with
      any compression and predictor GDAL writes (:mod:`mi_heightfield.geotiff`; needs
      the optional extra ``geotiff``). Rows as stored; bands are named ``'1'``,
      ``'2'``, ... The band's GDAL no-data value (its side-car ``.aux.xml`` file's, else
      the GDAL_NODATA tag's) is the ``nodata`` value unless one is given (a value that
      is not a number is refused then), and the samples the file's mask (internal, or
      GDAL's side-car ``.msk`` file) marks invalid are missing (both are ignored with
      ``nodata_fill='keep'``). A band GDAL reads through a scale and an offset gives the
      heights stored value x scale + offset; ``nodata``, like the file's, is a stored
      value.
    * ``.hgt``, ``.hgt.zip``, ``.hgt.gz``: an SRTM tile (:mod:`mi_heightfield.srtm`), its
      band named ``'1'``, -32768 its no-data value, as GDAL reads it.

    ``nodata``, ``nodata_fill`` and ``fill`` are passed to :func:`as_height_grid`; the
    :class:`HeightFile` keeps the no-data value used (the file's too), in the units of
    the heights, which later heights given for the same field must not hold either.
    """
    path = check_height_file(path, decode_unknown=False)
    suffix = _format_suffix(path)
    if suffix == '.npy' and channel is not None:
        raise HeightMapError(
            f"{path}: channel={channel!r} only applies to image files; "
            "slice the .npy array yourself and use as_height_grid")

    channels, stored, valid = _read_checked(path, suffix)
    name = _channel_name(channels, channel, path)
    band = stored.get(name, StoredBand())
    source = str(path)
    if nodata is None and band.nodata is not None and nodata_fill != 'keep':
        nodata = _nodata_value(band, path)
        source = f"{path} ({band.nodata_source} {nodata!r})"
    elif nodata is not None and band.nodata is not None:  # as GDAL's -srcnodata overrides it
        source = f"{path} (nodata={nodata!r}, not its {band.nodata_source} {band.nodata})"
    heights = as_height_grid(channels if name is None else channels[name], nodata=nodata,
                             nodata_fill=nodata_fill, source=source,
                             valid=None if nodata_fill == 'keep' else valid,
                             unscale=band.unscale, fill=fill)
    return HeightFile(heights, None if nodata is None else nodata * band.scale + band.offset)


def check_height_file(path, decode_unknown=True):
    """``path`` as a ``Path`` once it is known to be a file of a supported format whose
    header, where it can be read without decoding the samples (:func:`_declared_shape`),
    declares a grid a field can hold; else the :class:`HeightMapError` that reading it
    raises. Frame sequences check every file so before the first frame. A file whose
    header is not recognised (a text file named ``.exr``, say, or a PNG holding a JPEG) is
    decoded here to find out, and a TIFF file's header and side-car ``.aux.xml`` are read
    as its reader reads them (:func:`~mi_heightfield.geotiff.check_geotiff`), unless
    ``decode_unknown`` is false (the caller then reads the file): a text file named as a
    height map, or a TIFF stack, had passed, and stopped a frame sequence once the frames
    before it were rendered."""
    path = Path(path)
    problem = file_problem(path)  # first: a folder has no extension to be refused for
    if problem:
        raise HeightMapError(problem)
    suffix = _format_suffix(path)
    if suffix not in _SUPPORTED:
        # A zipped DEM other than an SRTM tile named as one (NASADEM_HGT_n36w085.zip holds
        # n36w085.hgt): its member is what a field reads.
        unzip = "; unzip it and give the height map it holds" if suffix == '.zip' else ''
        raise HeightMapError(
            f"{path}: unsupported file extension {suffix or '(none)'!r}; "
            f"supported are {', '.join(_SUPPORTED)}{unzip}")
    declared = _declared_shape(path, suffix)
    if declared is not None:  # before decoding: a small file may declare gigabytes
        checked_grid_shape(declared, str(path))
    elif decode_unknown and suffix in ('.tif', '.tiff') and _is_tiff(path):
        from .geotiff import check_geotiff
        _checked_call(path, check_geotiff, path)  # its header and side-car, not its samples
    elif decode_unknown:
        _read_checked(path, suffix)
    return path


def _format_suffix(path):
    """The suffix that tells the format of the file ``path``, in lower case: its last one,
    but ``.hgt.zip`` or ``.hgt.gz`` for a zipped or gzipped SRTM tile."""
    name = path.name.lower()
    return next((suffix for suffix in SRTM_SUFFIXES if suffix.count('.') == 2
                 and name.endswith(suffix)), path.suffix.lower())


def _is_tiff(path):
    """Whether ``path`` begins as a TIFF or BigTIFF file does (its reader checks the rest)."""
    with open(path, 'rb') as file:
        return file.read(4) in (b'II*\x00', b'MM\x00*', b'II+\x00', b'MM\x00+')


def _read_checked(path, suffix):
    """:func:`_read_channels` of ``path``, its failures as the :class:`HeightMapError` that
    names the file."""
    return _checked_call(path, _read_channels, path, suffix)


def _checked_call(path, call, *args):
    """``call(*args)``, a reading of the file ``path``, its failures as the
    :class:`HeightMapError` that names the file."""
    try:
        return call(*args)
    except ImportError as exc:  # an optional reader is not installed
        raise HeightMapError(f"{path}: {exc}") from None
    except (HeightMapError, RecursionError):  # a reason of the readers', or no file's fault
        raise
    except SystemError as exc:  # Python's recursion limit met inside its C code (NumPy's
        if 'recursion' in str(exc):  # .npy header: "AST constructor recursion depth
            raise RecursionError(str(exc)) from exc  # mismatch"): no fault of the file
        raise HeightMapError(unreadable(path, exc)) from exc
    except Exception as exc:
        raise HeightMapError(unreadable(path, exc)) from exc


def _declared_shape(path, suffix):
    """The shape of the samples the height map file ``path`` declares in its header, read
    without decoding them (``.npy``, ``.png``, ``.exr``, ``.pfm``; an SRTM tile's by its
    size; a GeoTIFF's reader checks its own), or None where the header cannot be read so
    (the reader then says why). A grid too large for a field had been refused only once
    decoded: a 65536^2 16-bit PNG takes 8 GiB as codes and 16 GiB as heights, and a
    compressed EXR of a few kilobytes can declare as much."""
    try:
        if suffix in SRTM_SUFFIXES:  # by its size (a zipped one's member's)
            from .srtm import tile_shape
            return tile_shape(path)
        if suffix == '.npy':
            with open(path, 'rb') as file:
                version = np.lib.format.read_magic(file)
                header = np.lib.format.read_array_header_1_0 if version == (1, 0) \
                    else np.lib.format.read_array_header_2_0
                return header(file)[0]
        with open(path, 'rb') as file:
            head = file.read(24)
        if suffix in ('.png', '.pfm') and head[:4] == b'v/1\x01':  # Mitsuba reads OpenEXR
            suffix = '.exr'                                          # by its content
        if suffix == '.png':
            if head[:8] != b'\x89PNG\r\n\x1a\n' or head[12:16] != b'IHDR':
                return None
            return int.from_bytes(head[20:24], 'big'), int.from_bytes(head[16:20], 'big')
        if suffix == '.exr':
            import OpenEXR
            low, high = OpenEXR.File(str(path), header_only=True).header()['dataWindow']
            return int(high[1] - low[1] + 1), int(high[0] - low[0] + 1)
        if suffix == '.pfm':
            with open(path, 'rb') as file:
                kind, cols, rows = file.read(64).split()[:3]
            return (int(rows), int(cols)) if kind in (b'Pf', b'PF') else None
    except Exception:  # not such a file after all: the reader's message says so
        return None
    return None


def _read_channels(path, suffix):
    """``({channel name: 2-D array}, or the bare array for .npy; {channel name:
    StoredBand} of the channels the file says more of (a GeoTIFF's bands), else {}; its
    mask of valid samples or None)``."""
    if suffix == '.npy':
        return np.load(path, allow_pickle=False), {}, None
    if suffix in ('.tif', '.tiff'):
        from .geotiff import read_geotiff
        return read_geotiff(path)
    if suffix in SRTM_SUFFIXES:
        from .srtm import read_tile
        return read_tile(path)
    if suffix == '.exr':
        import OpenEXR
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            return {name: ch.pixels for name, ch in exr.channels().items()}, {}, None
    import mitsuba as mi
    from .exr_threads import exr_safe_threads
    with exr_safe_threads():  # Mitsuba reads an OpenEXR file by its content, whatever its name
        bitmap = mi.Bitmap(str(path))
    pixels = np.array(bitmap)
    if suffix == '.png':  # image codes, exact in float32: 65535 is white, not uint16's no-data
        pixels = pixels.astype(np.float32)
    names = [field.name for field in bitmap.struct_()]
    if pixels.ndim == 2:
        return {names[0]: pixels}, {}, None
    return {name: pixels[..., i] for i, name in enumerate(names)}, {}, None


def _nodata_value(band, path):
    """The number the no-data value of ``band`` (a :class:`StoredBand` of the file
    ``path``) holds; one that holds none is refused (GDAL would read it as 0, a height),
    naming where it is and the ways around it."""
    try:
        return float(band.nodata)
    except ValueError:
        raise HeightMapError(
            f"{path}: its {band.nodata_source} is {band.nodata!r}, not a number; give the "
            f"no-data value with nodata=<value> (or nodata_fill='keep' if the file has no "
            f"voids), or {band.nodata_fix}") from None


def _channel_name(channels, channel, path):
    """The name of the channel to read from a reader result: ``channel``, or its only
    channel; None for a bare array (``.npy``)."""
    if not isinstance(channels, dict):
        return None
    names = ', '.join(channels)
    if channel is None:
        if len(channels) == 1:
            return next(iter(channels))
        raise HeightMapError(
            f"{path} has {len(channels)} channels ({names}); pass channel=<name> "
            "to choose the one holding the heights")
    if channel not in channels:
        raise HeightMapError(
            f"{path}: channel={channel!r} not found; available channels: {names}")
    return channel


def as_height_grid(values, *, nodata=None, nodata_fill='error', source='data', copy=True,
                   valid=None, unscale=None, fill=True):
    """Validate ``values`` and return them as a height grid.

    ``values`` may be a NumPy array, anything convertible with
    ``np.asarray`` (``__array__``, e.g. Dr.Jit tensors such as
    ``mi.TensorXf``), an object with a ``.numpy()`` method, or nested lists.
    Accepted shapes are ``(rows, cols)`` and ``(rows, cols, 1)``, with at
    least 2 samples per axis. Integer and float dtypes are accepted; heights
    are kept as given (see the module docstring for units, axis convention
    and the no-data policy). ``source`` names the input in error messages.
    ``valid``, a boolean ``(rows, cols)`` array or None, is the data's own mask (a GeoTIFF's
    internal one): the samples it marks False are missing, whatever their values.
    ``unscale``, ``(scale, offset)`` or None, makes the values heights as ``value x scale
    + offset`` (a GeoTIFF band's GDAL scale and offset); ``nodata`` and the sentinels are
    then values as given, before the scale. ``fill=False`` leaves the missing samples NaN
    where ``nodata_fill`` would fill them, for a caller that fills them over a larger grid
    (the mosaic of tiles, whose voids are filled from every tile's samples).

    Returns a new C-contiguous ``float32`` array of shape ``(rows, cols)``;
    the caller's array is never modified. With ``copy=False`` a grid that is already
    C-contiguous ``float32`` and needs no filling is returned as is (a view of the
    caller's memory): the shape builds its mipmap from it, which copies the heights into
    tiles anyway, and a 16384^2 grid's copy would be another 1 GiB.
    """
    _check_options(nodata, nodata_fill, valid, source)
    # Check the shape before converting, so huge lazy arrays never allocate.
    shape = getattr(values, 'shape', None)
    if not isinstance(shape, tuple):
        values = _to_numpy(values, source)
        shape = values.shape
    rows, cols = checked_grid_shape(shape, source)
    arr = _to_numpy(values, source)
    if arr.dtype.kind not in 'iuf':
        raise HeightMapError(
            f"{source}: unsupported dtype {arr.dtype}; heights must be "
            "integer or floating point numbers")
    arr = arr.reshape(rows, cols)
    if valid is not None and np.shape(valid) != (rows, cols):
        raise HeightMapError(f"{source}: valid has shape {np.shape(valid)}, the heights "
                             f"{(rows, cols)}; pass a mask of the heights' shape")
    as_is = not copy and unscale is None and arr.dtype == np.float32 and arr.flags.c_contiguous
    heights = arr if as_is else _float32_heights(arr, unscale)

    if nodata_fill != 'keep':
        reject_sentinels(arr, source, nodata, valid)
    masked = None if valid is None or np.all(valid) else ~np.asarray(valid, bool)
    if masked is None and not _any_invalid(heights, arr, nodata):
        return heights
    invalid, kinds = _invalid_samples(heights, arr, nodata, masked, source, unscale)
    policy = nodata_fill if fill or nodata_fill in REFUSING_FILLS else 'mark'
    if invalid.all() and policy != 'mark':
        raise HeightMapError(
            f"{source}: all {invalid.size} samples are invalid ({kinds}); there is no "
            f"height data to use")
    if as_is:  # filled in a copy: the caller's array is never modified
        heights = heights.copy()
    _fill_invalid(heights, invalid, kinds, policy, source)
    return heights


def _check_options(nodata, nodata_fill, valid, source):
    """Refuse an unknown ``nodata_fill``, a ``nodata`` that is no number, and samples
    declared missing (``nodata``, ``valid``) with ``nodata_fill='keep'``."""
    if nodata_fill not in _NODATA_FILLS:
        raise HeightMapError(
            f"{source}: unknown nodata_fill={nodata_fill!r}; valid values are "
            f"{', '.join(map(repr, _NODATA_FILLS))}")
    if nodata is not None and (isinstance(nodata, bool)
                               or not isinstance(nodata, numbers.Real)):
        raise HeightMapError(
            f"{source}: nodata must be a real number or None, got {nodata!r}")
    declared = f"nodata={nodata!r}" if nodata is not None else \
        "valid" if valid is not None else None
    if declared and nodata_fill == 'keep':
        raise HeightMapError(
            f"{source}: {declared} declares samples missing, nodata_fill='keep' "
            f"takes every sample as a height; drop {declared.split('=')[0]}, or fill them "
            f"with nodata_fill='min' or 'nearest'")


def _float32_heights(arr, unscale):
    """The values ``arr`` as a new C-contiguous float32 array of heights: as they are, or
    for ``unscale = (scale, offset)`` ``value x scale + offset`` in float64, as GDAL's
    unscaled reading computes them, block by block (a float64 copy of the grid would be
    another 8 bytes per sample). Values beyond float32's range become infinite here;
    :func:`_reject_overflow` names them."""
    with np.errstate(over='ignore'):
        if unscale is None:
            return np.array(arr, dtype=np.float32, order='C', copy=True)
        scale, offset = unscale
        heights = np.empty(arr.shape, np.float32)
        rows = max(1, _SCAN_BLOCK // arr.shape[1])
        for start in range(0, arr.shape[0], rows):
            block = np.s_[start:start + rows]
            heights[block] = arr[block].astype(np.float64) * scale + offset
        return heights


def _invalid_samples(heights, arr, nodata, masked, source, unscale):
    """``(mask of the invalid samples, what made them invalid in words)``: NaN or Inf in
    ``heights``, equal to ``nodata`` in ``arr``, or ``masked``. Finite values of ``arr``
    that only became infinite as float32 heights (through ``unscale``) are refused."""
    nonfinite = ~np.isfinite(heights)
    missing = None if nodata is None else arr == nodata
    declared = missing if masked is None else masked if missing is None else missing | masked
    _reject_overflow(nonfinite, arr, declared, source, unscale)
    kinds = [('NaN/Inf', nonfinite), (f'nodata={nodata!r}', missing),
             ("masked out by the file's mask", masked)]
    words = ' and '.join(kind for kind, where in kinds if where is not None and where.any())
    return (nonfinite if declared is None else nonfinite | declared), words


def _any_invalid(heights, arr, nodata):
    """Whether any sample is NaN or Inf in ``heights`` or equals ``nodata`` in ``arr``,
    tested in blocks of rows: a mask of the whole grid would be another byte per sample
    (0.25 GiB at 16384^2) on every load of valid data."""
    rows = max(1, _SCAN_BLOCK // heights.shape[1])
    for start in range(0, heights.shape[0], rows):
        block = np.s_[start:start + rows]
        if not np.isfinite(heights[block]).all():
            return True
        if nodata is not None and (arr[block] == nodata).any():
            return True
    return False


def _reject_overflow(nonfinite, arr, missing, source, unscale):
    """Raise where finite input values (other than the ``missing`` ones) became infinite
    as float32 heights, named by their heights (through ``unscale``, see
    :func:`_float32_heights`)."""
    if unscale is None and (arr.dtype.kind != 'f' or arr.dtype.itemsize <= 4):
        return  # unscaled, only wider floats overflow float32
    overflow = nonfinite & np.isfinite(arr)
    if missing is not None:
        overflow &= ~missing
    if overflow.any():
        values = arr if unscale is None else arr.astype(np.float64) * unscale[0] + unscale[1]
        raise HeightMapError(f"{source}: {float32_overflow(values, overflow, 'samples')}")


def float32_overflow(values, overflow, noun):
    """The sentence for the finite ``values`` at ``overflow`` that became infinite as
    float32 heights (counted as ``noun``), with the fix."""
    return (f"{np.count_nonzero(overflow)} {noun} (e.g. {values[overflow].flat[0]:g}) lie "
            f"beyond float32's range (±{np.finfo(np.float32).max:.3g}), in which heights "
            f"are kept; divide them by a power of ten and give the shape that factor as "
            f"'scale'")


def _to_numpy(values, source):
    """Convert array-likes (``__array__``, ``.numpy()``, lists) to NumPy."""
    if isinstance(values, np.ndarray):
        return values
    try:
        if not hasattr(values, '__array__') and callable(getattr(values, 'numpy', None)):
            values = values.numpy()
        return np.asarray(values)
    except (TypeError, ValueError) as exc:
        raise HeightMapError(
            f"{source}: cannot convert {type(values).__name__} to a numeric "
            f"array ({exc}); pass a 2-D array, tensor or nested list") from exc


def checked_grid_shape(shape, source):
    """Return ``(rows, cols)`` or raise for bad or oversized shapes (beyond 32-bit indices
    once padded to the mipmap's tiles, or beyond the machine's memory); ``source`` names
    the input in the message."""
    shape = tuple(int(n) for n in shape)
    if not (len(shape) == 2 or (len(shape) == 3 and shape[2] == 1)):
        raise HeightMapError(
            f"{source}: got an array of shape {shape}; expected a 2-D "
            "(rows, cols) grid or (rows, cols, 1); select a single channel "
            "of multi-channel data, e.g. values[..., 0]")
    rows, cols = shape[:2]
    if rows < MIN_SAMPLES or cols < MIN_SAMPLES:
        raise HeightMapError(
            f"{source}: got {rows} x {cols} samples; at least "
            f"{MIN_SAMPLES}x{MIN_SAMPLES} samples (one cell) are needed")

    samples = rows * cols
    stored = tiled_size(cols, rows)  # the samples padded to the mipmap's whole tiles
    gib = stored * _BYTES_PER_SAMPLE / 2**30
    if stored > MAX_SAMPLES:
        reason = (f"more than MAX_SAMPLES = {MAX_SAMPLES} (32-bit indexing; {stored} "
                  f"stored in whole tiles of {TILE} x {TILE})")
    else:
        try:
            memory = os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES')
        except (AttributeError, ValueError, OSError):
            memory = None
        if memory is None or stored * _BYTES_PER_SAMPLE <= memory:
            return rows, cols
        reason = f"more than the {memory / 2**30:.1f} GiB of physical memory"
    raise HeightMapError(
        f"{source}: {rows} x {cols} = {samples} samples (~{gib:.1f} GiB "
        f"needed) is too large: {reason}; downsample or tile the height map")


def _sentinel(arr, nodata=None, valid=None):
    """``(value, samples equal to it, why it is a sentinel)`` for the conventional no-data
    value ``arr`` holds (see the module docstring) besides the samples declared missing
    (equal to ``nodata``, or False in the mask ``valid``), or None."""
    floating = arr.dtype.kind == 'f'
    limits = np.finfo if floating else np.iinfo  # initial values of min, max
    top, bottom = limits(arr.dtype).max, limits(arr.dtype).min
    # Reductions first, masks only where a sentinel may be: a mask of the whole grid is a
    # byte per sample (0.25 GiB at 16384^2). The lowest finite sample: fmin passes over
    # NaN, and only a -Inf needs the mask.
    lowest = np.fmin.reduce(arr, axis=None) if floating else arr.min()
    if np.isnan(lowest) or lowest == -np.inf:
        lowest = np.min(arr, where=np.isfinite(arr), initial=top)
    lowest = lowest.item()
    if arr.dtype in _INT_SENTINELS:
        value = _INT_SENTINELS[arr.dtype]  # the type's lowest (int16) or highest (uint16)
        if value != nodata and value == (lowest if value == bottom else arr.max()):
            hits = arr == value if valid is None else (arr == value) & valid
            if hits.any():
                return value, hits, f"the conventional {arr.dtype} no-data value"
    if lowest > max(_FAR_SENTINELS):  # also without the declared samples
        return None
    usable = np.isfinite(arr) if valid is None else np.isfinite(arr) & valid
    if nodata is not None:
        usable &= arr != nodata
    if lowest <= _FLOAT_SENTINEL and (hits := usable & (arr <= _FLOAT_SENTINEL)).any():
        return (np.min(arr, where=hits, initial=top).item(), hits,
                f"values <= {_FLOAT_SENTINEL:g} are a conventional float no-data value")
    others = usable & ~np.isin(arr, _FAR_SENTINELS)
    if not others.any():
        return None
    low = np.min(arr, where=others, initial=top).item()
    high = np.max(arr, where=others, initial=bottom).item()
    for value in _FAR_SENTINELS:
        if low - value > high - low and (hits := usable & (arr == value)).any():
            return (arr.dtype.type(value).item(), hits, f"a conventional no-data value, far "
                    f"below the other samples ({low:g} .. {high:g})")
    return None


def may_hold_sentinel(largest):
    """Whether float heights whose largest magnitude is ``largest`` can hold one of the
    float sentinels :func:`reject_sentinels` refuses (all lie at -9999 or below): a test
    that spares most grids the scan."""
    return largest >= min(abs(value) for value in _FAR_SENTINELS)


def reject_sentinels(arr, source, nodata=None, valid=None):
    """Raise if ``arr`` holds a conventional no-data sentinel value other than the declared
    ``nodata`` (one no-data value is declared, so a second is a pit nobody asked for) where
    the mask ``valid`` (if any) holds."""
    found = _sentinel(arr, nodata, valid)
    if found is None:
        return
    value, hits, why = found
    if nodata is None:
        fix = (f"pass nodata={value!r} together with nodata_fill='min' or 'nearest' to fill "
               f"them, or nodata_fill='keep' if they are real heights (or clean the data)")
    else:
        fix = (f"only samples equal to nodata={nodata!r} are declared missing: pass "
               f"nodata={value!r} instead if these are the voids, or replace one of the two "
               f"values in the data first (e.g. with numpy.where)")
    raise HeightMapError(f"{source}: {np.count_nonzero(hits)} samples equal {value!r}, {why}; "
                         f"{fix}")


def _fill_invalid(heights, invalid, kinds, nodata_fill, source):
    """Apply the ``nodata_fill`` policy to ``heights`` in place; ``kinds`` says what made
    the ``invalid`` samples invalid."""
    if nodata_fill in REFUSING_FILLS:
        row, col = np.unravel_index(np.argmax(invalid), invalid.shape)
        raise HeightMapError(
            f"{source}: {np.count_nonzero(invalid)} invalid samples "
            f"({kinds}), first at (row, col) = ({row}, {col}); {_REMEDY}")
    if nodata_fill == 'mark':  # left for the caller to fill (as_height_grid's fill=False)
        heights[invalid] = np.nan
    elif nodata_fill == 'min':
        heights[invalid] = heights[~invalid].min()
    else:
        _fill_nearest(heights, invalid)


def _fill_nearest(heights, invalid):
    """Give the ``invalid`` samples of ``heights`` (in place) the height of the nearest
    valid sample: the fewest 4-neighbour steps away (|dr| + |dc|). Of several as near, the
    one a growth of the valid region by one step per pass brings, taking from the neighbour
    above, then below, left, right: the topmost of those above the sample, else the
    bottommost of those below, else the left one in its row.

    Exact and separable, in O(rows x cols): the nearest valid sample in each row
    (:func:`_nearest_columns`), then the best of those rows down each column that has
    invalid samples (:func:`_nearest_rows`), in blocks of about ``_SCAN_BLOCK`` samples
    (4 bytes per sample beyond them). The growth took a pass per step of the widest void;
    measured on x86-64, one core:

    ==============================  ===========  =========
    invalid samples                 growth       this
    ==============================  ===========  =========
    all but a corner, 513^2         0.22 s       0.02 s
    all but a corner, 2049^2        15 s         0.31 s
    all but a corner, 3601^2        (~90 s)      0.86 s
    half, at random, 2049^2         0.09 s       0.24 s
    ==============================  ===========  =========
    """
    rows, cols = heights.shape
    nearest = _nearest_columns(~invalid)
    columns = np.flatnonzero(invalid.any(axis=0))
    width = max(1, _SCAN_BLOCK // rows)
    for start in range(0, columns.size, width):
        block = columns[start:start + width]
        source = _nearest_rows(nearest[:, block], block, rows + cols)
        r, c = np.nonzero(invalid[:, block])
        heights[r, block[c]] = heights[source[r, c], nearest[source[r, c], block[c]]]


def _nearest_columns(valid):
    """The column of the valid sample nearest to each sample in its row (the left one of
    two as near), or -1 in a row without one."""
    rows, cols = valid.shape
    index = np.arange(cols, dtype=np.int32)
    nearest = np.empty(valid.shape, np.int32)
    height = max(1, _SCAN_BLOCK // cols)
    for start in range(0, rows, height):
        block = valid[start:start + height]
        left = np.maximum.accumulate(np.where(block, index, -1), axis=1)  # -1: none
        right = np.minimum.accumulate(np.where(block, index, cols)[:, ::-1], axis=1)[:, ::-1]
        nearer_right = (right < cols) & ((left < 0) | (right - index < index - left))
        nearest[start:start + height] = np.where(nearer_right, right, left)
    return nearest


def _nearest_rows(nearest, columns, far):
    """For the ``columns`` whose nearest valid samples by row are ``nearest``
    (:func:`_nearest_columns`), the row r' of each sample's nearest valid sample: the least
    ``|r - r'| + |c - nearest[r', c]|``, the topmost r' above r of those as near, else the
    bottommost below, else r. ``far`` exceeds every distance. Both are running minima
    (above r and below it) of keys that hold the distance and, in their low bits, the row
    that breaks ties (int32 where they fit: half the memory traffic)."""
    rows = nearest.shape[0]
    bits = (rows - 1).bit_length()
    low = (1 << bits) - 1
    dtype = np.int32 if (far + rows) << bits < 2**31 else np.int64
    r = np.arange(rows, dtype=dtype)[:, None]
    across = np.where(nearest < 0, far, np.abs(nearest - columns)).astype(dtype)
    up = np.minimum.accumulate(((across - r) << bits) | r, axis=0)
    down = np.minimum.accumulate((((across + r) << bits) | (low - r))[::-1], axis=0)[::-1]
    up_row, up_cost = up & low, (up >> bits) + r
    down_row, down_cost = low - (down & low), (down >> bits) - r
    above = (up_row < r) & (up_cost <= down_cost)
    below = ~above & (down_row > r) & (down_cost <= up_cost)
    return np.where(above, up_row, np.where(below, down_row, r))
