"""mi-heightfield validate: a correct scene passes, a wrong field fails, bad input is named."""

from pathlib import Path

import pytest

from mi_heightfield import cli
from mi_heightfield.validate import validate
from mi_heightfield.variants import NoHeightFieldError

ROOM = Path(__file__).resolve().parents[1] / 'scenes' / 'room.xml'
# Tiny and quick: 48 x 36 pixels, 8 passes of 4 spp per side.
SMALL = ['--width', '48', '--passes', '8', '--spp', '4']


def test_the_example_room_passes(tmp_path):
    report = validate(ROOM, width=48, passes=8, spp=4)
    assert report.passed, report.verdict()
    assert report.size == (48, 36)
    triangles, bilinear = report.comparisons
    assert triangles.setup.subdivision == 1 and bilinear.setup.subdivision == 8
    for comparison in report.comparisons:
        assert comparison.surface.pixels > 300  # the floor fills a good part of the frame
        assert comparison.surface.hit_agreement == 1.0
        assert comparison.mesh.geometry_bytes > comparison.field.geometry_bytes > 0
    assert triangles.surface.depth_p99 < 1e-6
    assert 1e-7 < bilinear.surface.depth_median < 1e-5  # the k = 8 mesh's own error
    markdown = report.markdown()
    assert markdown.count('| PASS |') == 1 and markdown.rstrip().endswith('**PASS: every '
                                                                           'comparison is within its limits**')


def test_heights_off_by_three_percent_fail(tmp_path, capsys):
    report_file = tmp_path / 'report.md'
    status = cli.main(['validate', str(ROOM), *SMALL, '--perturb', '0.03',
                       '--report', str(report_file)])
    printed = capsys.readouterr().out
    assert status == 1
    (verdict,) = [line for line in printed.splitlines() if line.startswith('**')]
    assert verdict.startswith('**FAIL: triangles vs mesh k = 1: ') and 'depth p99' in verdict
    assert 'bilinear vs mesh k = 8: ' in verdict
    assert 'heights scaled by 1.03' in report_file.read_text()


def test_missing_scene_file(tmp_path, capsys):
    assert cli.main(['validate', str(tmp_path / 'missing.xml')]) == 1
    assert f"scene file {tmp_path / 'missing.xml'} does not exist" in capsys.readouterr().err


def test_scene_without_height_fields(tmp_path, capsys):
    scene = tmp_path / 'spheres.xml'
    scene.write_text('<scene version="3.0.0"><shape type="sphere"/></scene>')
    with pytest.raises(NoHeightFieldError, match='has no heightfield shape'):
        validate(scene)
    assert cli.main(['validate', str(scene)]) == 1
    assert f"{scene} has no heightfield shape" in capsys.readouterr().err
