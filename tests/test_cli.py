"""Scene XML round trip and the command line."""

import re
import subprocess
import sys

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield import cli, frames, loading, tensor, validate
from mi_heightfield.integrators.common import HeightFieldIntegrator
from mi_heightfield.legacy_xml import underscore_case
from mi_heightfield.loading import (IntegratorError, SceneFileError, check_integrator,
                                    load_dict, load_file)
from mi_heightfield.scene import height_fields
from mi_heightfield.terrain import fbm

from conftest import interrupted_command, logged_warnings, terrain_scene_xml


@pytest.fixture
def scene_file(tmp_path):
    mi.Bitmap(fbm(33, 41, seed=1)).write(str(tmp_path / 'terrain.exr'))
    path = tmp_path / 'scene.xml'
    path.write_text(terrain_scene_xml('path'))
    return path


@pytest.mark.parametrize('command', ['render', 'frames'])
def test_a_cluster_without_dask_installed_names_the_extra(scene_file, tmp_path, monkeypatch,
                                                          capsys, command):
    """``--workers`` where the optional package ``distributed`` is not installed: the
    command had said "No module named 'dask'" alone."""
    monkeypatch.setitem(sys.modules, 'dask', None)  # import dask: ImportError
    monkeypatch.delitem(sys.modules, 'mi_heightfield.distributed', raising=False)
    heights = ['--heights', str(tmp_path / 'terrain.exr')] if command == 'frames' else []
    assert cli.main([command, str(scene_file), *heights, '--workers', '1',
                     '-o', str(tmp_path / ('f{:02d}.exr' if heights else 'out.exr'))]) == 1
    assert re.fullmatch(r"mi-heightfield: rendering on a Dask cluster \(--workers, --scheduler, "
                        r"a client\) needs the optional package distributed \(.*dask.*\); "
                        r"install it with pip install 'mi-heightfield\[distributed\]'\n",
                        capsys.readouterr().err)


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


def test_passes_the_integrators_wavefronts_do_not_divide_are_refused_before_the_first(
        scene_file, capsys):
    """--spp 28 in passes of 16 under samples_per_pass 8: the last pass, of 12 spp, cannot
    be rendered; the render had failed only when it reached it, after the first pass."""
    scene_file.write_text(scene_file.read_text().replace(
        '<integer name="max_depth" value="3"/>',
        '<integer name="max_depth" value="3"/><integer name="samples_per_pass" value="8"/>'))
    output = scene_file.with_name('out.exr')
    assert cli.main(['render', str(scene_file), '-o', str(output), '--spp', '28',
                     '--pass-spp', '16']) == 1
    err = capsys.readouterr().err
    assert "a pass of 12 spp is no multiple of the integrator's samples_per_pass (8)" in err
    assert '--pass-spp' in err and 'spp [' not in err  # no progress bar: no pass rendered
    assert not output.exists()
    assert cli.main(['render', str(scene_file), '-o', str(output), '--spp', '24',
                     '--pass-spp', '16']) == 0  # passes of 16 and 8


def test_the_package_runs_as_the_command(scene_file, tmp_path):
    """``python -m mi_heightfield`` is ``mi-heightfield`` (it had no ``__main__``: "No
    module named mi_heightfield.__main__")."""
    output = tmp_path / 'out.exr'
    result = subprocess.run([sys.executable, '-m', 'mi_heightfield', 'render', str(scene_file),
                             '-o', str(output), '--spp', '1'], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr
    assert f"wrote {output}" in result.stdout and output.exists()


def test_trace_command_on_a_file(tmp_path, capsys):
    heights = tmp_path / 'h.npy'
    np.save(heights, fbm(20, 30, seed=3))
    output = tmp_path / 'preview.png'
    assert cli.main(['trace', '--input', str(heights), '--width', '64', '-o', str(output)]) == 0
    assert output.exists()
    assert 'Mrays/s' in capsys.readouterr().out


def test_trace_reads_a_channel_and_no_data_and_scales_unitless_heights(tmp_path, capsys):
    # The options its errors ask for ("pass channel=<name>", "pass nodata=..."), and a
    # relief an image's 0..255 heights over [-1, 1]^2 could show (it had been 0.2% hits).
    heights = (fbm(20, 30, seed=3) * 255).astype(np.float32)
    heights[3, 4] = -1  # a void
    image = tmp_path / 'h.exr'
    mi.Bitmap(np.stack([np.zeros_like(heights), heights], axis=-1),
              mi.Bitmap.PixelFormat.MultiChannel, ['B', 'G']).write(str(image))
    output = str(tmp_path / 'preview.png')
    assert cli.main(['trace', '--input', str(image), '--width', '64', '-o', output]) == 1
    errors = capsys.readouterr().err
    assert 'pass channel=' in errors and '(on this command line: --nodata VALUE' in errors
    arguments = ['trace', '--input', str(image), '--width', '64', '-o', output,
                 '--channel', 'G', '--nodata', '-1', '--nodata-fill', 'nearest']
    assert cli.main(arguments) == 0
    out = capsys.readouterr().out
    scale = 0.3 / (heights.max() - heights[heights >= 0].min())
    assert f'heights of no known unit scaled by {scale:.4g}' in out
    assert float(re.search(r'([\d.]+)% hit', out).group(1)) > 50
    assert cli.main(arguments + ['--scale', '1']) == 0
    assert 'no known unit' not in capsys.readouterr().out


def test_options_are_not_abbreviated(capsys):
    # '--nodata 1' had been read as '--nodata-fill 1'.
    with pytest.raises(SystemExit):
        cli.main(['trace', '--nodata-f', 'nearest'])
    assert 'unrecognized arguments: --nodata-f' in capsys.readouterr().err


INTEGRATOR_VARIABLE = '<default name="integ" value="path"/>'


@pytest.mark.parametrize('variables', [{}, {'integ': 'path'}, {'integ': 'hf_path'},
                                       {'integ': 'volpath'}])
def test_an_integrator_type_given_by_a_variable_is_switched(scene_file, variables):
    scene_file.write_text(terrain_scene_xml('$integ').replace(
        '<scene version="3.0.0">', f'<scene version="3.0.0">{INTEGRATOR_VARIABLE}'))
    assert isinstance(load_file(scene_file, **variables).integrator(), HeightFieldIntegrator)


def test_a_scene_file_for_prb_renders_with_hf_path_at_prbs_depth(scene_file):
    # prb's max_depth defaults to 6 (hf_path's to no limit); one given is kept.
    scene_file.write_text(terrain_scene_xml('prb').replace(
        '<integer name="max_depth" value="3"/>', ''))
    integrator = load_file(scene_file).integrator()
    assert isinstance(integrator, HeightFieldIntegrator) and integrator.max_depth[0] == 6
    scene_file.write_text(terrain_scene_xml('prb'))
    assert load_file(scene_file).integrator().max_depth[0] == 3


def test_an_integrator_type_given_by_a_variable_is_refused_by_its_value(scene_file):
    scene_file.write_text(terrain_scene_xml('$integ').replace(
        '<scene version="3.0.0">', f'<scene version="3.0.0">{INTEGRATOR_VARIABLE}'))
    with pytest.raises(IntegratorError, match="'direct' cannot see them"):
        load_file(scene_file, integ='direct')


def test_malformed_scene_xml_is_refused_naming_the_file(scene_file, capsys):
    scene_file.write_text(terrain_scene_xml().replace('</scene>', ''))
    message = re.escape(str(scene_file)) + r'.*not well-formed XML.*line \d+, column \d+'
    with pytest.raises(SceneFileError, match=message):
        load_file(scene_file)
    assert cli.main(['render', str(scene_file)]) == 1
    assert re.search(message, capsys.readouterr().err)


def test_a_binary_file_given_as_the_scene_is_refused(tmp_path, capsys):
    heights = tmp_path / 'heights.npy'
    np.save(heights, fbm(8, 8, seed=1))
    assert cli.main(['render', str(heights)]) == 1
    assert f'{heights} is not a Mitsuba scene XML file' in capsys.readouterr().err


@pytest.mark.parametrize('arguments, message', [
    (['trace', '--width', '0'], 'argument --width: must be at least 2, got 0'),
    (['trace', '--width', '1'], 'argument --width: must be at least 2, got 1'),
    (['trace', '--width', '-8'], 'argument --width: must be at least 2, got -8'),
    (['trace', '--exaggeration', '0'], 'argument --exaggeration: must be finite and non-zero'),
    (['render', 'scene.xml', '--connect-timeout', '-1', '--scheduler', 'tcp://127.0.0.1:1'],
     'argument --connect-timeout: must be a finite number of seconds above 0, got -1'),
    (['render', 'scene.xml', '--connect-timeout', 'nan', '--workers', '1'],
     'argument --connect-timeout: must be a finite number of seconds above 0, got nan'),
    (['render', 'scene.xml', '--spp', '0'], 'argument --spp: must be at least 1, got 0'),
    (['validate', 'scene.xml', '--perturb', '-1'], 'argument --perturb: must be finite and '
                                                   'not -1'),
    (['validate', 'scene.xml', '--perturb', 'nan'], 'argument --perturb: must be finite'),
    (['validate', 'scene.xml', '--width', '-3'], 'argument --width: must be 0'),
    # validate's own check had named no option ("validate needs passes >= 2, ...").
    (['validate', 'scene.xml', '--passes', '1'], 'argument --passes: must be at least 2'),
    (['validate', 'scene.xml', '--spp', '0'], 'argument --spp: must be at least 1, got 0'),
    (['validate', 'scene.xml', '--subdivision', '0'], 'argument --subdivision: must be at '
                                                      'least 1, got 0'),
])
def test_bad_options_are_refused_by_name(arguments, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(arguments)
    printed = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in printed and "'scale'" not in printed


@pytest.mark.parametrize('option', [['--scale', '2'], ['--channel', 'G']])
def test_file_options_are_refused_for_the_sample_dem(tmp_path, capsys, option):
    # --scale had been ignored, --channel refused in the shape's words ("'data' is one grid").
    output = tmp_path / 'preview.png'
    assert cli.main(['trace', '--width', '8', '-o', str(output), *option]) == 1
    assert (f"{option[0]} is for a height map file (--input FILE), not the sample DEM" in
            capsys.readouterr().err)
    assert not output.exists()


@pytest.mark.parametrize('name, message', [('maps', 'is a directory, not a file'),
                                           ('missing.exr', 'does not exist')])
def test_a_missing_or_folder_input_is_named_by_the_option(tmp_path, capsys, name, message):
    # A folder had been refused for its extension '(none)', a missing file with the advice
    # to give a path relative to the scene file (trace has none).
    (tmp_path / 'maps').mkdir()
    output = tmp_path / 'preview.png'
    assert cli.main(['trace', '--input', str(tmp_path / name), '--width', '8', '-o',
                     str(output)]) == 1
    printed = capsys.readouterr().err
    assert f"--input {tmp_path / name} {message}; check the path" in printed
    assert 'scene file' not in printed and not output.exists()


@pytest.mark.parametrize('defines, message', [
    (['-D', 'resx=0'], 'its film renders 0 x 36 pixels; give it a width and a height of at '
                       'least 1'),  # Dr.Jit's "custom differentiable operation (see above)"
    (['-D', 'spp=0'], "its sampler's sample_count is 0; give --spp"),
])
def test_a_scene_that_cannot_render_is_refused_naming_the_fix(scene_file, tmp_path, capsys,
                                                             defines, message):
    scene_file.write_text(terrain_scene_xml().replace(  # a fov: Mitsuba's own at width 0
        '<sensor type="perspective">', '<sensor type="perspective"><float name="fov" '
                                       'value="40"/>'))  # is "the field of view must be..."
    output = tmp_path / 'out.exr'
    assert cli.main(['render', str(scene_file), '-o', str(output), *defines]) == 1
    assert f'{scene_file}: {message}' in capsys.readouterr().err
    assert not output.exists()


def test_a_scene_without_fields_or_integrator_is_refused_naming_the_fix(tmp_path, capsys):
    # Mitsuba loads it without an integrator; mi.render's message asks for an argument.
    scene = tmp_path / 'sphere.xml'
    scene.write_text(terrain_scene_xml().replace(
        '<integrator type="hf_path"><integer name="max_depth" value="3"/></integrator>', '')
        .replace('<shape type="heightfield" id="terrain">', '<shape type="sphere">')
        .replace('<string name="filename" value="terrain.exr"/>', '')
        .replace('<float name="scale" value="0.5"/>', ''))
    assert cli.main(['render', str(scene), '-o', str(tmp_path / 'out.exr')]) == 1
    assert (f'{scene} has no <integrator>; add one, e.g. <integrator type="path"/>' in
            capsys.readouterr().err)


def test_an_error_that_says_see_above_is_told_by_its_cause():
    # Dr.Jit's error in mi.render's custom operation names only itself.
    try:
        try:
            raise RuntimeError('jit_var_shr(r0, r357): operands have incompatible sizes!')
        except RuntimeError as cause:
            raise RuntimeError('drjit.custom(<mitsuba.python.util._RenderOp>): error while '
                               'performing a custom differentiable operation. (see above).') \
                from cause
    except RuntimeError as error:
        assert cli._message(error) == 'jit_var_shr(r0, r357): operands have incompatible sizes!'


def _unreachable(*args, **kwargs):
    raise AssertionError('the work started before its output was checked')


@pytest.mark.parametrize('output, message', [
    ('out.txt', "cannot write a '.txt' file; name it *.exr or *.png"),
    ('out', 'cannot write a file without a suffix'),
    ('file/out.exr', 'file is a file, not a folder'),
    # The .png preview written beside an .exr had failed after the render.
    ('preview.exr', 'preview.png (its PNG preview) is a folder'),
])
def test_render_output_is_checked_before_loading(scene_file, monkeypatch, capsys, output,
                                                 message):
    (scene_file.parent / 'file').write_text('')
    (scene_file.parent / 'preview.png').mkdir()
    monkeypatch.setattr(loading, 'load_file', _unreachable)
    assert cli.main(['render', str(scene_file), '-o', str(scene_file.parent / output)]) == 1
    assert message in capsys.readouterr().err


def test_frames_output_is_checked_before_rendering(scene_file, monkeypatch, capsys):
    monkeypatch.setattr(frames, 'render_frames', _unreachable)
    assert cli.main(['frames', str(scene_file), '--heights', str(scene_file.parent / '*.exr'),
                     '-o', str(scene_file.parent / 'f_{:02d}.txt')]) == 1
    assert "cannot write a '.txt' file" in capsys.readouterr().err


def test_a_frames_run_that_loses_its_cluster_says_how_to_resume(scene_file, monkeypatch,
                                                                 capsys):
    # The frames written are complete; the message had been a bare traceback's last line.
    from mi_heightfield import distributed

    def lost(*args, **kwargs):
        raise distributed.WorkersLost("the Dask cluster has had no workers for 60 s; 3 of 5 "
                                      "tasks not done")
    monkeypatch.setattr(frames, 'render_frames', lost)
    assert cli.main(['frames', str(scene_file), '--heights', str(scene_file.parent / '*.exr'),
                     '-o', str(scene_file.parent / 'f_{:02d}.exr')]) == 1
    assert ("no workers for 60 s; 3 of 5 tasks not done; the frame files written are complete: "
            "add --resume to render only the others once the cluster is back"
            in capsys.readouterr().err)


def test_a_frames_run_interrupted_inside_a_render_says_how_to_resume(scene_file, monkeypatch,
                                                                    capsys):
    # Inside mi.render, Dr.Jit hands the KeyboardInterrupt on as a RuntimeError: a Ctrl-C
    # there (nearly always, in one process) had said "interrupted" alone.
    def interrupted_in_render(*args, **kwargs):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as interrupt:
            raise RuntimeError("drjit.custom(<Render>): error (see above).") from interrupt
    monkeypatch.setattr(frames, 'render_frames', interrupted_in_render)
    assert cli.main(['frames', str(scene_file), '--heights', str(scene_file.parent / '*.exr'),
                     '-o', str(scene_file.parent / 'f_{:02d}.exr')]) == 130
    assert capsys.readouterr().err == ("mi-heightfield: interrupted; the frame files written "
                                       "are complete: add --resume to render only the "
                                       "others\n")


def test_a_second_frames_run_into_the_same_pattern_is_refused(scene_file, monkeypatch,
                                                              capsys):
    # Two would render every frame twice and write each file twice.
    from mi_heightfield.checkpoint import lock_path
    from mi_heightfield.files import exclusive_lock
    monkeypatch.setattr(frames, 'render_frames', _unreachable)
    pattern = str(scene_file.parent / 'out' / 'f_{:02d}.exr')
    lock = lock_path(frames.frame_path(pattern, 0))
    lock.parent.mkdir()
    with exclusive_lock(lock, busy='held'):
        assert cli.main(['frames', str(scene_file), '--heights',
                         str(scene_file.parent / '*.exr'), '-o', pattern]) == 1
    assert (f"another frames command is writing {pattern} (it holds {lock}); wait for it to "
            f"end, or give another -o") in capsys.readouterr().err


@pytest.mark.parametrize('command', ['render', 'frames'])
@pytest.mark.parametrize('integrator', ['aov', 'hf_aov'])
def test_a_png_of_aov_channels_alone_is_refused_before_rendering(scene_file, monkeypatch,
                                                                 capsys, command, integrator):
    # Depths and normals as 8-bit sRGB would be clipped to [0, 1]: an .exr keeps them.
    scene_file.write_text(terrain_scene_xml(integrator).replace(
        '<integer name="max_depth" value="3"/>', '<string name="aovs" value="dd.y:depth"/>'))
    monkeypatch.setattr(loading, 'load_file', _unreachable)
    monkeypatch.setattr(frames, 'render_frames', _unreachable)
    heights = ['--heights', str(scene_file.parent / '*.exr')] if command == 'frames' else []
    output = scene_file.parent / ('f_{:02d}.png' if command == 'frames' else 'depth.png')
    assert cli.main([command, str(scene_file), *heights, '-o', str(output)]) == 1
    assert ("the scene's integrator renders AOV channels (depths, normals, ...), not colours "
            "for an 8-bit sRGB PNG; name an .exr" in capsys.readouterr().err)
    assert loading.renders_colours(scene_file.parent / 'scene.xml') is False
    scene_file.write_text(terrain_scene_xml('path'))
    assert loading.renders_colours(scene_file) is True


def test_an_aov_integrator_named_by_a_variable_renders_no_colours(tmp_path):
    # Without height fields the type is not converted, so its $name is resolved here.
    scene = tmp_path / 'sphere.xml'
    scene.write_text('<scene version="3.0.0"><default name="kind" value="path"/>'
                     '<integrator type="$kind"/><shape type="sphere"/></scene>')
    assert loading.renders_colours(scene) is True
    assert loading.renders_colours(scene, {'kind': 'aov'}) is False


def test_a_png_render_logs_the_switch_of_its_integrator_once(scene_file, tmp_path):
    with logged_warnings() as warnings:
        assert cli.main(['render', str(scene_file), '-o', str(tmp_path / 'out.png'),
                         '--spp', '1']) == 0
    assert sum("rendering with 'hf_path'" in text for text in warnings) == 1


def test_defines_equal_to_the_scenes_defaults_are_dropped(scene_file):
    assert loading.explicit_variables(scene_file, {'resx': '48', 'spp': '8'}) == {'spp': '8'}
    assert loading.explicit_variables(scene_file, {'resx': '48.0'}) == {'resx': '48.0'}


def test_a_define_equal_to_a_later_default_is_kept(scene_file):
    # Mitsuba's parser takes a name's first <default> (here 48) and ignores the included
    # file's: -D resx=64 renders 64 pixels wide, and must not be dropped as a default.
    (scene_file.parent / 'wide.xml').write_text(
        '<scene version="3.0.0"><default name="resx" value="64"/></scene>')
    text = scene_file.read_text()
    at = text.index('>', text.index('<default name="resx"')) + 1
    scene_file.write_text(text[:at] + '<include filename="wide.xml"/>' + text[at:])
    assert load_file(scene_file).sensors()[0].film().size()[0] == 48
    assert loading.explicit_variables(scene_file, {'resx': '64'}) == {'resx': '64'}
    assert loading.explicit_variables(scene_file, {'resx': '48'}) == {}


def test_frames_animate_the_only_field_of_a_scene_without_ids(scene_file, capsys):
    # As scenes/terrain.xml: the field has no id (its traverse key is Mitsuba's own name;
    # the frames command had failed with "mi-heightfield: '.data'").
    scene_file.write_text(scene_file.read_text().replace(' id="terrain"', ''))
    folder = scene_file.parent
    for frame in range(2):
        mi.Bitmap(fbm(33, 41, seed=10 + frame)).write(str(folder / f'heights_{frame}.exr'))
    assert cli.main(['frames', str(scene_file), '--heights', str(folder / 'heights_*.exr'),
                     '-o', str(folder / 'f_{:02d}.exr'), '--spp', '1']) == 0, \
        capsys.readouterr().err
    first, second = (np.array(mi.Bitmap(str(folder / f'f_{i:02d}.exr'))) for i in range(2))
    assert np.abs(first - second).mean() > 1e-3  # each frame has its own heights


def test_frames_of_a_scene_with_two_unnamed_fields_ask_for_ids(scene_file, capsys):
    # Keyed by their empty ids, the two had been one: a frame animated either, unasked.
    text = scene_file.read_text().replace(' id="terrain"', '')
    field = text[text.index('<shape'):text.index('</shape>') + len('</shape>')]
    scene_file.write_text(text.replace('</scene>', field.replace('"0.5"', '"0.2"')
                                       + '</scene>'))
    folder = scene_file.parent
    mi.Bitmap(fbm(33, 41, seed=10)).write(str(folder / 'heights_0.exr'))
    assert cli.main(['frames', str(scene_file), '--heights', str(folder / 'heights_*.exr'),
                     '-o', str(folder / 'f_{:02d}.exr'), '--spp', '1']) == 1
    assert ("the scene has several height fields: choose one by its id (--field): 2 without "
            "an id (give each an id=\"...\" to choose it)" in capsys.readouterr().err)


def test_a_cluster_renders_total_says_what_it_includes():
    # A render on a running cluster (--scheduler) only connects to it: nothing starts up.
    from argparse import Namespace
    assert cli._cluster_setup(Namespace(scheduler=None)) == "the cluster's start-up"
    assert cli._cluster_setup(Namespace(scheduler='host:8786')) == "connecting to the cluster"


def test_a_preview_is_a_png(tmp_path, capsys):
    assert cli.main(['trace', '--width', '8', '-o', str(tmp_path / 'preview.exr')]) == 1
    assert "-o " in (err := capsys.readouterr().err) and "name it *.png" in err
    assert not (tmp_path / 'preview.exr').exists()


class _Report:
    passed = True

    def markdown(self):
        return 'report\n'


def test_validate_report_is_checked_before_validating(scene_file, monkeypatch, capsys):
    (scene_file.parent / 'file').write_text('')
    monkeypatch.setattr(validate, 'validate', _unreachable)
    report = scene_file.parent / 'file' / 'report.md'
    assert cli.main(['validate', str(scene_file), '--report', str(report)]) == 1
    assert f"--report {report}: {report.parent} is a file, not a folder" in \
        capsys.readouterr().err
    # A missing folder is made, as render's -o makes it.
    monkeypatch.setattr(validate, 'validate', lambda *args, **kwargs: _Report())
    report = scene_file.parent / 'new' / 'report.md'
    assert cli.main(['validate', str(scene_file), '--report', str(report)]) == 0
    assert report.read_text() == 'report\n'


def test_a_scene_without_an_integrator_gets_hf_path_and_says_so(scene_file):
    xml = terrain_scene_xml()
    scene_file.write_text(xml[:xml.index('<integrator')] + xml[xml.index('<sensor'):])
    with logged_warnings() as warnings:
        from_xml = load_file(scene_file)
        from_dict = load_dict({'type': 'scene', 'terrain': {'type': 'heightfield',
                                                            'data': tensor(fbm(9, 9, seed=1))}})
    for scene in (from_xml, from_dict):
        assert isinstance(scene.integrator(), HeightFieldIntegrator)
    assert len(warnings) == 2 and all("no integrator: rendering with 'hf_path'" in text
                                      for text in warnings)


def test_render_takes_the_scenes_sample_count_without_spp(scene_file, tmp_path, capsys):
    assert cli.main(['render', str(scene_file), '-o', str(tmp_path / 'out.png'),
                     '--pass-spp', '1', '-D', 'spp=2']) == 0
    assert 'rendered 2 spp in 2 passes' in capsys.readouterr().out


def test_ctrl_c_ends_a_render_with_a_line_not_a_traceback(scene_file, tmp_path):
    # Inside mi.render, Dr.Jit hands the KeyboardInterrupt on as a RuntimeError.
    code, errors = interrupted_command(
        ['render', str(scene_file), '--spp', '1000000', '--pass-spp', '1',
         '-o', str(tmp_path / 'out.exr')], lambda errors, _: re.search(r' [1-9]\d*/1000000', errors),
        tmp_path)
    assert code == 130
    assert errors.rstrip().endswith('mi-heightfield: interrupted')
    assert 'Traceback' not in errors and not (tmp_path / 'out.exr').exists()


def test_included_files_are_seen_as_mitsuba_includes_them(tmp_path):
    # Their integrators are switched and their height fields found (the loader had added
    # hf_path beside an included path: "Only one integrator can be specified per scene").
    (tmp_path / 'parts').mkdir()
    mi.Bitmap(fbm(9, 11, seed=3)).write(str(tmp_path / 'parts' / 'heights.exr'))
    (tmp_path / 'parts' / 'field.xml').write_text(  # a file name relative to its own folder
        '<scene version="3.0.0"><shape type="heightfield" id="ground">'
        '<string name="filename" value="heights.exr"/><bsdf type="diffuse"><spectrum '
        'name="reflectance" filename="albedo.spd"/></bsdf></shape></scene>')
    (tmp_path / 'parts' / 'albedo.spd').write_text(''.join(  # a spectrum file beside it
        f'{wavelength} 0.5\n' for wavelength in range(360, 840, 40)))
    (tmp_path / 'parts' / 'ground.xml').write_text(
        '<scene version="3.0.0"><include filename="field.xml"/></scene>')
    (tmp_path / 'integrator.xml').write_text(
        '<scene version="3.0.0"><integrator type="$kind"><integer name="max_depth" '
        'value="5"/></integrator></scene>')
    main = tmp_path / 'main.xml'
    body = ('<default name="kind" value="path"/><include filename="parts/ground.xml"/>'
            '<sensor type="perspective"><film type="hdrfilm"><integer name="width" '
            'value="8"/><integer name="height" value="8"/></film></sensor>')
    main.write_text(f'<scene version="3.0.0">{body}<include filename="integrator.xml"/>'
                    f'</scene>')
    mi.Bitmap(fbm(5, 5, seed=3)).write(str(tmp_path / 'heights.exr'))  # not the ones meant
    (tmp_path / 'albedo.spd').write_text('360 0.9\n830 0.9\n')
    scene = load_file(main)
    assert [field.id() for field in height_fields(scene)] == ['ground']
    assert height_fields(scene)[0].mipmap.rows == 9  # the files beside the including one
    assert np.allclose(mi.traverse(scene)['ground.bsdf.reflectance.value'], 0.5, atol=0.02)
    assert isinstance(scene.integrator(), HeightFieldIntegrator)
    assert scene.integrator().max_depth[0] == 5
    main.write_text(f'<scene version="3.0.0">{body}</scene>')  # no integrator anywhere
    assert isinstance(load_file(main).integrator(), HeightFieldIntegrator)
    (tmp_path / 'integrator.xml').write_text(
        '<scene version="3.0.0"><include filename="main.xml"/></scene>')
    main.write_text(f'<scene version="3.0.0">{body}<include filename="integrator.xml"/>'
                    f'</scene>')
    with pytest.raises(SceneFileError, match='which includes it in turn'):
        load_file(main)
    main.write_text(f'<scene version="3.0.0">{body}<include filename="absent.xml"/></scene>')
    with pytest.raises(SceneFileError, match='<include filename="absent.xml"/>: .*absent.xml '
                                             'does not exist'):
        load_file(main)


def test_scene_errors_name_the_file_and_its_line(scene_file, tmp_path):
    # Mitsuba parses the converted text: its errors had named "string" and a line that the
    # dropped declaration and comments and the inlined files had moved (12 for 11).
    xml = terrain_scene_xml().replace('<float name="scale" value="0.5"/>',
                                      '<float name="scale" value="half"/>')
    sensor_start, sensor_end = xml.index('<sensor'), xml.index('</sensor>') + len('</sensor>')
    (tmp_path / 'sensor.xml').write_text(
        f'<scene version="3.0.0">\n<!-- a\ncomment -->\n{xml[sensor_start:sensor_end]}\n'
        f'</scene>')
    xml = (f'<?xml version="1.0"?>\n<!-- two\nlines -->\n{xml[:sensor_start]}'
           f'<include filename="sensor.xml"/>{xml[sensor_end:]}')
    scene_file.write_text(xml)
    line = next(number for number, text in enumerate(xml.splitlines(), 1) if 'half' in text)
    with pytest.raises(RuntimeError, match=re.escape(f'loading {scene_file} (line {line}, col')):
        load_file(scene_file)
    (tmp_path / 'sensor.xml').write_text(
        (tmp_path / 'sensor.xml').read_text().replace('value="$resx"', 'value="wide"'))
    line = next(number for number, text in enumerate(xml.splitlines(), 1) if '<include' in text)
    with pytest.raises(RuntimeError, match=re.escape(
            f'loading {scene_file} (line {line}, in the file its <include> holds): could '
            f'not parse integer value "wide"')):
        load_file(scene_file)


def test_a_plugins_unreferenced_parameter_names_the_file_and_its_line(scene_file):
    # Mitsuba says "While loading string (line L, col C)" for a parameter no plugin read
    # (a misspelt name), "Error while loading string ..." for a value it cannot read.
    xml = terrain_scene_xml().replace(
        '<bsdf type="diffuse"/>',
        '<bsdf type="diffuse"><float name="reflectanse" value="0.5"/></bsdf>')
    scene_file.write_text(xml)
    line = next(number for number, text in enumerate(xml.splitlines(), 1) if '<bsdf' in text)
    with pytest.raises(RuntimeError, match=re.escape(f'loading {scene_file} (line {line}, col')):
        load_file(scene_file)


def test_start_tags_over_several_lines_keep_the_lines_after_them(scene_file):
    # ElementTree writes a start tag on one line: a tag spread over three lines had moved
    # every later element up by two, and a misspelt parameter after it was reported there.
    xml = terrain_scene_xml().replace(
        '<shape type="heightfield" id="terrain">',
        '<shape type="heightfield"\n           id="terrain">').replace(
        '<float name="scale" value="0.5"/>', '<float name="scale"\n               value="0.5"/>')
    xml = xml.replace('<bsdf type="diffuse"/>',
                      '<bsdf type="diffuse"><float name="reflectanse" value="0.5"/></bsdf>')
    scene_file.write_text(xml)
    line = next(number for number, text in enumerate(xml.splitlines(), 1) if '<bsdf' in text)
    column = xml.splitlines()[line - 1].index('<bsdf') + 1
    with pytest.raises(RuntimeError, match=re.escape(f'loading {scene_file} (line {line}, col')):
        load_file(scene_file)
    text, _ = loading._inlined_scene_file(scene_file, {})
    assert text.splitlines()[line - 1].index('<bsdf') + 1 == column  # and its column


def test_an_include_of_an_empty_scene_keeps_the_lines_after_it(scene_file, tmp_path):
    (tmp_path / 'empty.xml').write_text('<scene version="3.0.0">\n</scene>\n')
    xml = terrain_scene_xml().replace('<float name="scale" value="0.5"/>',
                                      '<float name="scale" value="half"/>')
    for where in ('<default', '<sensor'):  # the first child, or after a sibling
        start = xml.index(where)
        edited = f'{xml[:start]}<include filename="empty.xml"/>\n    {xml[start:]}'
        scene_file.write_text(edited)
        line = next(number for number, text in enumerate(edited.splitlines(), 1)
                    if 'half' in text)
        text, _ = loading._inlined_scene_file(scene_file, {})
        assert [number for number, text in enumerate(text.splitlines(), 1)
                if 'half' in text] == [line]
        assert text.count('\n') == edited.rstrip().count('\n')


def test_an_included_file_of_mitsuba_0_6_is_upgraded_as_mitsuba_upgrades_it(tmp_path):
    # Inlined, its content would be read with the top file's version: maxDepth unknown.
    old = ('<scene version="0.6.0"><integrator type="path"><integer name="maxDepth" value="3"/>'
           '</integrator><shape type="{shape}" id="ground"><transform name="toWorld">'
           '<translate z="0.5"/></transform><bsdf type="diffuse"><texture type="checkerboard" '
           'name="diffuseReflectance"><float name="uscale" value="4"/><float name="voffset" '
           'value="0.25"/></texture></bsdf>{extra}</shape></scene>')
    mi.Bitmap(fbm(9, 9, seed=3)).write(str(tmp_path / 'heights.exr'))
    main = tmp_path / 'main.xml'
    main.write_text('<scene version="3.0.0"><include filename="old.xml"/></scene>')
    (tmp_path / 'old.xml').write_text(old.format(shape='rectangle', extra=''))
    mesh_scene = mi.load_file(str(main))  # Mitsuba's own upgrade, without a height field
    (tmp_path / 'old.xml').write_text(old.format(
        shape='heightfield', extra='<string name="filename" value="heights.exr"/>'))
    scene = load_file(main)
    assert 'max_depth = 3' in str(mesh_scene.integrator())
    assert isinstance(scene.integrator(), HeightFieldIntegrator)
    assert scene.integrator().max_depth[0] == 3
    to_uv = [np.array(mi.traverse(each)['ground.bsdf.reflectance.to_uv'].matrix)
             for each in (mesh_scene, scene)]
    assert np.allclose(to_uv[0], to_uv[1])
    assert np.allclose(to_uv[1][:2, :2], [[4, 0], [0, 1]]) and to_uv[1][1, 2] == 0.25
    assert mesh_scene.shapes()[0].bbox().max.z == pytest.approx(0.5)
    assert mi.traverse(scene)['ground.to_world'].translation().z == pytest.approx(0.5)
    (tmp_path / 'old.xml').write_text('<scene><shape type="sphere"/></scene>')
    with pytest.raises(SceneFileError, match='old.xml, included by .*main.xml: its root '
                                             '<scene> has no version attribute'):
        load_file(main)
    (tmp_path / 'old.xml').write_text('<scene version="3.0"><shape type="sphere"/></scene>')
    with pytest.raises(SceneFileError, match='its version "3.0" is not major.minor.patch'):
        load_file(main)  # as Mitsuba refuses it ("Invalid version number")


def test_camel_case_names_are_converted_as_mitsuba_converts_them():
    assert [underscore_case(name) for name in
            ('maxDepth', 'toWorld', 'sampleIOR', 'intIOR', 'max_depth', 'a2B', 'fooBarBaz',
             'HDRfilm')] == ['max_depth', 'to_world', 'sample_ior', 'int_ior', 'max_depth',
                             'a2B', 'foo_bar_baz', 'HDRfilm']


def test_an_integrator_mitsuba_loaded_is_named_in_one_line(scene_file):
    with pytest.raises(IntegratorError) as refused:
        check_integrator(mi.load_file(str(scene_file)))
    assert '\n' not in str(refused.value)
    assert ("its integrator (PathIntegrator) cannot see them; use one of hf_aov, hf_path, "
            "hf_volpath (mi_heightfield.load_file and load_dict switch" in str(refused.value))
