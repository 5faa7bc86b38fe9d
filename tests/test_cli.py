"""Scene XML round trip and the command line."""

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield import cli, tensor
from mi_heightfield.loading import IntegratorError, load_file
from mi_heightfield.scene import height_fields
from mi_heightfield.terrain import fbm

from conftest import terrain_scene_xml


@pytest.fixture
def scene_file(tmp_path):
    mi.Bitmap(fbm(33, 41, seed=1)).write(str(tmp_path / 'terrain.exr'))
    path = tmp_path / 'scene.xml'
    path.write_text(terrain_scene_xml('path'))
    return path


def test_xml_round_trip_with_traverse_updates(scene_file, tmp_path):
    scene = load_file(scene_file)  # relative filename, built-in 'path' switched to hf_path
    first = np.array(mi.render(scene, spp=4))
    assert first.mean() > 0.01
    params = mi.traverse(scene)
    new_heights = fbm(33, 41, seed=2)
    params['terrain.data'] = tensor(new_heights)
    params['terrain.scale'] = mi.Float(0.8)
    params.update()
    updated = np.array(mi.render(scene, spp=4))
    assert np.abs(updated - first).mean() > 1e-3
    # A fresh load of the new heights, given the new scale: the same image.
    mi.Bitmap(new_heights).write(str(tmp_path / 'terrain.exr'))
    fresh = load_file(scene_file)
    (field,) = height_fields(fresh)
    assert float(field.scale[0]) == 0.5
    params = mi.traverse(fresh)
    params['terrain.scale'] = mi.Float(0.8)
    params.update()
    np.testing.assert_allclose(np.array(mi.render(fresh, spp=4)), updated, atol=1e-5)


def test_unsupported_integrator_in_xml_is_refused(tmp_path, scene_file):
    scene_file.write_text(terrain_scene_xml('direct'))
    with pytest.raises(IntegratorError, match="'direct' cannot see them"):
        load_file(scene_file)


def test_render_command_writes_exr_and_png(scene_file, tmp_path, capsys):
    output = tmp_path / 'out.exr'
    assert cli.main(['render', str(scene_file), '-o', str(output), '--spp', '8',
                     '--pass-spp', '4', '-D', 'spp=2']) == 0
    assert output.exists() and output.with_suffix('.png').exists()
    image = np.array(mi.Bitmap(str(output)))
    assert image.shape[:2] == (36, 48) and np.isfinite(image).all() and image.mean() > 0.01
    printed = capsys.readouterr()
    assert 'rendered 8 spp in 2 passes' in printed.out
    assert '8/8 spp [' in printed.err and 'spp/s]' in printed.err  # tqdm: time, ETA, rate


def test_render_command_reports_errors(tmp_path, capsys):
    assert cli.main(['render', str(tmp_path / 'missing.xml')]) == 1
    assert 'does not exist' in capsys.readouterr().err


def test_trace_command_on_a_file(tmp_path, capsys):
    heights = tmp_path / 'h.npy'
    np.save(heights, fbm(20, 30, seed=3))
    output = tmp_path / 'preview.png'
    assert cli.main(['trace', '--input', str(heights), '--width', '64', '-o', str(output)]) == 0
    assert output.exists()
    assert 'Mrays/s' in capsys.readouterr().out
