"""The units of EPSG's CRS codes, for GeoTIFFs that name their CRS by its code alone.

GeoTIFF 1.1 leaves a CRS's units to its EPSG code: a file with ``ProjectedCSTypeGeoKey`` or
``GeographicTypeGeoKey`` may carry no ``ProjLinearUnitsGeoKey`` or
``GeogAngularUnitsGeoKey`` (GDAL writes ``-co GEOTIFF_VERSION=1.1`` files so, and USGS
3DEP's UTM + NAVD88 DEMs come so), and GDAL then reads the units from PROJ's database. The
package carries the part of that database it needs, ``data/epsg_units.json`` (made by
``tests/epsg_units_data.py`` from PROJ's ``proj.db``, which names its EPSG version): EPSG's
units of length, every projected CRS's unit of length, and the geographic CRSs whose angular
unit is not the degree (the grads of the Paris meridian's CRSs, such as EPSG:4807).
"""

import bisect
import functools
import json
from pathlib import Path

UNITS_FILE = Path(__file__).resolve().parent / 'data' / 'epsg_units.json'


@functools.cache
def _table():
    """The table, with each kind of CRS's runs of codes as sorted ``(firsts, lasts, units)``."""
    table = json.loads(UNITS_FILE.read_text())

    def runs(by_unit):
        flat = sorted((first, last, int(unit)) for unit, spans in by_unit.items()
                      for first, last in spans)
        return tuple(map(list, zip(*flat))) if flat else ([], [], [])

    return ({int(code): name for code, name in table['length_units'].items()},
            runs(table['projected']), runs(table['geographic']))


def _unit_of(code, runs):
    firsts, lasts, units = runs
    i = bisect.bisect_right(firsts, code) - 1
    return units[i] if i >= 0 and code <= lasts[i] else None


def length_unit_name(unit_code):
    """EPSG's name of the unit of length ``unit_code`` (9001 ``metre``, 9003 ``US survey
    foot``, ...), or None for a code that is no such unit."""
    return _table()[0].get(int(unit_code))


def projected_unit(crs_code):
    """The EPSG code of the unit of length of projected CRS ``crs_code``'s coordinates
    (9001 for metres), or None for a code that is no projected CRS of EPSG's."""
    return _unit_of(int(crs_code), _table()[1])


def geographic_unit(crs_code):
    """The EPSG code of geographic CRS ``crs_code``'s angular unit where it is not the
    degree (9105, grads, for EPSG:4807), else None (degrees, or a code that is not EPSG's)."""
    return _unit_of(int(crs_code), _table()[2])
