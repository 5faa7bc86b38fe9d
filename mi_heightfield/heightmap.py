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
* No-data: NaN, +Inf and -Inf samples are always invalid, and so are samples
  equal to ``nodata`` when it is given. Without ``nodata``, the conventional
  sentinels -32768 (int16), 65535 (uint16) and float values <= -1e38
  (e.g. GDAL's -3.4028235e38) are rejected, because silently treating them
  as heights would create deep pits; pass ``nodata=<sentinel>`` to declare
  them. Invalid samples are handled by ``nodata_fill``: ``'error'``
  (default) raises, ``'min'`` replaces them with the lowest valid height,
  ``'nearest'`` with the height of the nearest valid sample (4-neighbour
  distance). An input without any valid sample is always an error.
"""

import numbers
import os
from pathlib import Path

import numpy as np

__all__ = ['HeightMapError', 'load_height_file', 'as_height_grid',
           'MIN_SAMPLES', 'MAX_SAMPLES']

MIN_SAMPLES = 2          # per axis: one cell needs 2x2 samples
MAX_SAMPLES = 2**31 - 1  # total rows*cols: samples are addressed with 32-bit indices

# float32 heights + their min/max mipmap (~6 B) plus the float32 copy made here.
_BYTES_PER_SAMPLE = 6 + 4
_NODATA_FILLS = ('error', 'min', 'nearest')
_INT_SENTINELS = {np.dtype(np.int16): -32768, np.dtype(np.uint16): 65535}
_FLOAT_SENTINEL = -1e38
_REMEDY = "pass nodata_fill='min' or 'nearest' to fill them, or clean the data"
_SUPPORTED = ('.exr', '.png', '.pfm', '.npy')

# (destination, source) slice pairs: every sample may take its value from the
# sample above, below, left and right of it (in this priority order).
_NEIGHBOURS = (
    (np.s_[1:, :], np.s_[:-1, :]),
    (np.s_[:-1, :], np.s_[1:, :]),
    (np.s_[:, 1:], np.s_[:, :-1]),
    (np.s_[:, :-1], np.s_[:, 1:]),
)


class HeightMapError(ValueError):
    """Raised for every problem with a height map file or array."""


def load_height_file(path, *, channel=None, nodata=None, nodata_fill='error'):
    """Read a height map file and validate it with :func:`as_height_grid`.

    Supported formats:

    * ``.exr``: float16/float32 (or uint32) OpenEXR, read with the OpenEXR
      package. Single-channel files need no ``channel``; for multi-channel
      files pass its name, e.g. ``channel='Y'``, ``'R'`` or ``'Z'``.
    * ``.png``: 8-bit or 16-bit PNG, read with ``mitsuba.Bitmap``. The raw
      integer codes (0..255 or 0..65535) are used as heights, NOT normalised
      to [0, 1]; scale the result yourself if the codes encode metres.
      Grayscale files need no ``channel``; RGB/RGBA files need one of
      ``'R'``, ``'G'``, ``'B'``, ``'A'``.
    * ``.pfm``: portable float map, read with ``mitsuba.Bitmap``.
    * ``.npy``: NumPy array file, read without pickle support.

    ``nodata`` and ``nodata_fill`` are passed to :func:`as_height_grid`.
    Returns a C-contiguous ``float32`` array of shape ``(rows, cols)``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in ('.tif', '.tiff'):
        raise HeightMapError(
            f"{path}: TIFF is not supported (mitsuba.Bitmap cannot read it); "
            "convert it to EXR or .npy first, e.g. with GDAL or "
            "np.save(path, array)")
    if suffix not in _SUPPORTED:
        raise HeightMapError(
            f"{path}: unsupported file extension {suffix or '(none)'!r}; "
            f"supported are {', '.join(_SUPPORTED)}")
    if not path.is_file():
        raise HeightMapError(f"{path} does not exist; check the path")
    if suffix == '.npy' and channel is not None:
        raise HeightMapError(
            f"{path}: channel={channel!r} only applies to image files; "
            "slice the .npy array yourself and use as_height_grid")

    try:
        channels = _read_channels(path, suffix)
    except Exception as exc:
        raise HeightMapError(
            f"cannot read {path}: {exc}; the file may be corrupt or not a "
            f"valid {suffix} file") from exc
    return as_height_grid(_pick_channel(channels, channel, path),
                          nodata=nodata, nodata_fill=nodata_fill,
                          source=str(path))


def _read_channels(path, suffix):
    """Return ``{channel name: 2-D array}`` (or the bare array for .npy)."""
    if suffix == '.npy':
        return np.load(path, allow_pickle=False)
    if suffix == '.exr':
        import OpenEXR
        with OpenEXR.File(str(path), separate_channels=True) as exr:
            return {name: ch.pixels for name, ch in exr.channels().items()}
    import mitsuba as mi
    bitmap = mi.Bitmap(str(path))
    pixels = np.array(bitmap)
    names = [field.name for field in bitmap.struct_()]
    if pixels.ndim == 2:
        return {names[0]: pixels}
    return {name: pixels[..., i] for i, name in enumerate(names)}


def _pick_channel(channels, channel, path):
    """Select ``channel`` from a reader result, or its only channel."""
    if not isinstance(channels, dict):
        return channels
    names = ', '.join(channels)
    if channel is None:
        if len(channels) == 1:
            return next(iter(channels.values()))
        raise HeightMapError(
            f"{path} has {len(channels)} channels ({names}); pass channel=<name> "
            "to choose the one holding the heights")
    if channel not in channels:
        raise HeightMapError(
            f"{path}: channel={channel!r} not found; available channels: {names}")
    return channels[channel]


def as_height_grid(values, *, nodata=None, nodata_fill='error', source='data'):
    """Validate ``values`` and return them as a height grid.

    ``values`` may be a NumPy array, anything convertible with
    ``np.asarray`` (``__array__``, e.g. Dr.Jit tensors such as
    ``mi.TensorXf``), an object with a ``.numpy()`` method, or nested lists.
    Accepted shapes are ``(rows, cols)`` and ``(rows, cols, 1)``, with at
    least 2 samples per axis. Integer and float dtypes are accepted; heights
    are kept as given (see the module docstring for units, axis convention
    and the no-data policy). ``source`` names the input in error messages.

    Returns a new C-contiguous ``float32`` array of shape ``(rows, cols)``;
    the caller's array is never modified.
    """
    if nodata_fill not in _NODATA_FILLS:
        raise HeightMapError(
            f"{source}: unknown nodata_fill={nodata_fill!r}; valid values are "
            f"{', '.join(map(repr, _NODATA_FILLS))}")
    if nodata is not None and (isinstance(nodata, bool)
                               or not isinstance(nodata, numbers.Real)):
        raise HeightMapError(
            f"{source}: nodata must be a real number or None, got {nodata!r}")

    # Check the shape before converting, so huge lazy arrays never allocate.
    shape = getattr(values, 'shape', None)
    if not isinstance(shape, tuple):
        values = _to_numpy(values, source)
        shape = values.shape
    rows, cols = _check_shape(shape, source)
    arr = _to_numpy(values, source)
    if arr.dtype.kind not in 'iuf':
        raise HeightMapError(
            f"{source}: unsupported dtype {arr.dtype}; heights must be "
            "integer or floating point numbers")
    arr = arr.reshape(rows, cols)
    with np.errstate(over='ignore'):
        heights = np.array(arr, dtype=np.float32, order='C', copy=True)

    if nodata is None:
        _reject_sentinels(arr, source)
        invalid = ~np.isfinite(heights)
    else:
        invalid = ~np.isfinite(heights) | (arr == nodata)
    if invalid.all():
        raise HeightMapError(
            f"{source}: all {invalid.size} samples are invalid "
            f"({_invalid_kinds(nodata)}); there is no height data to use")
    if invalid.any():
        _fill_invalid(heights, invalid, nodata, nodata_fill, source)
    return heights


def _invalid_kinds(nodata):
    return 'NaN/Inf' if nodata is None else f'NaN/Inf or nodata={nodata!r}'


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


def _check_shape(shape, source):
    """Return ``(rows, cols)`` or raise for bad or oversized shapes."""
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
    gib = samples * _BYTES_PER_SAMPLE / 2**30
    if samples > MAX_SAMPLES:
        reason = f"more than MAX_SAMPLES = {MAX_SAMPLES} (32-bit indexing)"
    else:
        try:
            memory = os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES')
        except (AttributeError, ValueError, OSError):
            memory = None
        if memory is None or samples * _BYTES_PER_SAMPLE <= memory:
            return rows, cols
        reason = f"more than the {memory / 2**30:.1f} GiB of physical memory"
    raise HeightMapError(
        f"{source}: {rows} x {cols} = {samples} samples (~{gib:.1f} GiB "
        f"needed) is too large: {reason}; downsample or tile the height map")


def _reject_sentinels(arr, source):
    """Raise if ``arr`` holds a conventional no-data sentinel value."""
    if arr.dtype in _INT_SENTINELS:
        value = _INT_SENTINELS[arr.dtype]
        hits = arr == value
        what = f"{value}, the conventional {arr.dtype} no-data value"
    elif arr.dtype.kind == 'f' and arr.dtype.itemsize >= 4:
        hits = np.isfinite(arr) & (arr <= _FLOAT_SENTINEL)
        value = arr[hits][0].item() if hits.any() else None
        what = (f"{value!r}; values <= {_FLOAT_SENTINEL:g} are a conventional "
                "float no-data value")
    else:
        return
    count = int(np.count_nonzero(hits))
    if count:
        raise HeightMapError(
            f"{source}: {count} samples equal {what}; pass nodata={value!r} "
            f"together with nodata_fill='min' or 'nearest' to fill them "
            "(or clean the data)")


def _fill_invalid(heights, invalid, nodata, nodata_fill, source):
    """Apply the ``nodata_fill`` policy to ``heights`` in place."""
    if nodata_fill == 'error':
        row, col = np.unravel_index(np.argmax(invalid), invalid.shape)
        raise HeightMapError(
            f"{source}: {np.count_nonzero(invalid)} invalid samples "
            f"({_invalid_kinds(nodata)}), first at (row, col) = ({row}, {col}); {_REMEDY}")
    if nodata_fill == 'min':
        heights[invalid] = heights[~invalid].min()
        return
    # 'nearest': grow the valid region by one 4-neighbour step per pass. Each
    # pass only reads samples valid before it, so values spread by distance.
    # Terminates because at least one sample is valid and the grid is connected.
    valid = ~invalid
    while not valid.all():
        grown = valid.copy()
        for dst, src in _NEIGHBOURS:
            take = ~grown[dst] & valid[src]
            heights[dst][take] = heights[src][take]
            grown[dst] |= take
        valid = grown
