"""The package as pip installs it: the dependency pins its code needs, and the files a wheel
ships being all it reads, run from another folder."""

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPOSITORY = Path(__file__).resolve().parents[1]
SCENES = REPOSITORY / 'scenes'


def lower_bound(package):
    """The version tuple that pyproject.toml's dependencies give as ``package>=X.Y``."""
    found = re.search(rf'"{package}>=([0-9.]+)"', (REPOSITORY / 'pyproject.toml').read_text())
    assert found, f"pyproject.toml gives {package} no lower bound"
    return tuple(int(part) for part in found.group(1).split('.'))


def test_openexr_is_pinned_to_a_release_that_reads_headers_alone():
    """heightmap.py reads an EXR's declared size with ``OpenEXR.File(path, header_only=True)``
    before decoding it, and reads its samples with ``OpenEXR.File``: both hold from OpenEXR
    3.4. The pin had admitted 3.2, which has no ``OpenEXR.File`` (every EXR height map was
    'corrupt'), and 3.3, whose header-only read raises "file has 0 parts", so that a small
    EXR declaring gigabytes of samples was decoded instead of refused by its header."""
    assert lower_bound('OpenEXR') >= (3, 4)


def installed_copy(folder):
    """The package as a wheel of it holds it, in ``folder/lib``: setuptools' ``build_py``
    with the project's configuration (its packages and package data), which is what its
    wheel is made of; network-free, as building the wheel itself is not."""
    subprocess.run([sys.executable, '-c', 'import setuptools; setuptools.setup()', '-q',
                    'egg_info', '--egg-base', str(folder), 'build_py', '--build-lib',
                    str(folder / 'lib')], cwd=REPOSITORY, check=True, capture_output=True)
    return folder / 'lib'


@pytest.mark.slow
def test_an_installed_copy_runs_from_another_folder(tmp_path):
    """From a folder other than the repository's, with only what a wheel ships on the path:
    ``trace`` reads the sample DEM of the package's data (and the EPSG units' table is there), ``render`` an example scene whose
    files are named relative to it, a plain ``mi.load_file`` after ``import mi_heightfield``
    finds the plugins, and the benchmarks, which need the repository, are refused."""
    lib = installed_copy(tmp_path)
    elsewhere = tmp_path / 'elsewhere'
    elsewhere.mkdir()

    def run(*arguments):
        return subprocess.run([sys.executable, *arguments], cwd=elsewhere, text=True,
                              capture_output=True, env={**os.environ, 'PYTHONPATH': str(lib)})

    loaded = run('-c', "import mi_heightfield, mitsuba as mi; print(mi_heightfield.__file__); "
                       f"scene = mi.load_file({str(SCENES / 'textured.xml')!r}, resx=16, "
                       "resy=12, spp=1); print(mi.render(scene).shape); "
                       "from mi_heightfield import crs_units; print(crs_units.projected_unit(2264))")
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.split() == [str(lib / 'mi_heightfield' / '__init__.py'), '(12,', '16,',
                                     '3)', '9003']  # the EPSG units' table is package data
    traced = run('-m', 'mi_heightfield', 'trace', '--width', '16', '-o', 'dem.png')
    assert traced.returncode == 0 and (elsewhere / 'dem.png').is_file(), traced.stderr
    rendered = run('-m', 'mi_heightfield', 'render', str(SCENES / 'terrain.xml'), '-o',
                   'terrain.exr', '--spp', '1', '-D', 'resx=16', '-D', 'resy=12')
    assert rendered.returncode == 0 and (elsewhere / 'terrain.exr').is_file(), rendered.stderr
    refused = run('-m', 'mi_heightfield.bench', 'scenes', '--quick')
    assert refused.returncode == 1 and 'run them from a clone' in refused.stderr
    assert not (lib / 'figures').exists()  # the copy's site-packages/figures
    entry_points = (tmp_path / 'mi_heightfield.egg-info' / 'entry_points.txt').read_text()
    assert 'mi-heightfield = mi_heightfield.cli:main' in entry_points
