"""The package's table of EPSG units (``mi_heightfield/data/epsg_units.json``) against PROJ's
database, from which GDAL reads the units of a CRS named by its code alone."""

import json

import pytest

from mi_heightfield import crs_units

from epsg_units_data import PROJ_DB, TABLE_FILE, table_from_proj_db


def units_by_code(runs):
    """``{CRS code: unit code}`` of a table's runs of one kind of CRS."""
    return {code: unit for unit, spans in runs.items() for first, last in spans
            for code in range(first, last + 1)}


@pytest.mark.skipif(not PROJ_DB.exists(), reason=f"needs PROJ's database {PROJ_DB} "
                    "(apt-get install proj-data; gdal-bin brings it)")
def test_the_table_is_proj_databases():
    """The table made from the installed ``proj.db`` is the shipped one; from another
    version of EPSG's dataset (another Debian), every code both hold has the same unit."""
    shipped, installed = json.loads(TABLE_FILE.read_text()), table_from_proj_db(PROJ_DB)
    if shipped['source'] == installed['source']:
        assert shipped == installed
        return
    for kind in ('projected', 'vertical', 'geographic'):
        ours, theirs = (units_by_code(table[kind]) for table in (shipped, installed))
        both = ours.keys() & theirs.keys()
        assert len(both) > 0.9 * len(ours) and all(ours[c] == theirs[c] for c in both), kind
    names = shipped['length_units'].keys() & installed['length_units'].keys()
    assert all(shipped['length_units'][c] == installed['length_units'][c] for c in names)


def test_every_projected_code_has_one_unit_of_length_of_epsgs():
    table = json.loads(crs_units.UNITS_FILE.read_text())
    spans = sorted(span for runs in table['projected'].values() for span in runs)
    assert all(first <= last for first, last in spans)
    assert all(last < following for (_, last), (following, _) in zip(spans, spans[1:]))
    assert sum(last - first + 1 for first, last in spans) > 5000
    assert set(table['projected']) <= set(table['length_units'])


@pytest.mark.parametrize('code, unit', [
    (32616, 'metre'), (3857, 'metre'), (2264, 'US survey foot'), (2222, 'foot'),
    (24370, 'Indian yard'), (27700, 'metre'), (2000, 'metre'),
])
def test_a_projected_codes_unit(code, unit):
    assert crs_units.length_unit_name(crs_units.projected_unit(code)) == unit


@pytest.mark.parametrize('code', [0, 1999, 30000, 32767, 10 ** 6])
def test_a_code_that_is_no_projected_crs_has_no_unit(code):
    assert crs_units.projected_unit(code) is None


def test_geographic_crss_in_grads_and_in_degrees():
    assert crs_units.geographic_unit(4807) == 9105  # NTF (Paris)
    assert {crs_units.geographic_unit(code) for code in (4326, 4269, 4258, 4808)} == {None}
    assert crs_units.length_unit_name(9001) == 'metre' and crs_units.length_unit_name(9102) is None


def test_vertical_crss_and_the_lengths_of_units():
    assert crs_units.length_unit_name(crs_units.vertical_unit(6360)) == 'US survey foot'
    assert crs_units.vertical_unit(5703) == 9001 and crs_units.vertical_unit(4326) is None
    assert crs_units.metres_per_unit("Clarke's foot") == 0.3047972654  # EPSG's names
    assert crs_units.metres_per_unit(' FT ') == 0.3048  # GDAL's unit types, in any case
    assert crs_units.metres_per_unit('furlong') is None and crs_units.metres_per_unit(None) is None
