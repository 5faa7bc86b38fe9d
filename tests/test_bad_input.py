"""Bad input through every entry point: a clear error naming the parameter, no abort."""

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield import load_dict, load_file, tensor
from mi_heightfield.scene import ShapeGroupError, height_fields
from mi_heightfield.terrain import fbm

from conftest import camera_rays


def write_inputs(folder):
    good = fbm(9, 11, seed=60)
    mi.Bitmap(good).write(str(folder / 'good.exr'))
    nan = good.copy()
    nan[3, 4] = np.nan
    mi.Bitmap(nan).write(str(folder / 'nan.exr'))
    mi.Bitmap(np.dstack([good, good, good])).write(str(folder / 'rgb.exr'))
    np.save(folder / 'strip.npy', np.zeros((1, 9), np.float32))
    np.save(folder / 'dem.npy', np.array([[1, 2], [-32768, 4]], np.int16))
    np.save(folder / 'vast.npy', np.array([[1, 2], [3e300, 4]]))
    (folder / 'corrupt.exr').write_bytes(b'not an exr file at all')
    (folder / 'map.tif').write_bytes(b'II*\x00')
    import tifffile
    tifffile.imwrite(folder / 'tagged.tif', good, extratags=[(42113, 's', 0, 'none', True)])


FILE_CASES = [  # (file name, extra parameters, expected message)
    # By its absolute path (the dict): does not exist; by its name relative to the scene
    # (XML): in none of the resolver's folders, which are named.
    ('missing.exr', {}, r"does not exist|'filename' missing.exr is in none of the folders "
                        r"of Mitsuba's file resolver \(/.*\); give a path relative"),
    ('corrupt.exr', {}, 'corrupt.exr'),
    ('map.tif', {}, 'cannot read .*map.tif'),
    ('tagged.tif', {}, "tagged.tif: its GDAL no-data tag is 'none', not a "
                       "number; give the no-data value with nodata="),
    ('rgb.exr', {}, 'pass channel='),
    ('strip.npy', {}, 'at least 2x2'),
    ('nan.exr', {}, 'NaN'),
    ('dem.npy', {}, 'nodata'),
    ('vast.npy', {}, "1 samples \\(e.g. 3e\\+300\\) lie beyond float32's range"),
    ('dem.npy', {'nodata': -32768.0, 'nodata_fill': 'mean'}, "unknown nodata_fill='mean'"),
]

DICT_CASES = [  # (parameters, expected message)
    ({'data': tensor(np.array([[0, 1], [np.inf, 2]], np.float32))}, 'Inf'),
    ({'data': mi.TensorXf(np.zeros(5, np.float32))}, "shape \\(5,\\)"),
    ({'data': mi.TensorXf(np.zeros((4, 4, 3), np.float32))}, 'shape \\(4, 4, 3\\)'),
    ({'data': tensor(fbm(5, 5)), 'scale': 0.0}, "'scale' must be finite and non-zero"),
    ({'data': tensor(fbm(5, 5)), 'scale': float('nan')}, "'scale' must be finite"),
    ({'data': tensor(fbm(5, 5)), 'colour': 1}, "unknown parameter 'colour'"),
    ({'data': tensor(fbm(5, 5)), 'leaf': 'cones'}, "unknown leaf 'cones'"),
    ({'data': tensor(fbm(5, 5)), 'normals': 'bumpy'}, "unknown normals 'bumpy'"),
    ({'data': tensor(fbm(5, 5)), 'leaf': 'search', 'search_binary_steps': -1},
     "'search_binary_steps' must be an integer from 0 to 32, got -1"),
    ({'data': tensor(fbm(5, 5)), 'leaf': 'search', 'search_linear_steps': 10 ** 9},
     "'search_linear_steps' must be an integer from 1 to 256"),
    ({'data': tensor(fbm(5, 5)), 'search_linear_steps': 2.7},
     "'search_linear_steps' must be an integer"),
    ({'data': tensor(fbm(5, 5)), 'scale': 'two'}, "'scale' must be a number"),
    ({'data': tensor(fbm(5, 5)), 'lod_angle': 'x'}, "'lod_angle' must be a number"),
    ({'data': tensor(fbm(5, 5)), 'scale': 1e-50}, "'scale' = 1e-50 is outside float32"),
    ({'data': tensor(fbm(5, 5)), 'scale': 1e38}, "'scale' = 1e\\+38 is outside float32"),
    ({'data': tensor(fbm(5, 5) * 1e30)}, "heights times 'scale' reach "),
    ({'data': tensor(fbm(5, 5)), 'channel': 'R'}, "'channel' picks a channel of a 'filename'"),
    ({'data': tensor(fbm(5, 5)), 'to_world': mi.ScalarTransform4f().translate([np.nan, 0, 0])},
     "'to_world' must be finite"),
    ({'data': tensor(fbm(5, 5)), 'to_world': mi.ScalarTransform4f().scale([1, 0, 1])},
     "'to_world' must be invertible"),
    ({'data': tensor(fbm(5, 5)), 'to_world': mi.ScalarTransform4f(
        [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0.5, 1]])},
     "'to_world' must be affine, its last row 0, 0, 0, 1, got 0, 0, 0.5, 1"),
    ({'data': tensor(fbm(5, 5)), 'filename': 'x.exr'}, "exactly one of 'filename'"),
    ({}, "exactly one of 'filename'"),
    ({'data': tensor(fbm(5, 5)), 'light': {'type': 'point'}},
     r"nested emitter must be an area light \(type 'area'\), got 'light', a PointLight"),
    # An irradiance meter on the field would measure the one triangle Mitsuba sees.
    ({'data': tensor(fbm(5, 5)), 'meter': {'type': 'irradiancemeter'}},
     "a nested sensor is not supported, got 'meter', a IrradianceMeter: .*attach it to a "
     "'rectangle' or 'disk' placed on or over the field"),
    ({'data': tensor(fbm(5, 5)), 'water': {'type': 'homogeneous'}},
     "nested medium must be named 'interior' .* or 'exterior', got 'water'"),
    ({'data': tensor(fbm(5, 5)), 'texture': {'type': 'checkerboard'}},
     "unknown parameter 'texture'"),
    # Mitsuba's property types, as Mitsuba's own plugins hold them (a string 'false' was
    # read as true; a number as file name reached the file resolver)
    ({'data': tensor(fbm(5, 5)), 'flip_normals': 'false'},
     "'flip_normals' must be a boolean; write <boolean name=\"flip_normals\" value=.*"
     "a Python bool in a dict \\(got the string 'false'\\)"),
    ({'data': tensor(fbm(5, 5)), 'georeference': 'false'}, "'georeference' must be a boolean"),
    ({'filename': 3}, "'filename' must be a string.*got the integer 3"),
    ({'data': tensor(fbm(5, 5)), 'leaf': 2}, "'leaf' must be a string"),
    ({'data': tensor(fbm(5, 5)), 'normals': True}, "'normals' must be a string"),
    ({'data': tensor(fbm(5, 5)), 'nodata': 'none'}, "'nodata' must be a number"),
    ({'data': tensor(fbm(5, 5)), 'nodata_fill': 0}, "'nodata_fill' must be a string"),
    ({'data': tensor(fbm(5, 5)), 'to_world': [1, 0, 0]},
     "'to_world' must be a transform; write <transform name=\"to_world\">"),
]


@pytest.mark.parametrize('name, extra, message', FILE_CASES)
def test_bad_files_through_dict_and_xml(tmp_path, name, extra, message):
    write_inputs(tmp_path)
    path = tmp_path / name
    with pytest.raises(Exception, match=message):
        mi.load_dict({'type': 'heightfield', 'filename': str(path), **extra})
    properties = ''.join(
        f'<{"float" if isinstance(v, float) else "string"} name="{k}" value="{v}"/>'
        for k, v in extra.items())
    xml = (f'<scene version="3.0.0"><shape type="heightfield">'
           f'<string name="filename" value="{name}"/>{properties}</shape></scene>')
    (tmp_path / 'scene.xml').write_text(xml)
    with pytest.raises(Exception, match=message):
        mi.load_file(str(tmp_path / 'scene.xml'))


@pytest.mark.parametrize('params, message', DICT_CASES)
def test_bad_dict_parameters(params, message):
    with pytest.raises(Exception, match=message):
        mi.load_dict({'type': 'heightfield', **params})


@pytest.mark.parametrize('xml_params, message', [
    ('<float name="scale" value="0"/>', "'scale' must be finite and non-zero"),
    ('<string name="leaf" value="cones"/>', "unknown leaf 'cones'"),
    ('<integer name="colour" value="3"/>', "unknown parameter 'colour'"),
    ('<string name="normals" value="bumpy"/>', "unknown normals 'bumpy'"),
    ('<string name="scale" value="two"/>', "'scale' must be a number"),
    ('<rgb name="scale" value="1, 2, 3"/>', "'scale' must be a number"),
    ('<float name="search_linear_steps" value="2.5"/>', "'search_linear_steps' must be an integer"),
    ('<string name="flip_normals" value="false"/>', "'flip_normals' must be a boolean"),
    ('<integer name="georeference" value="0"/>', "'georeference' must be a boolean"),
    ('<float name="leaf" value="1"/>', "'leaf' must be a string.*got the float 1.0"),
    ('<string name="to_world" value="2"/>', "'to_world' must be a transform"),
])
def test_bad_xml_parameters(tmp_path, xml_params, message):
    write_inputs(tmp_path)
    xml = (f'<scene version="3.0.0"><shape type="heightfield">'
           f'<string name="filename" value="good.exr"/>{xml_params}</shape></scene>')
    (tmp_path / 'scene.xml').write_text(xml)
    with pytest.raises(Exception, match=message):
        mi.load_file(str(tmp_path / 'scene.xml'))


def test_numbers_may_be_written_as_integers(tmp_path):
    # As in Mitsuba's plugins, an <integer> is a number: a scale of 2, a no-data value of -1.
    write_inputs(tmp_path)
    xml = ('<scene version="3.0.0"><shape type="heightfield">'
           '<string name="filename" value="good.exr"/><integer name="scale" value="2"/>'
           '<integer name="nodata" value="-1"/><integer name="lod_angle" value="0"/>'
           '</shape></scene>')
    (tmp_path / 'scene.xml').write_text(xml)
    field, = height_fields(mi.load_file(str(tmp_path / 'scene.xml')))
    assert field.scale[0] == 2.0


def test_a_height_field_in_a_shapegroup_is_refused_not_left_invisible(tmp_path):
    # Mitsuba traces a shapegroup's instances with Embree alone: the field rendered nothing.
    message = "heightfield 'field' is inside a shapegroup: Mitsuba traces"
    scene = {'type': 'scene', 'integrator': {'type': 'hf_path'},
             'sensor': {'type': 'perspective', 'film': {'type': 'hdrfilm', 'width': 8,
                                                        'height': 8}},
             'group': {'type': 'shapegroup',
                       'field': {'type': 'heightfield', 'data': tensor(fbm(9, 9))}},
             'inst': {'type': 'instance', 'shapegroup': {'type': 'ref', 'id': 'group'}}}
    with pytest.raises(ShapeGroupError, match=message):
        load_dict(scene)
    with pytest.raises(Exception) as failure:  # Mitsuba's own loader: the integrator refuses
        mi.render(mi.load_dict(scene), spp=1)
    assert isinstance(failure.value.__cause__, ShapeGroupError)  # (Dr.Jit wraps it)
    write_inputs(tmp_path)
    (tmp_path / 'scene.xml').write_text(
        '<scene version="3.0.0"><shape type="shapegroup" id="group">'
        '<shape type="heightfield" id="field"><string name="filename" value="good.exr"/>'
        '</shape></shape><shape type="instance"><ref id="group"/></shape></scene>')
    with pytest.raises(ShapeGroupError, match=message):
        load_file(tmp_path / 'scene.xml')


def test_a_height_field_in_the_scene_and_in_a_shapegroup_is_refused(tmp_path):
    """A field of the scene that a shapegroup names again by a <ref> (or holds as the same
    object): ``mi.traverse`` visits it once, where the scene holds it, and the check had
    passed it; the field showed once and its instances nowhere."""
    write_inputs(tmp_path)
    (tmp_path / 'scene.xml').write_text(
        '<scene version="3.0.0"><shape type="heightfield" id="field">'
        '<string name="filename" value="good.exr"/></shape>'
        '<shape type="shapegroup" id="group"><ref id="field"/></shape>'
        '<shape type="instance"><ref id="group"/>'
        '<transform name="to_world"><translate x="3"/></transform></shape></scene>')
    message = "heightfield '{}' is inside a shapegroup: .* take the field out of the shapegroup"
    with pytest.raises(ShapeGroupError, match=message.format('field')):
        load_file(tmp_path / 'scene.xml')
    field = mi.load_dict({'type': 'heightfield', 'data': tensor(fbm(9, 9))})
    with pytest.raises(ShapeGroupError, match=message.format('placed')):
        load_dict({'type': 'scene', 'placed': field,
                   'group': {'type': 'shapegroup', 'placed': field},
                   'inst': {'type': 'instance', 'shapegroup': {'type': 'ref', 'id': 'group'}}})


TRAVERSE_CASES = [  # (key, value, expected message)
    ('data', tensor(np.full((9, 11), np.nan, np.float32)), 'NaN or Inf'),
    ('data', mi.TensorXf(np.zeros(99, np.float32)), 'at least 2x2'),
    ('data', tensor(np.zeros((1, 11), np.float32)), 'at least 2x2'),
    ('scale', mi.Float(0.0), "'scale' must be finite and non-zero"),
    ('scale', mi.Float(float('inf')), "'scale' must be finite"),
    ('to_world', mi.ScalarTransform4f().scale([1, 0, 1]), "'to_world' must be invertible"),
    ('to_world', mi.ScalarProjectiveTransform4f.perspective(60, 0.1, 10),
     "'to_world' must be affine"),
    ('data', tensor(fbm(9, 11, seed=62) * 1e20), "heights times 'scale' reach"),
    ('scale', mi.Float(1e-40), "outside float32's usable range"),
    ('scale', mi.Float(), "'scale' must hold one value, got 0"),
    ('scale', mi.Float([3.0, -1.0]), "'scale' must hold one value, got 2"),
]


@pytest.mark.parametrize('key, value, message', TRAVERSE_CASES)
def test_bad_updates_are_rolled_back_and_the_field_still_renders(key, value, message):
    heights = fbm(9, 11, seed=61)
    scene = mi.load_dict({'type': 'scene', 'field': {'type': 'heightfield',
                                                      'data': tensor(heights)}})
    (field,) = height_fields(scene)
    ray = camera_rays([1.5, -1.5, 1.2], [0, 0, 0], 32)
    before = field.trace(ray).t.numpy()
    params = mi.traverse(scene)
    params[f'field.{key}'] = value
    with pytest.raises(Exception, match=message):
        params.update()
    np.testing.assert_array_equal(field.trace(ray).t.numpy(), before)
    np.testing.assert_array_equal(np.array(field.data), heights)
    assert float(field.scale[0]) == 1.0
    # And a good update after a bad one works.
    params = mi.traverse(scene)
    params['field.scale'] = mi.Float(2.0)
    params.update()
    assert float(field.scale[0]) == 2.0


@pytest.mark.parametrize('array', [np.zeros((3, 3), bool), np.zeros((3, 3), complex),
                                   np.full((3, 3), 'x', object)])
def test_tensor_takes_only_numbers(array):
    with pytest.raises(ValueError, match=f"heights must be integer or float numbers, got an "
                                         f"array of {array.dtype}"):
        tensor(array)


def test_a_none_value_in_a_scene_dict_is_named_not_a_crash():
    """Mitsuba's own load_dict crashes the process on a None value; ours names it."""
    scene = {'type': 'scene', 'terrain': {'type': 'heightfield', 'data': tensor(fbm(5, 5)),
                                          'normals': None}}
    with pytest.raises(ValueError, match="'terrain.normals' is None; leave the key out"):
        load_dict(scene)
