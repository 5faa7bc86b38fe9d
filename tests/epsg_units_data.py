"""``mi_heightfield/data/epsg_units.json``: the units of EPSG's CRS codes, from PROJ's database.

A GeoTIFF may name its CRS by an EPSG code alone, without the unit keys (GeoTIFF 1.1 leaves
them to the code: GDAL writes ``-co GEOTIFF_VERSION=1.1`` files so, and USGS 3DEP's DEMs
come so). GDAL then takes the units from PROJ's database; the package carries the part of it
that it needs (:mod:`mi_heightfield.crs_units`), made by this script from the ``proj.db``
that Debian's ``proj-data`` installs (a dependency of ``gdal-bin``)::

    python3 tests/epsg_units_data.py [path/to/proj.db]

The table holds EPSG's units of length (code: name and metres per unit), every projected
and vertical CRS's unit of length as runs of consecutive codes that share it, and the
geographic CRSs
whose angular unit is not the degree (EPSG's grads of the Paris meridian's CRSs; its
"degree minute second hemisphere" codes hold degrees in a GeoTIFF, as GDAL reads them).
"""

import json
import sqlite3
import sys
from pathlib import Path

PROJ_DB = Path('/usr/share/proj/proj.db')
TABLE_FILE = Path(__file__).resolve().parents[1] / 'mi_heightfield' / 'data' / 'epsg_units.json'
#: EPSG's degree codes (as a GeoTIFF holds its values): geographic CRSs in them are left out.
DEGREE_UNITS = (9102, 9108, 9122)

_AXIS_UNIT = """
    SELECT crs.code, axis.uom_code FROM {table} AS crs JOIN axis
      ON axis.coordinate_system_auth_name = crs.coordinate_system_auth_name
     AND axis.coordinate_system_code = crs.coordinate_system_code
     AND axis.coordinate_system_order = 1
    WHERE crs.auth_name = 'EPSG' AND axis.uom_auth_name = 'EPSG' {where}
    ORDER BY CAST(crs.code AS INTEGER)"""


def _runs(codes_units):
    """``{unit code: [[first, last], ...]}``: runs of consecutive CRS codes of one unit."""
    runs, last = {}, None
    for code, unit in codes_units:
        code, unit = int(code), str(unit)
        if last is not None and last == (code - 1, unit):
            runs[unit][-1][1] = code
        else:
            runs.setdefault(unit, []).append([code, code])
        last = (code, unit)
    return dict(sorted(runs.items()))


def table_from_proj_db(path=PROJ_DB):
    """The table (a dict, as the JSON file holds it) from PROJ's database at ``path``."""
    db = sqlite3.connect(f'file:{path}?mode=ro', uri=True)
    try:
        (epsg,), (proj,) = (db.execute("SELECT value FROM metadata WHERE key = ?", (key,))
                            .fetchone() for key in ('EPSG.VERSION', 'PROJ.VERSION'))
        lengths = {str(code): [name, factor] for code, name, factor in db.execute(
            "SELECT code, name, conv_factor FROM unit_of_measure WHERE auth_name = 'EPSG' "
            "AND type = 'length' AND deprecated = 0 AND name NOT LIKE '% per %' "
            "ORDER BY CAST(code AS INTEGER)")}
        projected = _runs(db.execute(_AXIS_UNIT.format(table='projected_crs', where='')))
        vertical = _runs(db.execute(_AXIS_UNIT.format(table='vertical_crs', where='')))
        geographic = _runs(db.execute(_AXIS_UNIT.format(
            table='geodetic_crs', where="AND crs.type = 'geographic 2D' AND axis.uom_code "
                                        f"NOT IN {DEGREE_UNITS}")))
    finally:
        db.close()
    return {'source': f"PROJ {proj}'s proj.db, EPSG {epsg}", 'length_units': lengths,
            'projected': projected, 'vertical': vertical, 'geographic': geographic}


def main():
    table = table_from_proj_db(Path(sys.argv[1]) if len(sys.argv) > 1 else PROJ_DB)
    TABLE_FILE.write_text(json.dumps(table, separators=(',', ':')) + '\n')
    print(f"{TABLE_FILE}: {table['source']}, "
          f"{sum(b - a + 1 for runs in table['projected'].values() for a, b in runs)} "
          f"projected CRSs in {sum(map(len, table['projected'].values()))} runs")


if __name__ == '__main__':
    main()
