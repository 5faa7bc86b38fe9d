"""GeoTIFF height maps (SRTM, Copernicus DEM, USGS 3DEP, lidar DEMs): samples, no-data values,
scales and offsets, and georeferencing.

Reader: ``tifffile`` with ``imagecodecs`` (the optional extra ``geotiff``:
``pip install 'mi-heightfield[geotiff]'``), chosen over ``rasterio`` (GDAL) by measuring
both on Python 3.11, x86-64 Linux:

==============================  ==========================  ==========================
                                tifffile + imagecodecs      rasterio (bundles GDAL)
==============================  ==========================  ==========================
files written by GDAL 3.6       19 of 19                    19 of 19
decoded exactly
wheels                          0.2 + 26.5 MB               35.9 MB + 0.5 MB of deps
installed                       81 MiB                      110 MiB
import and read the two test    +30 ms                      +100 ms
files, beyond numpy's import
read 4096^2 float32, deflate,   0.50 s                      0.26 s
predictor 3, tiled
==============================  ==========================  ==========================

The 19 files: float32 with no compression, LZW, deflate, ZSTD, LZMA, PackBits, LERC,
LERC + deflate, LERC + ZSTD; LZW, deflate and ZSTD with the floating-point predictor (3),
tiled; int16 LZW, deflate and ZSTD with the horizontal predictor (2), tiled; a
cloud-optimised GeoTIFF (COG, with overviews), a BigTIFF, and the two files of
``tests/data``. ``tifffile`` alone (0.2 MB) decodes only 6 of them: LZW, ZSTD and both
predictors need ``imagecodecs``, so the extra holds both. Both readers decode everything a
DEM comes in; the pair is the smaller and quicker to import, and brings no second copy of
GDAL, PROJ and libtiff into a process that already holds Mitsuba's libraries. What
``rasterio`` would add, the interpretation of coordinate reference systems, this module
needs only for the grid's geotransform and units, which ``tifffile`` decodes from the
GeoKeys. (``tifffile`` fails to parse GDAL's float no-data tag ``-3.4028234663852886e+38``
as float32 and reports 0; the tag is read here as the text it is.)

Bands (:func:`read_geotiff`) as GDAL reads them: a band's no-data value is its
``NoDataValue`` in the side-car ``.aux.xml`` (GDAL's PAM), else the GDAL_NODATA tag's; its
scale and offset are the GDAL_METADATA tag's items of role ``scale`` and ``offset`` for it,
else the side-car's ``Scale`` and ``Offset`` (GDAL 3.6 reads them in these orders), and its
heights are ``stored value x scale + offset``, its no-data value a stored value. The unit
of its heights is GDAL's unit type of the band: the GDAL_METADATA tag's item of role
``unittype``, else the side-car's ``UnitType``, else the unit of the vertical CRS of
``VerticalCSTypeGeoKey``, else ``VerticalUnitsGeoKey``'s (:attr:`GeoReference.height_units`).

Georeferencing (:func:`georeference`): the field's object space ``[-1, 1]^2`` spans the
raster's sample centres, and a north-up GeoTIFF stores its northern row first, so row 0
lies at object ``y = -1`` but must lie north. The transform maps object space to *ground
coordinates*: x east and y north, in the CRS's units (metres for geographic CRSs, whose
degrees are converted with the lengths of a degree at the raster's centre, or at the
ground origin's latitude), relative to the raster's centre, or to a ground origin that
tiles of one CRS share (so world coordinates stay small, as float32 rendering needs), z =
the height times ``scale``. For a north-up file that is a mirror (y scaled by a negative
factor), which turns the geometric normal down, so the field flips its normals back:
:attr:`GeoReference.flip_normals`. The shape's ``georeference`` parameter does both.
A geographic CRS's coordinates are read in its angular unit (``GeogAngularUnitsGeoKey``), and
without a model type key a file naming a geographic CRS and no projected one is geographic
(as GDAL reads it). A raster spanning more than :data:`FLAT_LATITUDES` of latitude is laid
flat with a warning in Mitsuba's log. What cannot be placed right is refused with its tag and
the fix, not passed on as a ground of size 0, Inf or NaN: steps or origins that are not finite
and non-zero, control points, rotated grids, geocentric or unknown models, rows beyond the
poles.

The georeferencing and the CRS come from where GDAL (3.6, checked with its GetGeoTransform and
GetSpatialRef) reads a GeoTIFF's, in its order: the side-car ``.aux.xml`` (GeoTransform, SRS as
WKT), the file's model tags and GeoKeys, its world file (``.tfw``, ``.tifw``, ``.wld``: the
first pixel's centre, whatever ``GTRasterTypeGeoKey`` says). A world file names no CRS, and
without one the degrees-or-metres question has no answer: such a file is refused.
"""

import logging
import re
import xml.etree.ElementTree as ElementTree
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import crs_units
from .files import file_problem, unreadable
from .heightmap import SRTM_SUFFIXES, HeightMapError, StoredBand, checked_grid_shape

EXTRA = "pip install 'mi-heightfield[geotiff]'"
#: Suffixes of the files :func:`georeference` places: GeoTIFFs, and SRTM tiles
#: (:mod:`mi_heightfield.srtm`).
GEOREFERENCED_SUFFIXES = ('.tif', '.tiff', *SRTM_SUFFIXES)
#: GeoTIFF's ``GTRasterTypeGeoKey``: sample values stand for the pixel's area (the
#: raster point of a sample is its pixel's centre), or for a point at its corner.
PIXEL_IS_AREA, PIXEL_IS_POINT = 1, 2
#: GeoTIFF's ``GTModelTypeGeoKey``.
MODEL_PROJECTED, MODEL_GEOGRAPHIC, MODEL_GEOCENTRIC = 1, 2, 3
#: EPSG codes of GeoTIFF's ``GeogAngularUnitsGeoKey`` that are multiples of a degree:
#: (the unit's name, in the plural; degrees per unit). The sexagesimal encodings (9107,
#: 9108, 9110, 9111, ...: degrees, minutes and seconds packed in one number) are not.
ANGULAR_UNITS = {9101: ('radians', 180 / np.pi), 9102: ('degrees', 1.0),
                 9103: ('arc-minutes', 1 / 60), 9104: ('arc-seconds', 1 / 3600),
                 9105: ('grads', 0.9), 9106: ('gons', 0.9),
                 9109: ('microradians', 180e-6 / np.pi), 9112: ('centesimal minutes', 0.009),
                 9113: ('centesimal seconds', 0.00009), 9114: ('mils', 360 / 6400),
                 9122: ('degrees', 1.0)}
#: Latitudes (degrees) a geographic raster may span before :func:`georeference`, which
#: measures it with the lengths of a degree at its centre, warns that its size is off.
FLAT_LATITUDES = 10.0
#: GeoTIFF's code for a CRS or a unit the file defines itself instead of naming its EPSG code.
USER_DEFINED = 32767
#: WGS 84's semi-major axis (m) and squared eccentricity.
WGS84_A = 6378137.0
WGS84_E2 = (2 - 1 / 298.257223563) / 298.257223563
#: The model tags that georeference a GeoTIFF in the file itself.
MODEL_TAGS = ('ModelTransformation', 'ModelTiepoint', 'ModelPixelScale')
#: WKT keywords of projected, geographic and compound CRSs (WKT 1 and 2).
WKT_PROJECTED = ('PROJCS', 'PROJCRS', 'PROJECTEDCRS')
WKT_GEOGRAPHIC = ('GEOGCS', 'GEOGCRS', 'GEOGRAPHICCRS')
WKT_COMPOUND = ('COMPD_CS', 'COMPOUNDCRS')
#: WKT 2's geodetic CRS (WKT2_2015 writes a geographic CRS so): geographic with an
#: ellipsoidal coordinate system, geocentric with a Cartesian one.
WKT_GEODETIC = ('GEODCRS', 'GEODETICCRS')
#: WKT keywords of a local (engineering) CRS, as GDAL reads a GeoTIFF's user-defined
#: projected CRS without a projection ("Local grid"): planar coordinates in its unit, placed
#: as a projected CRS's (a Cartesian one; WKT 2 also allows others).
WKT_LOCAL = ('LOCAL_CS', 'ENGCRS', 'ENGINEERINGCRS')
#: WKT 2's CRS bound to a transformation into another (a datum shift to WGS 84, as PROJ
#: writes a CRS with TOWGS84): its coordinates are its source CRS's.
WKT_BOUND = ('BOUNDCRS',)
_NODATA_TAG = 42113  # GDAL_NODATA: the no-data value as ASCII text
_METADATA_TAG = 42112  # GDAL_METADATA: GDAL's metadata as XML, the bands' scales among them


class GeoReferenceError(HeightMapError):
    """A readable GeoTIFF that :func:`georeference` cannot place on its ground (no
    georeferencing, or a grid not aligned with its CRS's axes); ``to_world`` still can."""


def _unplaceable(message):
    """The :class:`GeoReferenceError` of ``message`` (what is wrong and its fix), with the
    way round it every such refusal offers: placing the field without the georeference."""
    return GeoReferenceError(f"{message}, or place it with to_world instead of georeference")


def degree_lengths(latitude):
    """Metres per degree of longitude and of latitude at ``latitude`` (degrees), on the
    WGS 84 ellipsoid: a degree of its parallel and of its meridian there (a sphere's
    lengths are off by up to 0.9% north-south at high latitudes)."""
    phi = np.radians(latitude)
    w = 1 - WGS84_E2 * np.sin(phi) ** 2
    radian = np.pi / 180
    return (float(radian * WGS84_A * np.cos(phi) / np.sqrt(w)),
            float(radian * WGS84_A * (1 - WGS84_E2) / w ** 1.5))


def _not_about_the_nodata_tag(record):
    """tifffile logs an error for a float no-data tag it cannot cast (GDAL's
    -3.4028234663852886e+38, see the module docstring); :func:`read_geotiff` reads it."""
    return 'GDAL_NODATA' not in record.getMessage()


def _tifffile():
    """The ``tifffile`` module, with ``imagecodecs`` present (LZW and the predictors)."""
    try:
        import imagecodecs  # noqa: F401  (tifffile decodes LZW, ZSTD, predictors with it)
        import tifffile
    except ImportError as error:
        raise ImportError(f"reading GeoTIFF needs the optional packages tifffile and "
                          f"imagecodecs ({error}); install them with {EXTRA}") from None
    log = logging.getLogger('tifffile')
    if _not_about_the_nodata_tag not in log.filters:
        log.addFilter(_not_about_the_nodata_tag)
    return tifffile


def _image_page(tif, path):
    """The page of ``tif`` (the file ``path``) holding its image: the first at full
    resolution, which a thumbnail may precede and a COG's overviews and masks follow. A file
    holding several images, as pages (a stack) or as the slices of a 3-D page, is refused: a
    height map is one 2-D image, and the first of several would be a wrong field, read
    without a word."""
    images = [page for page in tif.pages if not (page.is_reduced or page.is_mask)]
    pages, page = len(images), (images or tif.pages)[0]
    if pages > 1:
        found, select = f"{pages} images (TIFF pages)", ", key=<its index>)"
    elif page.imagedepth > 1:
        found, select = f"a 3-D image of {page.imagedepth} slices", ")[<its index>]"
    else:
        return page
    raise HeightMapError(
        f"{path} holds {found}; a height map is a single 2-D image (of one or more bands, "
        f"chosen with channel): write the one holding the heights to a file of its own, e.g. "
        f"tifffile.imwrite('heights.tif', tifffile.imread('{path}'{select})")


def _valid_mask(tif, page, path):
    """Where the image ``page`` of ``tif`` (the file ``path``) holds valid samples by its
    mask, or None without one: its internal mask (the first mask page of its size; GDAL
    writes it after the image), else the first page of GDAL's side-car mask file
    ``path.msk``, which GDAL writes where a mask is not internal (per-band masks, or
    ``GDAL_TIFF_INTERNAL_MASK=NO``) and reads as the file's mask. A side-car of one mask per
    band, for several bands, is refused: the mask of the band a field takes is not known
    here."""
    rows, cols = page.imagelength, page.imagewidth
    for other in tif.pages:
        if other.is_mask and other.shape[:2] == (rows, cols):
            return other.asarray() != 0
    sidecar = next((found for found in (Path(f'{path}.msk'), Path(f'{path}.MSK'))
                    if found.is_file()), None)
    if sidecar is None:
        return None
    try:
        valid = _tifffile().imread(str(sidecar), key=0)
    except Exception as error:  # named, not taken for the image file's own corruption
        raise HeightMapError(unreadable(sidecar, error)) from error
    if valid.shape != (rows, cols):
        raise HeightMapError(
            f"{path}: its side-car mask file {sidecar} holds {valid.shape} samples, not one "
            f"mask of {rows} x {cols} (per-band masks, which this reader does not read); "
            f"write the band with its mask inside the file: gdal_translate --config "
            f"GDAL_TIFF_INTERNAL_MASK YES -b <band> -mask mask,<band> {path} masked.tif")
    return valid != 0


@dataclass(frozen=True)
class _SideCar:
    """What GDAL's side-car file ``<file>.aux.xml`` (its PAM: where GDAL keeps what it did
    not write into the file's own tags, e.g. with ``-co PROFILE=GeoTIFF`` or
    ``PROFILE=BASELINE``, or for a file opened read-only) says of the file: nothing without
    one (see the module docstring for the order GDAL reads it in)."""
    name: str = ''              # the side-car's file name
    bands: dict = field(default_factory=dict)  # {band number: {'NoDataValue' | ...: text}}
    geotransform: tuple = None  # GDAL's six numbers (x0, dx, rx, y0, ry, dy), or None
    srs: str = None             # the CRS as WKT, or None


def _side_car(path):
    """The :class:`_SideCar` of the file ``path``; one that cannot be read, or whose
    numbers are none, is refused, naming it. Ignored, a no-data value of 0 there had been a
    height of 0."""
    sidecar = Path(f'{path}.aux.xml')
    if not sidecar.is_file():
        return _SideCar()
    try:
        root = ElementTree.parse(sidecar).getroot()
        bands = {int(band.get('band', 1)): {field.tag: field.text.strip() for field in band
                                            if field.tag in ('NoDataValue', 'Scale', 'Offset',
                                                             'UnitType') and field.text}
                 for band in root.iter('PAMRasterBand')}
        for fields in bands.values():
            for name in set(fields) & {'Scale', 'Offset'}:
                float(fields[name])  # a number, else the side-car is named as unreadable
        transform = root.findtext('GeoTransform')
        geotransform = None if transform is None else \
            tuple(float(number) for number in transform.split(','))
        if geotransform is not None and len(geotransform) != 6:
            raise ValueError(f"its GeoTransform holds {len(geotransform)} numbers, not 6")
    except (OSError, ElementTree.ParseError, ValueError) as error:
        raise HeightMapError(unreadable(sidecar, error)) from error
    srs = (root.findtext('SRS') or '').strip() or None
    return _SideCar(sidecar.name, bands, geotransform, srs)


def _tag_items(page, path):
    """``{band number: {role: value}}`` of the GDAL_METADATA tag of ``page`` (the file
    ``path``): its items of role ``scale`` or ``offset`` (numbers; the other one is 1 or 0
    then, as GDAL reads it: e.g. heights stored as int16 decimetres with scale 0.1) and
    ``unittype`` (the unit of the band's values, text). A tag that cannot be read is
    refused: what the stored values mean is not known."""
    items = {}
    tag = page.tags.get(_METADATA_TAG)
    try:
        found = () if tag is None else \
            ElementTree.fromstring(str(tag.value).strip('\x00 ')).iter('Item')
        for item in found:
            role = item.get('role')
            if role in ('scale', 'offset', 'unittype') and item.get('sample') is not None:
                band = items.setdefault(int(item.get('sample')) + 1, {})
                band[role] = (item.text or '').strip() if role == 'unittype' \
                    else float(item.text)
    except (ElementTree.ParseError, TypeError, ValueError) as error:
        raise HeightMapError(
            f"{path}: its GDAL_METADATA tag cannot be read ({error}), so whether GDAL reads "
            f"its bands through a scale and an offset is not known; have GDAL write the "
            f"file again: gdal_translate {path} rewritten.tif") from None
    return items


def _vertical_units(metadata):
    """The unit of the heights that the GeoKeys ``metadata`` name, as GDAL reads them: the
    unit of the vertical CRS of ``VerticalCSTypeGeoKey``, else EPSG's name of the
    ``VerticalUnitsGeoKey`` unit; None where they name neither."""
    crs, code = metadata.get('VerticalCSTypeGeoKey'), metadata.get('VerticalUnitsGeoKey')
    unit = crs_units.vertical_unit(crs) if crs is not None else None
    code = unit if unit is not None else code
    if code is None or int(code) == USER_DEFINED:
        return None
    return _length_unit_name(code)


def _length_unit_name(code):
    """EPSG's name of the unit of length ``code``, or its code in words for one EPSG does
    not name a unit of length."""
    return crs_units.length_unit_name(code) or f"EPSG unit {int(code)}"


def _stored_bands(page, side_car, path):
    """``{band name: StoredBand}`` of the bands of ``page`` (the file ``path``, whose
    side-car bands are ``side_car``) as GDAL reads them (see the module docstring). A scale
    or offset that is not finite is refused: no height follows from it."""
    tag = page.tags.get(_NODATA_TAG)
    tag_nodata = None if tag is None else str(tag.value).strip('\x00 ')
    items = _tag_items(page, path)
    vertical = _vertical_units(page.geotiff_tags or {})
    bands, count = {}, page.samplesperpixel
    for number in range(1, count + 1):
        fields, tagged = side_car.get(number, {}), items.get(number, {})
        factors = {'scale', 'offset'} & set(tagged)
        scale, offset = (tagged.get('scale', 1.0), tagged.get('offset', 0.0)) if factors else \
            (float(fields.get('Scale', 1.0)), float(fields.get('Offset', 0.0)))
        where = "its GDAL_METADATA tag" if factors else f"its side-car {path}.aux.xml"
        if not np.isfinite([scale, offset]).all():
            raise HeightMapError(
                f"{path}: {where} gives band {number} the scale {scale!r} and offset "
                f"{offset!r}, through which its stored values are no heights; fix them: "
                f"gdal_edit.py -scale <scale> -offset <offset> {path}")
        if 'NoDataValue' in fields:
            source = f"side-car {Path(path).name}.aux.xml's NoDataValue" + (
                f" of band {number}" if count > 1 else "")
            nodata, fix = fields['NoDataValue'], f"fix or remove it in {path}.aux.xml"
        else:
            nodata, source = tag_nodata, "GDAL no-data tag"
            fix = (f"fix the tag (GDAL_NODATA): gdal_edit.py -a_nodata <value> {path} "
                   f"(-unsetnodata to remove it)")
        # The unit GDAL gives the band: the tag's, the side-car's, the vertical CRS's.
        units = tagged.get('unittype') or fields.get('UnitType') or vertical
        bands[str(number)] = StoredBand(nodata, source, fix, scale, offset, units)
    return bands


def _checked_header(tif, path):
    """``(image page, {band name: StoredBand})`` of ``tif`` (the file ``path``), once its
    header and side-car ``.aux.xml`` are known to describe an image a field can take (see
    :func:`read_geotiff`), without decoding its samples."""
    side_car = _side_car(path)
    page = _image_page(tif, path)
    checked_grid_shape((page.imagelength, page.imagewidth), str(path))
    return page, _stored_bands(page, side_car.bands, path)


def check_geotiff(path):
    """Raise what :func:`read_geotiff` raises for the header and side-car ``.aux.xml`` of
    the (Geo)TIFF file ``path`` (a stack, a raster too large, a GDAL_METADATA tag that
    cannot be read, ...), without decoding its samples: frame sequences check every file so
    before the first frame."""
    with _tifffile().TiffFile(str(path)) as tif:
        _checked_header(tif, path)


def read_geotiff(path):
    """``({band name: (rows, cols) array of stored values}, {band name: StoredBand}, mask
    of valid samples or None)`` of a (Geo)TIFF file.

    Bands are named ``'1'``, ``'2'``, ... as GDAL numbers them; rows as stored. A band's
    :class:`~mi_heightfield.heightmap.StoredBand` holds its no-data value, the text of its
    NoDataValue in GDAL's side-car ``.aux.xml`` file or of the file's ``GDAL_NODATA`` tag
    (a number, as GDAL writes it; read as one only where it is used, so that a file with a
    broken tag still loads with an explicit ``nodata``), and its GDAL scale and offset
    (see the module docstring). The mask is the file's internal one (GDAL's per-dataset
    mask, a page of its own) or its side-car ``.msk`` file's, if it marks any sample
    invalid. A file of several images (a stack) is refused, and so is a raster too large
    for a field, by the size its header declares: before decoding, since a small
    compressed file may declare gigabytes of samples.
    """
    with _tifffile().TiffFile(str(path)) as tif:
        page, stored = _checked_header(tif, path)
        pixels = page.asarray()
        valid = _valid_mask(tif, page, path)
    if 'S' in page.axes:  # samples per pixel, interleaved (YXS) or planar (SYX): bands
        bands = list(np.moveaxis(pixels, page.axes.index('S'), 0))
    else:
        bands = [pixels]
    valid = None if valid is None or valid.all() else valid
    return {str(i + 1): band for i, band in enumerate(bands)}, stored, valid


@dataclass(frozen=True)
class GeoReference:
    """Where a GeoTIFF's field lies on the ground (see the module docstring)."""
    matrix: np.ndarray   # 4 x 4, float64: object space -> ground coordinates
    flip_normals: bool   # the matrix mirrors, so a field must flip its normals to face up
    units: str           # of the ground coordinates (metres for a geographic CRS)
    centre: tuple        # CRS coordinates (x, y) of the ground's origin (the raster's
                         # centre, unless an origin was given)
    size: tuple          # ground (east-west, north-south) between the outer sample centres
    crs: str             # the CRS as the file names it (EPSG code or citation)
    height_units: str = None  # of the heights (its first band's), as GDAL names the band's
                              # unit type ('metre', 'US survey foot', 'ft', ...), or None

    @property
    def true_relief_scale(self):
        """The ``scale`` that draws the relief true to the ground (times any exaggeration):
        metres per height unit over metres per ground unit, 1 where they agree; None where
        either unit is not known (:func:`mi_heightfield.crs_units.metres_per_unit`)."""
        heights, ground = (crs_units.metres_per_unit(units)
                           for units in (self.height_units, self.units))
        return None if heights is None or ground is None else heights / ground

    @property
    def to_world(self):
        """:attr:`matrix` as a ``mi.ScalarTransform4f``."""
        import mitsuba as mi
        return mi.ScalarTransform4f(self.matrix.astype(np.float32))


def _values(metadata, tag, count, path):
    """The first ``count`` numbers of the model tag ``tag`` (tifffile gives one number as a
    float, several as a list)."""
    values = np.ravel(np.asarray(metadata[tag], np.float64))
    if values.size < count:
        raise GeoReferenceError(
            f"{path}: its {tag} tag holds {values.size} number(s), where georeferencing "
            f"needs {count}; fix the georeferencing (e.g. gdal_edit.py -a_ullr <west> "
            f"<north> <east> <south> {path}), or place it with to_world instead of "
            f"georeference")
    return values[:count]


def _model_grid(metadata, path):
    """``(x0, y0, dx, dy, shear, tags)`` of the file's model tags: the CRS coordinates of
    raster point (0, 0), the steps per column and per row, the shear terms and the tags'
    names, from the ModelTransformation or ModelPixelScale/Tiepoint tags."""
    if 'ModelTransformation' in metadata:
        m = _values(metadata, 'ModelTransformation', 16, path).reshape(4, 4)
        return m[0, 3], m[1, 3], m[0, 0], m[1, 1], (m[0, 1], m[1, 0]), 'ModelTransformation'
    if 'ModelPixelScale' not in metadata:
        points = np.size(metadata['ModelTiepoint']) // 6
        raise _unplaceable(
            f"{path} is georeferenced by {points} control points (ModelTiepoint tags without "
            f"ModelPixelScale), which georeference does not support: warp it to a north-up "
            f"grid first, e.g. gdalwarp -t_srs <its CRS> in.tif out.tif")
    if 'ModelTiepoint' not in metadata:
        raise _unplaceable(f"{path}: its ModelPixelScale tag has no ModelTiepoint to tie "
                           f"the grid to its CRS; fix the georeferencing (e.g. "
                           f"gdal_edit.py -a_ullr <west> <north> <east> <south> {path})")
    sx, sy = _values(metadata, 'ModelPixelScale', 2, path)
    i, j, _, x, y = _values(metadata, 'ModelTiepoint', 5, path)
    # ModelPixelScale's y is positive when north-up; the first tie point ties the grid.
    with np.errstate(invalid='ignore'):  # an infinite scale times 0: refused by the caller
        return x - i * sx, y + j * sy, sx, -sy, (0.0, 0.0), 'ModelPixelScale and ModelTiepoint'


def _world_file(path):
    """``(name, six numbers)`` of the world file beside the TIFF ``path`` that GDAL reads,
    or None: ``dem.tfw``, else ``dem.tifw``, else ``dem.wld`` (for ``dem.tif``; each also
    in the other case). One that does not hold six numbers is refused, naming it."""
    path = Path(path)
    suffix = path.suffix[1:]
    for extension in (suffix[0] + suffix[-1] + 'w', suffix + 'w', 'wld'):
        for case in (extension, extension.swapcase()):
            world = path.with_suffix('.' + case)
            if world.is_file():
                try:
                    numbers = tuple(float(line) for line in world.read_text().split())
                    if len(numbers) != 6:
                        raise ValueError(f"{len(numbers)} numbers, where a world file holds "
                                         f"six")
                except (OSError, UnicodeDecodeError, ValueError) as error:
                    raise HeightMapError(unreadable(world, error)) from error
                return world.name, numbers
    return None


def _grid(metadata, side_car, path):
    """``(x0, y0, dx, dy, offset, source)``: the CRS coordinates of raster point (0, 0), the
    steps per column and per row (finite and non-zero), the raster coordinates of sample
    (0, 0) and the georeferencing's source in words, from the first source GDAL (3.6) reads
    a GeoTIFF's from: the side-car's GeoTransform (GDAL's geotransform, from the first
    pixel's corner: its sample lies at 0.5), the file's model tags (PixelIsArea's tie point
    is a corner too, PixelIsPoint's the sample: 0), the world file (x and y of the first
    pixel's centre, the sample: 0)."""
    if side_car.geotransform is not None:
        x0, dx, rx, y0, ry, dy = side_car.geotransform
        source, offset = f"side-car {side_car.name}'s GeoTransform", 0.5
    elif any(tag in metadata for tag in MODEL_TAGS):
        x0, y0, dx, dy, (rx, ry), source = _model_grid(metadata, path)
        offset = _raster_offset(metadata, path)
    else:
        world = _world_file(path)
        if world is None:
            name = Path(path).name
            raise GeoReferenceError(
                f"{path} has no georeferencing (no ModelPixelScale and ModelTiepoint or "
                f"ModelTransformation tags, no GeoTransform in a side-car {name}.aux.xml, no "
                f"world file such as {Path(name).stem}.tfw); place it with to_world instead "
                f"of georeference")
        (name, (dx, ry, rx, dy, x0, y0)), offset = world, 0.0
        source = f"world file {name}"
    x0, y0, dx, dy = map(float, (x0, y0, dx, dy))
    if not np.isfinite([x0, y0, dx, dy, rx, ry]).all():
        raise _bad_grid(path, source, "finite", x0, y0, dx, dy)
    if rx or ry:
        raise GeoReferenceError(
            f"{path}: the raster is rotated or sheared in its CRS (by its {source}); "
            f"georeference supports grids aligned with the CRS's axes: warp it first, e.g. "
            f"gdalwarp -t_srs <its CRS> in.tif out.tif")
    if not (dx and dy):
        raise _bad_grid(path, source, "non-zero", x0, y0, dx, dy)
    return x0, y0, dx, dy, offset, source


def _bad_grid(path, tag, needed, x0, y0, dx, dy):
    """The error for a geotransform whose steps or origin are not ``needed``."""
    return _unplaceable(
        f"{path}: by its {tag}, a pixel is {dx!r} x {dy!r} and the origin "
        f"({x0!r}, {y0!r}); a grid needs {needed} ones: fix the georeferencing (e.g. "
        f"gdal_edit.py -a_ullr <west> <north> <east> <south> {path})")


@contextmanager
def _opened(path):
    """The file ``path`` open with tifffile. A file that is missing, a directory, not a TIFF
    or corrupt raises the :class:`HeightMapError` that loading it as a height map raises."""
    problem = file_problem(path)
    if problem:
        raise HeightMapError(problem)
    tifffile = _tifffile()
    try:
        with tifffile.TiffFile(str(path)) as tif:
            yield tif
    except HeightMapError:
        raise
    except Exception as error:  # tifffile's TiffFileError, or struct.error, IndexError, ...
        raise HeightMapError(unreadable(path, error)) from error


def _crs_name(metadata, code_key, citation_key):
    """The CRS as the GeoKeys name it: ``EPSG:code``, or, for a CRS the file defines itself
    (no code, or GeoTIFF's user-defined one), its citation."""
    code = metadata.get(code_key)
    if code is not None and int(code) != USER_DEFINED:
        return f"EPSG:{int(code)}"
    citation = metadata.get(citation_key) or metadata.get('GTCitationGeoKey')
    return f"a user-defined CRS ({citation})" if citation else "a user-defined CRS"


def _linear_units(metadata):
    """The projected CRS's unit of length, in words: EPSG's name of the unit, a user-defined
    one by its length in metres, or without the key the unit of the CRS's EPSG code
    (:mod:`mi_heightfield.crs_units`, as GDAL reads GeoTIFF 1.1 files)."""
    code = metadata.get('ProjLinearUnitsGeoKey')
    if code is None:
        crs = metadata.get('ProjectedCSTypeGeoKey')
        code = crs_units.projected_unit(crs) if crs is not None else None
        return crs_units.length_unit_name(code) if code is not None else "the CRS's units"
    if int(code) == USER_DEFINED:
        size = metadata.get('ProjLinearUnitSizeGeoKey')
        return f"a user-defined unit of {float(size):g} m" if size else "a user-defined unit"
    return _length_unit_name(code)


def _model_type(metadata, path):
    """GeoTIFF's model type: its ``GTModelTypeGeoKey``, or without one the type its CRS keys
    imply (geographic for keys of a geographic CRS and none of a projected one, as GDAL
    reads such files). A geocentric or unknown type is refused."""
    code = metadata.get('GTModelTypeGeoKey')
    if code is None:
        geographic = any(key.startswith('Geog') for key in metadata) and not any(
            key.startswith(('Proj', 'PCS')) for key in metadata)
        return MODEL_GEOGRAPHIC if geographic else MODEL_PROJECTED
    if int(code) == MODEL_GEOCENTRIC:
        raise GeoReferenceError(
            f"{path}: its CRS is geocentric (GTModelTypeGeoKey 3: x, y and z from the Earth's "
            f"centre), not a map a height grid can lie on; reproject it to a projected CRS, "
            f"e.g. gdalwarp -t_srs EPSG:<its UTM zone> in.tif out.tif")
    if int(code) not in (MODEL_PROJECTED, MODEL_GEOGRAPHIC):
        raise _unplaceable(
            f"{path}: unknown GTModelTypeGeoKey {int(code)} (GeoTIFF defines 1 projected, "
            f"2 geographic, 3 geocentric); set its CRS (e.g. gdal_edit.py -a_srs EPSG:<code> "
            f"{path})")
    return int(code)


def _raster_offset(metadata, path):
    """Raster coordinates of sample (0, 0): 0.5 (the centre of its pixel) for PixelIsArea,
    GeoTIFF's default, 0 for PixelIsPoint; any other ``GTRasterTypeGeoKey`` is refused."""
    code = int(metadata.get('GTRasterTypeGeoKey', PIXEL_IS_AREA))
    if code not in (PIXEL_IS_AREA, PIXEL_IS_POINT):
        raise _unplaceable(
            f"{path}: unknown GTRasterTypeGeoKey {code} (GeoTIFF defines 1 PixelIsArea, "
            f"2 PixelIsPoint); fix it (e.g. gdal_edit.py -mo AREA_OR_POINT=Area {path})")
    return 0.0 if code == PIXEL_IS_POINT else 0.5


def _angular_unit(metadata, path):
    """``(name, degrees per unit)`` of a geographic CRS's coordinates, by its
    ``GeogAngularUnitsGeoKey``, without it by its EPSG code's (degrees, but grads for the
    Paris meridian's CRSs such as EPSG:4807, as GDAL reads GeoTIFF 1.1 files); a unit that
    is no multiple of the degree is refused, not read as degrees."""
    code = metadata.get('GeogAngularUnitsGeoKey')
    if code is None:
        crs = metadata.get('GeographicTypeGeoKey')
        code = (crs_units.geographic_unit(crs) if crs is not None else None) or 9102
    if int(code) in ANGULAR_UNITS:
        return ANGULAR_UNITS[int(code)]
    size = metadata.get('GeogAngularUnitSizeGeoKey')  # radians per user-defined unit
    if int(code) == USER_DEFINED and size is not None and np.isfinite(size) and size > 0:
        return f"units of {float(size):g} rad", float(size) * 180 / np.pi
    unit = "a user-defined one without a valid size" if int(code) == USER_DEFINED \
        else f"EPSG unit {int(code)}"
    raise _unplaceable(
        f"{path}: its angular unit (GeogAngularUnitsGeoKey) is {unit}, which georeference "
        f"does not convert (it takes {', '.join(sorted({n for n, _ in ANGULAR_UNITS.values()}))}"
        f"); reproject it, e.g. gdalwarp -t_srs EPSG:4326 in.tif out.tif")


@dataclass(frozen=True)
class Crs:
    """What :func:`georeference` needs of a CRS: its name (:attr:`GeoReference.crs`), the
    unit of a projected one's coordinates in words, or a geographic one's angular unit
    (its name, degrees per unit)."""
    name: str
    units: str = None
    angular: tuple = None


def _geokey_crs(metadata, path):
    """The :class:`Crs` the GeoKeys ``metadata`` name."""
    if _model_type(metadata, path) == MODEL_GEOGRAPHIC:
        return Crs(_crs_name(metadata, 'GeographicTypeGeoKey', 'GeogCitationGeoKey'),
                   angular=_angular_unit(metadata, path))
    return Crs(_crs_name(metadata, 'ProjectedCSTypeGeoKey', 'PCSCitationGeoKey'),
               units=_linear_units(metadata))


def _wkt_tree(text):
    """WKT (1 or 2) as nested lists ``[KEYWORD, value or node, ...]``: strings unquoted,
    numbers as text."""
    tokens = re.findall(r'"(?:[^"]|"")*"|[\[\](),]|[^\[\](),"\s]+', text)

    def node(i):  # tokens[i]: a keyword; returns the node and the index after it
        parsed, i = [tokens[i].upper()], i + 1
        if i < len(tokens) and tokens[i] in '[(':
            i += 1
            while tokens[i] not in '])':
                if tokens[i] == ',':
                    i += 1
                elif tokens[i].startswith('"'):
                    parsed, i = parsed + [tokens[i][1:-1].replace('""', '"')], i + 1
                elif tokens[i + 1] in '[(':
                    child, i = node(i)
                    parsed.append(child)
                else:
                    parsed, i = parsed + [tokens[i]], i + 1
            i += 1
        return parsed, i
    return node(0)[0]


def _children(node, keywords):
    """The nodes among ``node``'s values whose keyword is one of ``keywords``."""
    return [child for child in node[1:] if isinstance(child, list) and child[0] in keywords]


def _wkt_crs(side_car, path):
    """The :class:`Crs` of the WKT of ``side_car``'s SRS (a compound CRS's horizontal
    one, a bound CRS's source, a WKT 2 geodetic CRS of ellipsoidal axes as geographic):
    its authority's code, else its name; a projected or local CRS's unit, a geographic
    one's angular unit (degrees without one). A CRS of another kind (geocentric, a vertical
    one alone, a local one of other than Cartesian axes) is refused, and so is WKT that
    cannot be read."""
    try:
        root = _wkt_tree(side_car.srs)
        sources = _children(root, ('SOURCECRS',)) if root[0] in WKT_BOUND else []
        if sources and isinstance(sources[0][1], list):
            root = sources[0][1]
        if root[0] in WKT_COMPOUND:
            root = (_children(root, WKT_PROJECTED + WKT_GEOGRAPHIC + WKT_GEODETIC)
                    or [root])[0]
        systems = [str(cs[1]).lower() for cs in _children(root, ('CS',))]
        geographic = root[0] in WKT_GEOGRAPHIC or (root[0] in WKT_GEODETIC
                                                   and 'ellipsoidal' in systems)
        planar = root[0] in WKT_PROJECTED or (root[0] in WKT_LOCAL and all(
            system == 'cartesian' for system in systems))
        name = root[1] if len(root) > 1 and isinstance(root[1], str) else ''
        ids = [found for found in _children(root, ('AUTHORITY', 'ID')) if len(found) > 2]
        units = _children(root, ('UNIT', 'LENGTHUNIT', 'ANGLEUNIT')) or [
            unit for axis in _children(root, ('AXIS',))
            for unit in _children(axis, ('UNIT', 'LENGTHUNIT', 'ANGLEUNIT'))]
        unit = (units[0][1], float(units[0][2])) if units else None
    except (IndexError, TypeError, ValueError) as error:
        raise HeightMapError(unreadable(Path(f'{path}.aux.xml'),
                                        f"its SRS is no WKT ({error!r})")) from None
    crs = f"{ids[0][1]}:{ids[0][2]}" if ids else f"a user-defined CRS ({name})"
    if planar:
        return Crs(crs, units=unit[0] if unit else "the CRS's units")
    if geographic:
        degrees = 1.0 if unit is None else unit[1] * 180 / np.pi
        return Crs(crs, angular=('degrees', 1.0) if np.isclose(degrees, 1, rtol=1e-12, atol=0)
                   else (f"units of {unit[1]:g} rad", degrees))
    raise _unplaceable(
        f"{path}: its side-car {side_car.name} gives it a CRS of kind {root[0]} ({name}), "
        f"neither projected nor geographic, which georeference does not place; reproject "
        f"it, e.g. gdalwarp -t_srs EPSG:<its UTM zone> in.tif out.tif")


def _crs(metadata, side_car, source, path):
    """The :class:`Crs` of the GeoTIFF ``path``, from the first source GDAL (3.6) reads it
    from: its side-car's SRS, else its GeoKeys. Without either its coordinates may be
    degrees or metres (a world file names no CRS), so the file is refused: ``source``
    names its georeferencing."""
    if side_car.srs is not None:
        return _wkt_crs(side_car, path)
    if any(key == 'GTModelTypeGeoKey' or key.startswith(('Geog', 'Proj', 'PCS'))
           for key in metadata):
        return _geokey_crs(metadata, path)
    raise _unplaceable(
        f"{path}: its georeferencing ({source}) names no CRS, and neither GeoKeys nor a "
        f"side-car {Path(path).name}.aux.xml do, so whether its coordinates are metres or "
        f"degrees is not known; give it its CRS: gdal_edit.py -a_srs EPSG:<code> {path}")


def _checked_latitudes(north, south, crs, path, measured_at=None):
    """Refuse a geographic raster whose outer sample rows lie at ``north`` and ``south``
    (degrees) beyond the poles, and warn through Mitsuba's log when its rows lie more than
    half of :data:`FLAT_LATITUDES` from the latitude its degrees are measured at
    (``measured_at``: its centre's, unless a ground origin's): its east-west size is off
    there."""
    if max(abs(north), abs(south)) > 90:
        raise _unplaceable(
            f"{path}: its rows lie at latitudes {south:g} to {north:g} degrees in {crs}, "
            f"beyond the poles: its georeferencing is wrong (e.g. a projected CRS's "
            f"coordinates labelled geographic); fix it with gdal_edit.py -a_srs or -a_ullr")
    at = (north + south) / 2 if measured_at is None else measured_at
    reach = max(abs(north - at), abs(south - at))
    if 2 * reach > FLAT_LATITUDES:
        import mitsuba as mi
        where = (f"spanning {abs(north - south):.3g} degrees of latitude flat with the "
                 f"lengths of a degree at its centre" if measured_at is None else
                 f"whose rows lie up to {reach:.3g} degrees of latitude from its ground "
                 f"origin's ({at:g}) flat with the lengths of a degree there")
        off = max(abs(degree_lengths(edge)[0] / degree_lengths(at)[0] - 1)
                  for edge in (north, south))
        mi.Log(mi.LogLevel.Warn,
               f"{path}: georeference lays a raster {where}; its east-west size is {off:.0%} "
               f"off at its edges: for true sizes, reproject it, e.g. gdalwarp -t_srs "
               f"EPSG:<its UTM zone> in.tif out.tif")


def georeference(path, origin=None):
    """The :class:`GeoReference` of the GeoTIFF ``path`` (see the module docstring), from
    its georeferencing and CRS as GDAL reads them: its side-car ``.aux.xml`` first (its
    GeoTransform and SRS), then its own tags (model tags and GeoKeys), then its world file
    (``.tfw``, ``.tifw`` or ``.wld``, which names no CRS); or of the SRTM tile ``path``
    (:mod:`mi_heightfield.srtm`: its name places it).

    ``origin``, CRS coordinates ``(x, y)`` (in the CRS's own units: degrees, or its angular
    unit, for a geographic one), puts the ground's origin there instead of at the raster's
    centre: tiles of one CRS given the same origin lie side by side as they do on the
    ground. A geographic CRS's degrees then become metres with the lengths of a degree at
    the origin's latitude, the same for every tile.

    Raises :class:`GeoReferenceError` if the file cannot be placed on its ground, and
    :class:`HeightMapError` if it cannot be read as a height map.
    """
    return placed_grid(raster_grid(path), origin, path)


@dataclass(frozen=True)
class RasterGrid:
    """Where a raster's samples lie in its CRS: sample ``(row, col)`` at ``(x0 + dx (offset
    + col), y0 + dy (offset + row))``."""
    rows: int
    cols: int
    x0: float
    y0: float
    dx: float
    dy: float
    offset: float
    crs: Crs
    height_units: str = None  # of its (first band's) heights, as GDAL names them, or None

    @property
    def first_sample(self):
        """CRS coordinates ``(x, y)`` of sample (0, 0)."""
        return self.x0 + self.dx * self.offset, self.y0 + self.dy * self.offset


def raster_grid(path):
    """The :class:`RasterGrid` of the GeoTIFF ``path``, from its georeferencing and CRS as
    GDAL reads them (see :func:`georeference`), or of the SRTM tile ``path`` (``.hgt``,
    ``.hgt.zip``, ``.hgt.gz``: :func:`mi_heightfield.srtm.tile_grid`)."""
    from . import srtm  # which reads this module's grids
    if srtm.is_tile(path):
        return srtm.tile_grid(path)
    side_car = _side_car(path)
    with _opened(path) as tif:
        page = _image_page(tif, path)
        rows, cols = checked_grid_shape((page.imagelength, page.imagewidth), str(path))
        metadata = page.geotiff_tags or {}
        units = _stored_bands(page, side_car.bands, path)['1'].units
    x0, y0, dx, dy, offset, source = _grid(metadata, side_car, path)
    return RasterGrid(rows, cols, x0, y0, dx, dy, offset,
                      _crs(metadata, side_car, source, path), units)


def nearest_turn(longitude, reference, degrees=1.0):
    """``longitude`` (in units of ``degrees`` degrees) moved by whole turns to lie within
    half a turn of ``reference``."""
    turn = 360.0 / degrees
    return longitude - turn * np.round((longitude - reference) / turn)


def placed_grid(grid, origin, path):
    """The :class:`GeoReference` of samples on ``grid`` (a :class:`RasterGrid`), the ground's
    origin at CRS coordinates ``origin`` (None: the grid's centre); ``path`` names the
    raster in messages."""
    rows, cols, x0, y0, dx, dy, offset, crs = (grid.rows, grid.cols, grid.x0, grid.y0,
                                               grid.dx, grid.dy, grid.offset, grid.crs)
    centre = (x0 + dx * (offset + (cols - 1) / 2), y0 + dy * (offset + (rows - 1) / 2))
    at = centre if origin is None else tuple(map(float, origin))
    shift = np.subtract(centre, at)
    if crs.angular is not None:
        name, degrees = crs.angular
        # East of the origin the short way round: a tile across the antimeridian from it
        # (179 E beside 180 W) lies beside it, not a whole turn away.
        shift[0] = nearest_turn(shift[0], 0.0, degrees)
        first, last = (degrees * (y0 + dy * (offset + row)) for row in (0, rows - 1))
        _checked_latitudes(first, last, crs.name, path,
                           None if origin is None else degrees * at[1])
        east, north = degree_lengths(degrees * at[1])
        dx, dy, units = dx * degrees * east, dy * degrees * north, 'metre'
        shift = shift * degrees * np.array([east, north])
        name = f"{crs.name} ({name}, here in metres)"
    else:
        units, name = crs.units, crs.name
    half_x, half_y = dx * (cols - 1) / 2, dy * (rows - 1) / 2
    matrix = np.diag([half_x, half_y, 1.0, 1.0])
    matrix[:2, 3] = shift
    return GeoReference(matrix=matrix, flip_normals=bool(half_x * half_y < 0), units=units,
                        centre=tuple(map(float, at)),
                        size=(2 * abs(float(half_x)), 2 * abs(float(half_y))), crs=name,
                        height_units=grid.height_units)
