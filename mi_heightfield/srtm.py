"""SRTM height tiles: ``N36W085.hgt``, NASA's zipped ``N36W085.SRTMGL1.hgt.zip``, and the
gzipped ``N36W085.hgt.gz`` of the AWS Terrain Tiles' ``skadi`` set.

The Shuttle Radar Topography Mission's DEMs (SRTMGL1 and SRTMGL3, NASADEM's ``.hgt``, and
the many mirrors of SRTM v2 and v3) come as tiles of one degree by one degree: raw
big-endian int16 heights in metres (over the EGM96 geoid), no header, the northern row first.
The name says where the tile lies: ``N36W085`` is the tile whose south-west sample lies at
36° N, 85° W. A tile holds 1201 x 1201 samples (3 arc-seconds) or 3601 x 3601 (1
arc-second), 1801 columns x 3601 rows for 1-arc-second tiles that some providers thin above
50° of latitude. Its outer rows and columns lie on the whole degrees, so a tile repeats the
border samples of the tiles beside it, and a ``filename`` pattern of tiles
(:mod:`mi_heightfield.mosaic`) merges them into one field without a crack. -32768 marks a
void (SRTM v2's; v3 and NASADEM are filled).

They are read as GDAL's SRTMHGT driver (3.6) reads them: the first seven characters of the
name place the tile (``N``/``S``, two digits of latitude, ``E``/``W``, three of longitude,
either case), the file's size tells the grid (no other size is a tile), the samples are
points on a grid of EPSG:4326 whose south-west one lies at the named corner, and -32768 is
the no-data value. A ``.hgt.zip`` file is read without unpacking it to disk: its member of
the tile's seven characters and ``.hgt``, as GDAL's ``/vsizip/`` finds it; a ``.hgt.gz``
file as GDAL 3.6 reads it through ``/vsigzip/`` (its size from the gzip trailer, before any
decompression).
"""

import gzip
import re
import zipfile
from pathlib import Path

import numpy as np

from .geotiff import ANGULAR_UNITS, Crs, RasterGrid
from .heightmap import SRTM_SUFFIXES, HeightMapError, StoredBand

#: Bytes of a tile: its ``(rows, cols)`` of 2-byte samples.
TILE_SHAPES = {2 * 1201 * 1201: (1201, 1201), 2 * 3601 * 3601: (3601, 3601),
               2 * 3601 * 1801: (3601, 1801)}
#: SRTM's void value.
VOID = -32768
#: The heights' unit, as GDAL names it.
UNITS = 'm'
#: The tile's name: hemisphere, latitude, hemisphere, longitude, then a dot.
_NAME = re.compile(r'([NS])(\d\d)([EW])(\d\d\d)\.', re.IGNORECASE)


def is_tile(path):
    """Whether ``path`` is named as an SRTM tile's file is
    (:data:`~mi_heightfield.heightmap.SRTM_SUFFIXES`)."""
    return str(path).lower().endswith(SRTM_SUFFIXES)


def tile_corner(path):
    """``(latitude, longitude)`` in degrees of the south-west sample of the tile ``path``,
    from its name; a name that does not begin as a tile's is refused."""
    name = Path(path).name
    match = _NAME.match(name)
    if match is None:
        raise HeightMapError(
            f"{path}: an SRTM tile's name places it (e.g. N36W085.hgt: its south-west sample "
            f"at 36 N, 85 W), and {name!r} does not begin so; rename it to its tile's "
            f"corner, or convert it with gdal_translate to a GeoTIFF")
    north, latitude, east, longitude = match.groups()
    latitude = int(latitude) * (1 if north.upper() == 'N' else -1)
    longitude = int(longitude) * (1 if east.upper() == 'E' else -1)
    if not (-90 <= latitude <= 89 and -180 <= longitude <= 179):
        raise HeightMapError(
            f"{path}: its name places its south-west sample at latitude {latitude}, "
            f"longitude {longitude}, where no tile lies (-90..89, -180..179); rename it to "
            f"its tile's corner")
    return latitude, longitude


def _zip_member(archive, path):
    """The ``.hgt`` member of the zipped tile ``archive`` (a ``ZipFile``) that GDAL reads:
    the tile's seven characters and ``.hgt``, in either case."""
    wanted = Path(path).name[:7].lower() + '.hgt'
    for member in archive.infolist():
        if member.filename.lower() == wanted:
            return member
    names = ', '.join(member.filename for member in archive.infolist()[:5]) or 'nothing'
    raise HeightMapError(f"{path}: a zipped SRTM tile holds {Path(path).name[:7]}.hgt, and "
                         f"this one holds {names}; unzip it and give the .hgt file")


def tile_shape(path):
    """``(rows, cols)`` of the tile ``path`` by its size (a zipped one's member's, without
    unpacking it): a file of any other size is refused, naming the sizes of tiles."""
    tile_corner(path)
    name = str(path).lower()
    if name.endswith('.zip'):
        with zipfile.ZipFile(path) as archive:
            size = _zip_member(archive, path).file_size
    elif name.endswith('.gz'):  # the trailer's size of the data (mod 2^32: a tile is less)
        with open(path, 'rb') as file:
            file.seek(-4, 2)
            size = int.from_bytes(file.read(4), 'little')
    else:
        size = Path(path).stat().st_size
    if size not in TILE_SHAPES:
        shapes = ', '.join(f"{cols} x {rows} ({nbytes:,} bytes)"
                           for nbytes, (rows, cols) in TILE_SHAPES.items())
        raise HeightMapError(
            f"{path}: {size:,} bytes, where an SRTM tile of 2-byte samples is {shapes}; "
            f"it is not a whole tile (a truncated download?): fetch it again")
    return TILE_SHAPES[size]


def read_tile(path):
    """``({'1': (rows, cols) int16 heights}, {'1': StoredBand}, None)``, as
    :func:`~mi_heightfield.geotiff.read_geotiff` gives a GeoTIFF's band: the tile's samples,
    northern row first, with -32768 as its no-data value."""
    rows, cols = tile_shape(path)
    name = str(path).lower()
    if name.endswith('.zip'):
        with zipfile.ZipFile(path) as archive:
            data = archive.read(_zip_member(archive, path))
    elif name.endswith('.gz'):
        data = gzip.decompress(Path(path).read_bytes())
    else:
        data = Path(path).read_bytes()
    heights = np.frombuffer(data, dtype='>i2').reshape(rows, cols).astype(np.int16)
    band = StoredBand(nodata=str(VOID), nodata_source="SRTM void value", units=UNITS)
    return {'1': heights}, {'1': band}, None


def tile_grid(path):
    """The :class:`~mi_heightfield.geotiff.RasterGrid` of the tile ``path``: GDAL's
    geotransform of it (the corners of its pixels, whose centres are its samples), in
    EPSG:4326, its heights in metres."""
    (rows, cols), (latitude, longitude) = tile_shape(path), tile_corner(path)
    dx, dy = 1.0 / (cols - 1), -1.0 / (rows - 1)
    return RasterGrid(rows, cols, longitude - dx / 2, latitude + 1 - dy / 2, dx, dy, 0.5,
                      Crs('EPSG:4326', angular=ANGULAR_UNITS[9102]), UNITS)
