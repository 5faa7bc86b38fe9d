"""Area lights on height fields: hf_path and hf_volpath against path and volpath on the
tessellated mesh carrying the same light, updates of the light and of the field, validate."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield import load_dict, tensor
from mi_heightfield.cli import main
from mi_heightfield.lights import copied_area_light
from mi_heightfield.scene import SceneGeometry
from mi_heightfield.tessellate import tessellate

from test_integrators import (HEIGHTS, TO_WORLD, assert_agree_within_noise, checkerboard,
                              independent_passes, sensor)
from test_validate import SENSOR, assert_passes

GROUND = {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.5, 0.45, 0.4]}}
GLOW = {'type': 'rgb', 'value': [1.5, 0.8, 0.3]}
#: Glowing spots on a dark ground (an eighth of the texels), which Mitsuba's area light
#: samples by the bitmap's own distribution, and the field's light with it.
SPOTS = np.where(np.random.default_rng(4).random((16, 16, 1)) < 0.125, 4.0, 0.05) * \
    np.array([1.0, 0.5, 0.15])
LAVA = {'type': 'bitmap', 'bitmap': mi.Bitmap(SPOTS.astype(np.float32)), 'raw': True}
CHECKS = checkerboard({'type': 'rgb', 'value': [1.0, 0.6, 0.1]},
                      {'type': 'rgb', 'value': [0.1, 0.05, 0.0]}, (4, 3))
#: A second field beside the first, its own light.
BESIDE = mi.ScalarTransform4f().translate([0.3, 1.6, -0.1]).scale([0.6, 0.5, 0.8])


def light(radiance=None):
    """An area light of ``radiance``; ``None``: Mitsuba's default (D65 of 1 in spectral
    variants)."""
    return {'type': 'area', **({} if radiance is None else {'radiance': radiance})}


def emissive_field(radiance, to_world=TO_WORLD):
    return {'type': 'heightfield', 'data': tensor(HEIGHTS), 'leaf': 'triangles',
            'normals': 'flat', 'to_world': to_world, 'bsdf': GROUND,
            'emitter': light(radiance)}


def emissive_mesh(radiance, to_world=TO_WORLD):
    return tessellate(HEIGHTS, 1.0, to_world, bsdf=mi.load_dict(GROUND),
                      emitter=mi.load_dict(light(radiance)))


def lit_scene(integrator, ground, hide_emitters=False, fog=False, beside=None):
    """``ground`` (a field or its mesh) glowing under a dim sky beside a diffuse ball and a
    small sphere light (three emitters, the field's neither first nor last); ``beside``
    another glowing shape; ``fog`` a cube of fog over part of the ground."""
    scene = {'type': 'scene', 'sensor': sensor('oblique', 48, 36),
             'integrator': {'type': integrator, 'max_depth': 4,
                            'hide_emitters': hide_emitters},
             'bulb': {'type': 'sphere', 'center': [-0.6, 0.5, 0.7], 'radius': 0.1,
                      'emitter': light({'type': 'rgb', 'value': 4.0})},
             'ground': ground,
             'ball': {'type': 'sphere', 'center': [0.2, 0.1, 0.5], 'radius': 0.15,
                      'bsdf': {'type': 'diffuse'}},
             'sky': {'type': 'constant', 'radiance': 0.1}}
    if beside is not None:
        scene['other'] = beside
    if fog:
        scene['fog'] = {'type': 'cube', 'bsdf': {'type': 'null'},
                        'interior': {'type': 'homogeneous', 'sigma_t': 1.5, 'albedo': 0.7},
                        'to_world': mi.ScalarTransform4f().translate([0.1, 0.1, 0.3])
                        .scale([0.5, 0.5, 0.3])}
    return scene


def agree(ours, theirs, **options):
    field_scene = load_dict(lit_scene(ours, **options['field']))
    mesh_scene = mi.load_dict(lit_scene(theirs, **options['mesh']))
    passes = independent_passes(field_scene, 0), independent_passes(mesh_scene, 1000)
    assert passes[1].mean() > 0.003  # the ball, where the camera sees through the ground
    assert_agree_within_noise(*passes)


@pytest.mark.parametrize('ours, theirs, radiance, hide_emitters, fog', [
    ('hf_path', 'path', GLOW, False, False),
    ('hf_path', 'path', LAVA, False, False),  # Mitsuba samples the texture, the field by area
    ('hf_path', 'path', GLOW, True, False),   # the camera sees through the glowing ground
    ('hf_volpath', 'volpath', LAVA, False, True)])
def test_a_glowing_field_renders_as_its_mesh(ours, theirs, radiance, hide_emitters, fog):
    # The field's light had been refused: Mitsuba's area light samples its shape in C++,
    # which would have sampled the field's one degenerate triangle.
    agree(ours, theirs,
          field={'ground': emissive_field(radiance), 'hide_emitters': hide_emitters, 'fog': fog},
          mesh={'ground': emissive_mesh(radiance), 'hide_emitters': hide_emitters, 'fog': fog})


def ground_first(scene):
    """``scene`` (a dict) with its ground first: Mitsuba's loader puts the objects of a
    dict that are made already (the ground's mesh) before the others, and so its light
    first among the emitters, whose order decides which one a sample picks."""
    return {'ground': None, **scene}


@pytest.mark.parametrize('radiance', [GLOW, LAVA], ids=['uniform', 'spots'])
def test_one_pass_samples_the_points_path_samples_on_the_mesh(radiance):
    """At the same seed the field's light samples the points the mesh's light samples (a
    uniform light picks the triangle with the sample's second component, as mi.Mesh): the
    same image, but where float rounding sends a path elsewhere (none of these pixels
    differs by 1e-3 of the largest). By area, the field had picked it with the first
    component, which the scene's choice of an emitter had reused already: 22% of the
    pixels differed, by up to 0.053."""
    ours, theirs = (np.array(mi.render(load(ground_first(lit_scene(kind, ground))), seed=3))
                    for load, kind, ground in [(load_dict, 'hf_path', emissive_field(radiance)),
                                               (mi.load_dict, 'path', emissive_mesh(radiance))])
    differs = np.abs(ours - theirs).max(axis=-1) > 1e-3 * theirs.max()
    assert differs.mean() < 0.01
    assert abs(ours.mean() - theirs.mean()) < 1e-4 * theirs.mean()


def test_two_glowing_fields_light_each_other_as_their_meshes():
    agree('hf_path', 'path',
          field={'ground': emissive_field(GLOW), 'beside': emissive_field(CHECKS, BESIDE)},
          mesh={'ground': emissive_mesh(GLOW), 'beside': emissive_mesh(CHECKS, BESIDE)})


#: Run in a process of its own (a variant is chosen once per process): a field glowing with
#: the default radiance against its mesh, in a spectral variant.
SPECTRAL_DEFAULT_LIGHT = """
import sys
import mitsuba as mi
mi.set_variant('llvm_ad_spectral')
sys.path.insert(0, sys.argv[1])
from test_lights import agree, emissive_field, emissive_mesh
agree('hf_path', 'path', field={'ground': emissive_field(None)},
      mesh={'ground': emissive_mesh(None)})
"""


def test_a_field_glows_with_the_default_radiance_of_a_spectral_variant():
    # The default radiance of the spectral variants is a D65 spectrum, which holds no
    # parameter of its own (only its nested spectrum does): the field's light had not been
    # found among the emitter's parameters ("cannot find the radiance texture"), and
    # every render of the scene failed.
    run = subprocess.run([sys.executable, '-c', SPECTRAL_DEFAULT_LIGHT,
                          str(Path(__file__).parent)], capture_output=True, text=True,
                         timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]


@pytest.mark.parametrize('radiance', ['uniform', 'spots'])
def test_the_light_is_sampled_on_the_field_with_the_density_it_reports(radiance):
    """From points above the field, the lights' samples (the field's among a sphere light
    and the sky) are the points the ray towards them hits, with the density that the
    emission's MIS weight asks for and the radiance seen there; glowing spots are sampled
    where they glow."""
    scene = load_dict(lit_scene('hf_path', emissive_field(GLOW if radiance == 'uniform'
                                                          else LAVA)))
    ground = scene.shapes()[1]  # after 'bulb'
    geometry = SceneGeometry(scene)
    count = 8192
    rng = np.random.default_rng(5)
    ref = dr.zeros(mi.Interaction3f, count)
    ref.p = mi.Point3f(*(rng.uniform([-0.8, -0.8, 0.6], [0.8, 0.8, 1.0], (count, 3)).T))
    sample = mi.Point2f(*rng.random((2, count)))
    ds, weight = geometry.sample_emitter_direction(ref, sample)
    si = geometry.ray_intersect(mi.Ray3f(ref.p, ds.d))
    on_field = np.array(ds.emitter == mi.EmitterPtr(ground.emitter()))
    assert 0.2 < on_field.mean() < 0.4  # a third of the samples: one of three emitters
    # The ray towards a sample hits it, unless the ball or a ridge of the field hides it.
    hit, dist = np.array(si.t), np.array(ds.dist)
    seen = on_field & (np.abs(hit - dist) < 1e-4 * dist) & \
        np.array(si.shape == mi.ShapePtr(ground))
    assert seen.sum() > 0.75 * on_field.sum()
    assert (hit[on_field & ~seen] < dist[on_field & ~seen]).all()
    pdf = geometry.pdf_emitter_direction(ref, mi.DirectionSample3f(scene, si=si, ref=ref))
    # (A point on a cell's diagonal or edge, in float rounding, may fall on the neighbour,
    # whose slope differs: one sample in 2000.)
    same = np.isclose(np.array(pdf)[seen], np.array(ds.pdf)[seen], rtol=2e-3)
    assert same.mean() > 0.998
    emitted = np.array(weight * ds.pdf)[:, seen]
    assert np.isclose(emitted, np.array(ground.emitter().eval(si))[:, seen], rtol=1e-4,
                      atol=1e-6).all(axis=0).mean() > 0.998
    facing = np.array(dr.dot(ds.d, ds.n))[seen] < 0
    assert facing.mean() > 0.8 and (emitted[:, ~facing] == 0).all()
    if radiance == 'spots':
        # 15% of the uv square (an eighth of the texels, filtered bilinearly) glows so.
        assert (emitted[0, facing] > 1).mean() > 0.6
@pytest.mark.parametrize('size', [1e-12, 3e9])
def test_a_uniform_light_is_sampled_by_area_at_any_scale_of_the_scene(size):
    """Its points have the density 1 / area wherever the field lies, as on the field at
    unit scale. The squared norms of the tangents' cross products had overflowed float32
    in the field scaled by 3e9 (every sample's density 0, so that the light was found by
    BSDF samples alone: at the same seed 21% of the pixels of a render differed from
    path's on the mesh) and flushed to zero at 1e-12 (a field of no area)."""
    unit = mi.load_dict(emissive_field(GLOW))
    field = mi.load_dict(emissive_field(GLOW, mi.ScalarTransform4f().scale(size) @ TO_WORLD))
    assert field.surface_area() == pytest.approx(size ** 2 * unit.surface_area(), rel=1e-4,
                                                 abs=0)
    sample = mi.Point2f(*np.random.default_rng(6).random((2, 4096)))
    ps = field.sample_position(0.0, sample)
    density = np.array(ps.pdf) * field.surface_area()
    assert np.isclose(density, 1, rtol=1e-3).mean() > 0.999
    assert np.isclose(np.array(field.pdf_position(ps)) * field.surface_area(), density,
                      rtol=1e-4).mean() > 0.999


def test_the_light_and_the_field_update_in_place():
    """The light's radiance is a parameter of the field; after an update of the radiance,
    or of the heights, the render is that of a scene loaded with the new values."""
    camera_only = {'type': 'hf_path', 'max_depth': 2}
    scene = load_dict({**lit_scene('hf_path', emissive_field(GLOW)), 'integrator': camera_only})
    before = np.array(mi.render(scene, spp=4, seed=2))
    params = mi.traverse(scene)
    params['ground.emitter.radiance.value'] = [3.0, 1.6, 0.6]
    params.update()
    brighter = np.array(mi.render(scene, spp=4, seed=2))
    glowing = brighter[..., :3].mean() - before[..., :3].mean()
    assert glowing > 0.1
    bright_light = {'type': 'rgb', 'value': [3.0, 1.6, 0.6]}
    fresh = load_dict({**lit_scene('hf_path', emissive_field(bright_light)),
                       'integrator': camera_only})
    np.testing.assert_allclose(brighter, np.array(mi.render(fresh, spp=4, seed=2)), atol=1e-5)
    params['ground.data'] = tensor(np.flipud(HEIGHTS) * 0.5)
    params.update()
    flipped = dict(emissive_field(bright_light), data=tensor(np.flipud(HEIGHTS) * 0.5))
    fresh = load_dict({**lit_scene('hf_path', flipped), 'integrator': camera_only})
    np.testing.assert_allclose(np.array(mi.render(scene, spp=4, seed=2)),
                               np.array(mi.render(fresh, spp=4, seed=2)), atol=1e-5)


def test_only_a_glowing_field_has_texture_coordinates():
    """Its radiance texture needs them (see HeightField). On other fields they had added
    their interpolation (18 operations, in Mitsuba's surface interaction of the field's
    mesh) to the kernels of every scene with Embree's shapes."""
    glowing = emissive_field(LAVA)
    dark = {key: value for key, value in glowing.items() if key != 'emitter'}
    assert mi.load_dict(glowing).has_vertex_texcoords()
    assert not mi.load_dict(dark).has_vertex_texcoords()


def test_a_copied_light_shares_the_radiance_texture():
    original = mi.load_dict(light(LAVA))
    copy = copied_area_light(original)
    assert copy is not original
    ours, theirs = mi.traverse(original), mi.traverse(copy)
    assert sorted(ours.keys()) == sorted(theirs.keys())
    assert all(ours.properties[key][2] is theirs.properties[key][2]
               for key in ours.keys() if key.startswith('radiance.'))


GLOWING_SCENE = """<scene version="3.0.0">
    <integrator type="path"><integer name="max_depth" value="3"/></integrator>
    """ + SENSOR + """
    <emitter type="constant"><rgb name="radiance" value="0.2"/></emitter>
    <shape type="heightfield">
        <string name="filename" value="heights.npy"/>
        <bsdf type="diffuse"/>
        <emitter type="area"><rgb name="radiance" value="1.2, 0.6, 0.2"/></emitter>
    </shape>
    <shape type="sphere">
        <point name="center" value="0, 0, 0.5"/><float name="radius" value="0.2"/>
    </shape>
</scene>"""


def test_validate_checks_a_glowing_field_against_its_glowing_mesh(tmp_path, capsys):
    np.save(tmp_path / 'heights.npy', HEIGHTS[:33, :41])
    path = tmp_path / 'glowing.xml'
    path.write_text(GLOWING_SCENE)
    assert_passes(path)
    assert main(['validate', str(path), '--width', '48', '--passes', '8', '--spp', '4',
                 '--perturb', '0.02']) == 1
