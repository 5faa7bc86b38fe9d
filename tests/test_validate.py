"""mi-heightfield validate: a correct scene passes, whatever its fields' parameters, a wrong
field fails, bad input is named."""

import itertools
import re
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import mi_heightfield.validate
from mi_heightfield import cli
from mi_heightfield.scene import height_fields
from mi_heightfield.terrain import fbm
from mi_heightfield.validate import validate
from mi_heightfield.variants import NoHeightFieldError, SceneVariants

SCENES = Path(__file__).resolve().parents[1] / 'scenes'
ROOM = SCENES / 'room.xml'
# Tiny and quick: 48 x 36 pixels, 8 passes of 4 spp per side.
SMALL = ['--width', '48', '--passes', '8', '--spp', '4']

SENSOR = """<sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="1.8,-2.2,1.6" target="0,0,0" up="0,0,1"/></transform>
        <film type="hdrfilm"><integer name="width" value="64"/><integer name="height" value="48"/></film>
    </sensor>"""
FIELD_SCENE = """<scene version="3.0.0">
    <integrator type="path"><integer name="max_depth" value="3"/></integrator>
    """ + SENSOR + """
    <emitter type="constant"><rgb name="radiance" value="0.5"/></emitter>
    <emitter type="directional"><vector name="direction" value="-0.5,0.6,-0.6"/></emitter>
    <shape type="heightfield">
        <string name="filename" value="heights.npy"/>
        {parameters}
        <bsdf type="diffuse"/>
    </shape>
</scene>"""
# A rotation with a mirror (det < 0) and unequal axes.
MIRROR = ('<transform name="to_world"><rotate z="1" angle="30"/>'
          '<scale x="1.2" y="-0.8" z="0.7"/></transform>')


def field_scene(tmp_path, normals='smooth', flip_normals=False, mirror=False, scale=1.0,
                leaf='bilinear', lod_angle=0.0):
    """A scene file with one rough 17 x 21 field given these parameters."""
    np.save(tmp_path / 'heights.npy', fbm(17, 21, seed=1))
    parameters = (f'<string name="normals" value="{normals}"/>'
                  f'<boolean name="flip_normals" value="{str(flip_normals).lower()}"/>'
                  f'<float name="scale" value="{scale}"/><string name="leaf" value="{leaf}"/>'
                  f'<float name="lod_angle" value="{lod_angle}"/>' + (MIRROR if mirror else ''))
    path = tmp_path / 'field.xml'
    path.write_text(FIELD_SCENE.format(parameters=parameters))
    return path


def assert_passes(path):
    report = validate(path, width=48, passes=8, spp=4)
    assert report.passed, report.verdict()
    for comparison in report.comparisons:
        assert comparison.surface.pixels > 500 and comparison.surface.hit_agreement == 1.0
    return report


def test_flat_normals_pass_tightly(tmp_path):
    """The k = 8 mesh of a field with flat normals carries the patches' own normals: the
    shading normals agree to the mesh's second-order error, not its facets' first-order one
    (6e-3 rad median)."""
    _, bilinear = assert_passes(field_scene(tmp_path, normals='flat')).comparisons
    assert bilinear.surface.shading_normal.median < 1e-4
    assert bilinear.surface.geometric_normal.median > 1e-3  # the facets' own normals


# (normals, flip_normals, mirror, scale, leaf, lod_angle): every parameter off its default
# somewhere; the leaf and level of detail of the file give way to each comparison's exact one.
REPRESENTATIVE = [('flat', True, True, -1.0, 'search', 0.2),
                  ('smooth', True, False, 1.0, 'triangles', 0.0),
                  ('smooth', False, True, -0.6, 'bilinear', 0.2)]
EVERY = [(normals, flip, mirror, scale, leaf, lod)
         for (normals, flip, mirror, scale), leaf, lod in zip(
             itertools.product(('smooth', 'flat'), (False, True), (False, True), (1.0, -0.7)),
             itertools.cycle(('bilinear', 'triangles', 'search')), itertools.cycle((0.0, 0.2)))]


@pytest.mark.parametrize('normals, flip_normals, mirror, scale, leaf, lod_angle', REPRESENTATIVE)
def test_correct_fields_pass_whatever_their_parameters(tmp_path, normals, flip_normals, mirror,
                                                       scale, leaf, lod_angle):
    assert_passes(field_scene(tmp_path, normals, flip_normals, mirror, scale, leaf, lod_angle))


@pytest.mark.slow
@pytest.mark.parametrize('normals, flip_normals, mirror, scale, leaf, lod_angle', EVERY)
def test_every_combination_of_field_parameters_passes(tmp_path, normals, flip_normals, mirror,
                                                      scale, leaf, lod_angle):
    assert_passes(field_scene(tmp_path, normals, flip_normals, mirror, scale, leaf, lod_angle))


def test_a_perturbed_field_with_flat_normals_and_a_mirror_fails(tmp_path, capsys):
    path = field_scene(tmp_path, normals='flat', flip_normals=True, mirror=True, scale=-1.0)
    assert cli.main(['validate', str(path), *SMALL, '--perturb', '0.01']) == 1
    (verdict,) = [line for line in capsys.readouterr().out.splitlines()
                  if line.startswith('**')]
    assert verdict.startswith('**FAIL: triangles vs mesh k = 1: ') and 'depth p99' in verdict
    assert 'bilinear vs mesh k = 8: ' in verdict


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
    assert 'the exact comparison passed' not in verdict  # no hint at a finer mesh then
    assert 'heights scaled by 1.03' in report_file.read_text()


def test_a_mesh_too_coarse_for_a_rough_field_is_told_apart(tmp_path):
    # Heights 6x a rough 17 x 21 field: the k = 8 mesh's own error misses the bilinear limit
    # (depth p99 4e-4), the exact comparison passes, and k = 16 passes.
    path = field_scene(tmp_path, scale=6.0)
    coarse = validate(path, width=48, passes=8, spp=4)
    assert not coarse.passed and not coarse.comparisons[0].failures
    assert coarse.verdict().endswith("(the exact comparison passed, so heights and placement "
                                     "agree; a mesh of k = 8 may be the less accurate side on "
                                     "a rough field, its error falling 4x per doubling of k: "
                                     "compare with --subdivision 16)")
    assert validate(path, width=48, passes=8, spp=4, subdivision=16).passed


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


def test_a_field_in_a_shapegroup_is_refused_by_name(tmp_path, capsys):
    """As ``render`` refuses it: a grouped field is not among the scene's own fields, and
    validate had stopped on its id alone ("mi-heightfield: 'grouped'")."""
    np.save(tmp_path / 'heights.npy', fbm(9, 9, seed=1))
    scene = tmp_path / 'group.xml'
    scene.write_text(f'<scene version="3.0.0">{SENSOR}<shape type="shapegroup" id="group">'
                     '<shape type="heightfield" id="grouped"><string name="filename" '
                     'value="heights.npy"/></shape></shape>'
                     '<shape type="instance"><ref id="group"/></shape></scene>')
    assert cli.main(['validate', str(scene), *SMALL]) == 1
    assert ("mi-heightfield: heightfield 'grouped' is inside a shapegroup: Mitsuba traces"
            in capsys.readouterr().err)


WATER_SCENE = """<scene version="3.0.0">
    <integrator type="volpath"><integer name="max_depth" value="5"/></integrator>
    """ + SENSOR + """
    <emitter type="constant"><rgb name="radiance" value="0.5"/></emitter>
    <shape type="heightfield" id="waves">
        <string name="filename" value="waves.npy"/>
        <bsdf type="dielectric"/>
        <medium type="homogeneous" name="interior">
            <rgb name="sigma_t" value="1, 0.5, 0.25"/><float name="scale" value="2"/>
            <rgb name="albedo" value="0.5, 0.7, 0.9"/>
        </medium>
    </shape>
    <shape type="heightfield" id="floor">
        <string name="filename" value="floor.npy"/>
        <bsdf type="diffuse"/>
    </shape>
</scene>"""


def test_fields_carrying_media_pass_with_volpath(tmp_path):
    """Water as the interior of a wave field over a floor: validated with volpath and
    hf_volpath, the meshes carrying the same medium."""
    terrain = fbm(17, 21, seed=1, amplitude=0.3)
    np.save(tmp_path / 'waves.npy', 0.2 * terrain + 0.1)
    np.save(tmp_path / 'floor.npy', terrain - 0.3)
    path = tmp_path / 'water.xml'
    path.write_text(WATER_SCENE)
    report = assert_passes(path)
    assert report.path_tracers == ('volpath', 'hf_volpath')
    assert '(`volpath` / `hf_volpath`)' in report.markdown()
    assert assert_passes(field_scene(tmp_path)).path_tracers == ("path", "hf_path")


@pytest.mark.parametrize('box_filter, expected', [(True, 'box'), (False, 'gaussian')])
def test_scene_variants_keep_the_files_pixel_filter_only_when_asked(box_filter, expected):
    """Validation's variants compare pixel by pixel with a box filter; the media benchmark
    times its sides with the file's own (Gaussian) filter, as the file renders."""
    variants = SceneVariants(SCENES / 'water_volume.xml', width=64, box_filter=box_filter)
    for scene in (variants.load_fields(leaf='triangles'), variants.load_meshes(
            {key: mi.load_dict({'type': 'rectangle'}) for key in variants.field_ids})):
        film = scene.sensors()[0].film()
        assert film.size()[0] == 64
        assert expected in str(film.rfilter()).lower()


def test_a_films_crop_window_is_resized_with_it(tmp_path):
    """A crop window of the file's 640 x 480 film (offset 200, 100, size 320 x 240) is the
    same quarter of the film resized to 160 x 120, and the frames are compared at its size:
    left as written, it lay outside the resized film, and Mitsuba refused every variant
    ("Invalid crop window specification")."""
    path = field_scene(tmp_path)
    path.write_text(path.read_text().replace(
        '<integer name="width" value="64"/><integer name="height" value="48"/>',
        '<integer name="width" value="640"/><integer name="height" value="480"/>'
        '<integer name="crop_offset_x" value="200"/><integer name="crop_offset_y" value="100"/>'
        '<integer name="crop_width" value="320"/><integer name="crop_height" value="240"/>'))
    variants = SceneVariants(path, width=160)
    assert variants.film_sizes == [(80, 60)]
    film = variants.load_fields(leaf='triangles').sensors()[0].film()
    assert (list(film.size()), list(film.crop_offset()), list(film.crop_size())) == \
        ([160, 120], [50, 25], [80, 60])
    assert np.array(mi.render(variants.load_fields(), spp=1)).shape[:2] == (60, 80)


def test_a_field_in_an_included_file_reads_the_file_beside_it(tmp_path):
    """As ``render`` reads the scene (Mitsuba 3.9.1 looks the name up from the top file's
    folder only: validate had refused a scene that render renders, or read other heights)."""
    (tmp_path / 'parts').mkdir()
    np.save(tmp_path / 'parts' / 'heights.npy', fbm(9, 11, seed=3))
    (tmp_path / 'parts' / 'field.xml').write_text(
        '<scene version="3.0.0"><shape type="heightfield" id="ground">'
        '<string name="filename" value="heights.npy"/></shape></scene>')
    path = tmp_path / 'main.xml'
    path.write_text(f'<scene version="3.0.0">{SENSOR}<include filename="parts/field.xml"/>'
                    f'</scene>')
    np.save(tmp_path / 'heights.npy', fbm(5, 5, seed=3))  # beside the top file: not these
    (field,) = height_fields(SceneVariants(path).load_fields(leaf='triangles'))
    assert (field.mipmap.rows, field.mipmap.cols) == (9, 11)


def test_a_film_smaller_than_a_noise_tile_is_refused_before_rendering():
    """The passes are compared in 8 x 8 tiles: a 9 x 7 film (terrain's 4:3 at width 9)
    holds none, and is refused naming the width before anything renders."""
    with pytest.raises(ValueError, match=r"tiles of 8 x 8 pixels, .* renders 9 x 7; give a "
                                         r"larger width \(--width\)"):
        validate(SCENES / 'terrain.xml', width=9)


def test_fields_hidden_by_other_shapes_are_named_as_such(tmp_path):
    """Fields inside a closed null box, whose faces the camera rays meet first: the first
    hits cannot be compared, and the error says why (it had read "neither render sees the
    surface under test")."""
    path = field_scene(tmp_path)
    box = ('<shape type="cube"><transform name="to_world"><scale value="1.5"/></transform>'
           '<bsdf type="null"/></shape>')
    path.write_text(path.read_text().replace('</scene>', box + '</scene>'))
    with pytest.raises(ValueError, match=r"no camera ray of .*field.xml meets a height field "
                                         r"before the other shapes: .*\(inside a box of fog or "
                                         r"glass"):
        validate(path, width=16, passes=2, spp=1)


def test_a_subdivision_whose_meshes_cannot_fit_is_refused_before_rendering(monkeypatch,
                                                                            capsys):
    # NumPy's "Unable to allocate 373. TiB" had named neither the option nor the fix.
    monkeypatch.setattr(mi_heightfield.validate.mi, 'render', None)  # nothing may render
    assert cli.main(['validate', str(SCENES / 'terrain.xml'), '--subdivision', '100000']) == 1
    message = capsys.readouterr().err
    assert re.search(r"--subdivision 100000: the meshes of the fields \([\d,]+ cells\) would "
                     r"have [\d,]+ triangles, about \d+ GiB, beyond half of this machine's "
                     r"\d+ GiB; give --subdivision \d+ or less", message), message
    fits = int(re.search(r'give --subdivision (\d+) or less', message).group(1))
    assert 8 <= fits < 100000
