"""The units of EPSG's CRS codes, for GeoTIFFs that name their CRS by its code alone.

GeoTIFF 1.1 leaves a CRS's units to its EPSG code: a file with ``ProjectedCSTypeGeoKey`` or
``GeographicTypeGeoKey`` may carry no ``ProjLinearUnitsGeoKey`` or
``GeogAngularUnitsGeoKey`` (GDAL writes ``-co GEOTIFF_VERSION=1.1`` files so, and USGS
3DEP's UTM + NAVD88 DEMs come so), and GDAL then reads the units from PROJ's database. The
package carries the part of that database it needs, ``data/epsg_units.json`` (made by
``tests/epsg_units_data.py`` from PROJ's ``proj.db``, which names its EPSG version): EPSG's
units of length, every projected and vertical CRS's unit of length (a GeoTIFF's
``VerticalCSTypeGeoKey`` gives its heights' unit so), and the geographic CRSs whose angular
unit is not the degree (the grads of the Paris meridian's CRSs, such as EPSG:4807).
"""

import bisect
import functools
import json
from pathlib import Path

UNITS_FILE = Path(__file__).resolve().parent / 'data' / 'epsg_units.json'


@functools.cache
def _table():
    """``(lengths, projected, vertical, geographic)``: ``{unit code: (name, metres)}``, and
    each kind of CRS's runs of codes as sorted ``(firsts, lasts, units)``."""
    table = json.loads(UNITS_FILE.read_text())

    def runs(by_unit):
        flat = sorted((first, last, int(unit)) for unit, spans in by_unit.items()
                      for first, last in spans)
        return tuple(map(list, zip(*flat))) if flat else ([], [], [])

    return ({int(code): (name, factor) for code, (name, factor)
             in table['length_units'].items()},
            runs(table['projected']), runs(table['vertical']), runs(table['geographic']))


def _unit_of(code, runs):
    firsts, lasts, units = runs
    i = bisect.bisect_right(firsts, code) - 1
    return units[i] if i >= 0 and code <= lasts[i] else None


def length_unit_name(unit_code):
    """EPSG's name of the unit of length ``unit_code`` (9001 ``metre``, 9003 ``US survey
    foot``, ...), or None for a code that is no such unit."""
    return _table()[0].get(int(unit_code), (None,))[0]


#: Units of length as GDAL's tools let a band's unit type be written (``gdal_edit.py
#: -units``), besides EPSG's names: metres per unit.
UNIT_ALIASES = {'m': 1.0, 'meter': 1.0, 'meters': 1.0, 'metres': 1.0, 'km': 1000.0,
                'ft': 0.3048, 'feet': 0.3048, 'us-ft': 1200 / 3937, 'ftus': 1200 / 3937,
                'us survey feet': 1200 / 3937}


def metres_per_unit(name):
    """Metres in the unit of length ``name`` (EPSG's name, as GDAL reports a band's unit,
    or one of :data:`UNIT_ALIASES`, in any case), or None for a name of no known unit."""
    if name is None:
        return None
    wanted = name.strip().lower()
    for known, factor in _table()[0].values():
        if known.lower() == wanted:
            return factor
    return UNIT_ALIASES.get(wanted)


def projected_unit(crs_code):
    """The EPSG code of the unit of length of projected CRS ``crs_code``'s coordinates
    (9001 for metres), or None for a code that is no projected CRS of EPSG's."""
    return _unit_of(int(crs_code), _table()[1])


def vertical_unit(crs_code):
    """The EPSG code of the unit of vertical CRS ``crs_code``'s heights (9003 for NAVD88
    height (ftUS), EPSG:6360), or None for a code that is no vertical CRS of EPSG's."""
    return _unit_of(int(crs_code), _table()[2])


def geographic_unit(crs_code):
    """The EPSG code of geographic CRS ``crs_code``'s angular unit where it is not the
    degree (9105, grads, for EPSG:4807), else None (degrees, or a code that is not EPSG's)."""
    return _unit_of(int(crs_code), _table()[3])
