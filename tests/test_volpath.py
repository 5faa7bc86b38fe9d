"""hf_volpath: participating media with height fields, against Mitsuba's volpath on meshes.

Every cross-check renders the fields (``triangles`` leaf, flat normals) with ``hf_volpath``
and the same fields tessellated into meshes carrying the same BSDF and medium objects
with Mitsuba's ``volpath``, and compares 8 x 8-pixel tile means as z-scores against the
noise of independent passes (:func:`mi_heightfield.agreement.noise_agreement`).
"""

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield import load_dict, load_file, tensor
from mi_heightfield.agreement import noise_agreement
from mi_heightfield.integrators.hf_volpath import HeightFieldVolPathIntegrator
from mi_heightfield.integrators.render import WAVEFRONT_LIMIT
from mi_heightfield.scene import SceneFeatures, scene_media
from mi_heightfield.terrain import fbm
from mi_heightfield.tessellate import tessellate

from conftest import logged_warnings
from test_integrators import checkerboard, independent_passes, render_kernel

TERRAIN = fbm(33, 33, seed=3, amplitude=0.3)   # heights 0 .. 0.3 over [-1, 1]^2
WAVES = 0.2 * TERRAIN + 0.1                     # water surface, 0.1 .. 0.16


def basin(heights):
    """The terrain lowered by 0.3 inside, rising to 0.2 .. 0.5 at the border: a floor whose
    rim stands above the waves, so the water (the waves' interior) is closed and no ray
    travels through it beyond the scene."""
    rows, cols = heights.shape
    y, x = np.meshgrid(np.linspace(-1, 1, rows), np.linspace(-1, 1, cols), indexing='ij')
    rim = np.clip((np.maximum(abs(x), abs(y)) - 0.75) / 0.2, 0, 1) ** 2
    return (heights - 0.3 + 0.5 * rim).astype(np.float32)


FLOOR = basin(TERRAIN)                          # -0.3 .. 0 inside, under the waves
TO_WORLD = mi.ScalarTransform4f().rotate([0, 0, 1], 10).scale([1.2, 0.9, 1])
DIELECTRIC = {'type': 'dielectric', 'int_ior': 1.33}
DIFFUSE = {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.55, 0.5, 0.4]}}
NULL = {'type': 'null'}
# Oblique view from above, and a camera under the water surface looking across it.
ABOVE = ([1.6, -1.9, 1.2], [0, 0, 0.1])
UNDERWATER = ([0.4, -0.5, 0.05], [-0.6, 0.7, 0.25])


def water(extinction_scale=1.0, albedo=(0.5, 0.7, 0.9), g=0.3):
    """Water that absorbs red most and scatters (rgb sigma_t 2, 1, 0.5 per unit) with
    ``albedo`` (rgb) and a Henyey-Greenstein phase function of mean cosine ``g``."""
    return mi.load_dict({'type': 'homogeneous', 'scale': 2.0 * extinction_scale,
                         'sigma_t': {'type': 'rgb', 'value': [1.0, 0.5, 0.25]},
                         'albedo': {'type': 'rgb', 'value': list(albedo)},
                         'phase': {'type': 'hg', 'g': g}})


def fog():
    return mi.load_dict({'type': 'homogeneous', 'sigma_t': 0.8, 'albedo': 0.9})


def sensor(view, width=64, height=48, medium=None):
    origin, target = view
    result = {'type': 'perspective', 'fov': 50,
              'to_world': mi.ScalarTransform4f().look_at(origin=origin, target=target,
                                                         up=[0, 0, 1]),
              'film': {'type': 'hdrfilm', 'width': width, 'height': height,
                       'rfilter': {'type': 'box'}}}
    return result if medium is None else {**result, 'medium': medium}


def lights():
    return {'sun': {'type': 'directional', 'direction': [-0.5, 0.6, -0.6], 'irradiance': 3.0},
            'sky': {'type': 'constant', 'radiance': 0.4}}


def field(heights, bsdf, **media):
    return {'type': 'heightfield', 'data': tensor(heights), 'leaf': 'triangles',
            'normals': 'flat', 'to_world': TO_WORLD, 'bsdf': bsdf, **media}


def mesh(heights, bsdf, **media):
    return tessellate(heights, 1.0, TO_WORLD, bsdf=mi.load_dict(bsdf), **media)


def render_pair(common, shapes, max_depth=8, hide_emitters=False, rr_depth=5, **mesh_media):
    """``hf_volpath`` on the fields and ``volpath`` on their meshes: independent passes.

    ``shapes``: name -> (heights, bsdf dict, media dict); ``mesh_media`` replaces the
    media of the mesh called by the key (the failing variants)."""
    integrator = {'max_depth': max_depth, 'hide_emitters': hide_emitters, 'rr_depth': rr_depth}
    ours = load_dict({**common, 'integrator': {'type': 'hf_volpath', **integrator},
                      **{name: field(heights, bsdf, **media)
                         for name, (heights, bsdf, media) in shapes.items()}})
    theirs = mi.load_dict({**common, 'integrator': {'type': 'volpath', **integrator},
                           **{name: mesh(heights, bsdf, **mesh_media.get(name, media))
                              for name, (heights, bsdf, media) in shapes.items()}})
    passes = (independent_passes(ours, 0, passes=16, spp=16),
              independent_passes(theirs, 1000, passes=16, spp=16))
    assert all(np.isfinite(p).all() for p in passes)
    return passes


def water_scene(**mesh_media):
    """(a): water that absorbs and scatters under a dielectric wave surface, over a floor."""
    medium = water()
    common = {'type': 'scene', 'sensor': sensor(ABOVE), **lights()}
    shapes = {'waves': (WAVES, DIELECTRIC, {'interior': medium}), 'floor': (FLOOR, DIFFUSE, {})}
    return render_pair(common, shapes, **mesh_media)


def test_single_scattering_in_an_unbounded_medium_matches_quadrature():
    """A camera in an unbounded medium (rgb extinction) lit by a directional sun, single
    scattering only: the image equals the integral along the camera ray of
    sigma_s exp(-sigma_t t) p exp(-sigma_t l(t)) E, where l(t) = 2 max(r, |p(t) - c|) is
    the length of the shadow ray to the sun's sample point (Mitsuba's directional
    emitter: twice the scene's bounding radius r about c, or the point's distance)."""
    medium = mi.load_dict({'type': 'homogeneous', 'scale': 2.0, 'albedo': {
        'type': 'rgb', 'value': [0.5, 0.7, 0.9]}, 'sigma_t': {'type': 'rgb',
                                                             'value': [1.0, 0.5, 0.25]}})
    origin = np.array([0.0, 0.0, 5.0])
    scene = load_dict({'type': 'scene', 'ball': {'type': 'sphere', 'radius': 0.1},
                       'integrator': {'type': 'hf_volpath', 'max_depth': 2},
                       'sensor': {**sensor((origin, origin + [1, 0, 0]), 4, 4, medium),
                                  'fov': 0.5},
                       'sun': {'type': 'directional', 'direction': [0, 0, -1]}})
    image = np.array(mi.render(scene, spp=8192, seed=2))[..., :3].mean(axis=(0, 1))
    sphere = scene.bbox().bounding_sphere()
    t = np.linspace(0, 80, 400001)[:, None]
    shadow = 2 * np.maximum(sphere.radius, np.linalg.norm(origin + t * [1, 0, 0] -
                                                          np.array(sphere.center), axis=1))
    sigma_t, albedo = np.array([2.0, 1.0, 0.5]), np.array([0.5, 0.7, 0.9])
    integrand = albedo * sigma_t * np.exp(-sigma_t * (t + shadow[:, None])) / (4 * np.pi)
    expected = np.trapezoid(integrand, t[:, 0], axis=0)
    np.testing.assert_allclose(image, expected, rtol=0.03)


def test_water_under_a_wave_surface_matches_volpath():
    agreement = noise_agreement(*water_scene())
    assert agreement.within_noise(), agreement


def test_a_wrong_extinction_fails_the_check():
    """The same scene with the mesh's water 30% denser: the check must see it."""
    agreement = noise_agreement(*water_scene(waves={'interior': water(1.3)}))
    assert not agreement.within_noise(), agreement
    assert agreement.max_z > 6 and abs(agreement.overall_z) > 4


def test_fog_over_terrain_under_sunsky_matches_volpath():
    """(b): the terrain's exterior is fog, bounded by a null cube (the fog's interior);
    the camera outside, sun and sky of Mitsuba's sunsky. Shadow rays cross the cube."""
    medium = fog()
    box = {'type': 'cube', 'bsdf': NULL, 'interior': medium,
           'to_world': mi.ScalarTransform4f().translate([0, 0, 0.2]).scale([1.3, 1.3, 0.45])}
    sky = {'type': 'sunsky', 'sun_direction': [-0.5, 0.6, 0.6], 'turbidity': 3.0,
           'sun_scale': 0.5, 'sky_scale': 0.5}
    common = {'type': 'scene', 'sensor': sensor(ABOVE), 'sky': sky, 'box': box}
    agreement = noise_agreement(*render_pair(
        common, {'terrain': (TERRAIN, DIFFUSE, {'exterior': medium})}, max_depth=6))
    assert agreement.within_noise(), agreement


def test_a_camera_in_the_water_matches_volpath():
    """(c): the sensor's medium is the water: the floor, and the wave surface from below
    (Snell's window, total internal reflection)."""
    medium = water()
    common = {'type': 'scene', 'sensor': sensor(UNDERWATER, medium=medium), **lights()}
    shapes = {'waves': (WAVES, DIELECTRIC, {'interior': medium}), 'floor': (FLOOR, DIFFUSE, {})}
    agreement = noise_agreement(*render_pair(common, shapes))
    assert agreement.within_noise(), agreement


@pytest.mark.parametrize('medium', ['fog', 'smoke'])
def test_a_camera_in_a_medium_given_to_render_matches_volpath(medium):
    """A sensor passed to ``mi.render``, not one of the scene's, in a medium of its own (a
    homogeneous one, and a grid's, whose null collisions the scene's media alone would not
    call for): the terrain through it, as volpath renders it. hf_volpath had decided on the
    scene's sensors alone and traced hf_path's kernel, without the medium."""
    medium = fog() if medium == 'fog' else smoke(
        np.random.default_rng(7).uniform(0, 4, (4, 4, 4, 1)).astype(np.float32), 1.0,
        mi.ScalarTransform4f().translate([-2, -2.5, -0.5]).scale([4, 4, 2]))
    camera = mi.load_dict(sensor(ABOVE, medium=medium))
    common = {'type': 'scene', 'sensor': sensor(ABOVE), **lights()}
    ours = load_dict({**common, 'integrator': {'type': 'hf_volpath'},
                      'terrain': field(TERRAIN, DIFFUSE)})
    theirs = mi.load_dict({**common, 'integrator': {'type': 'volpath'},
                           'terrain': mesh(TERRAIN, DIFFUSE)})
    passes = [np.stack([np.array(mi.render(scene, sensor=camera, spp=16,
                                           seed=seed + k))[..., :3] for k in range(8)])
              for scene, seed in ((ours, 0), (theirs, 1000))]
    agreement = noise_agreement(*passes)
    assert agreement.within_noise(), agreement


def smoke(density, scale, to_world=mi.ScalarTransform4f().translate([-0.5, -0.5, 0.1])
          .scale([1, 1, 0.5])):
    """A heterogeneous medium of albedo 0.8, its extinction ``scale`` times the grid
    ``density`` (its last axis: 1 channel, or 3 of rgb) placed by ``to_world``."""
    grid = {'type': 'gridvolume', 'grid': mi.VolumeGrid(density), 'to_world': to_world}
    return mi.load_dict({'type': 'heterogeneous', 'scale': scale, 'albedo': 0.8,
                         'sigma_t': grid})


def smoke_box(density, scale):
    """A null cube over the terrain holding :func:`smoke` of ``density`` and ``scale``."""
    return {'type': 'cube', 'bsdf': NULL, 'interior': smoke(density, scale),
            'to_world': mi.ScalarTransform4f().translate([0, 0, 0.35]).scale([0.5, 0.5, 0.25])}


def test_index_matched_water_scattering_backwards_matches_volpath():
    """The waves as the index-matched (null) boundary of water that scatters nearly all it
    meets (albedo 0.99) backwards (Henyey-Greenstein g = -0.7): shadow rays from the water
    cross the wave field to the sun and sky."""
    medium = water(albedo=(0.99, 0.99, 0.99), g=-0.7)
    common = {'type': 'scene', 'sensor': sensor(ABOVE), **lights()}
    shapes = {'waves': (WAVES, NULL, {'interior': medium}), 'floor': (FLOOR, DIFFUSE, {})}
    agreement = noise_agreement(*render_pair(common, shapes))
    assert agreement.within_noise(), agreement


def test_nested_media_and_a_mask_in_the_water_match_volpath():
    """Under index-matched waves, a ball of ink (a null sphere, its own medium inside, the
    water outside) and a ``mask`` of checkerboard opacity in the water: shadow rays cross
    up to four boundaries; crossings of the null surfaces and of the mask's transparent
    part do not count towards ``max_depth`` 3, and Russian roulette starts after the first
    bounce."""
    medium = water()
    ink = mi.load_dict({'type': 'homogeneous', 'scale': 8.0, 'albedo': 0.9,
                        'sigma_t': {'type': 'rgb', 'value': [0.4, 1.0, 0.1]}})
    ball = {'type': 'sphere', 'center': [0.1, 0.1, -0.05], 'radius': 0.12, 'bsdf': NULL,
            'interior': ink, 'exterior': medium}
    sheet = {'type': 'rectangle', 'bsdf': {'type': 'mask', 'bsdf': DIFFUSE,
                                           'opacity': checkerboard(0.1, 0.9, (4, 4))},
             'to_world': mi.ScalarTransform4f().translate([-0.2, -0.1, -0.03])
             .rotate([1, 0, 0], 70).scale(0.3)}
    common = {'type': 'scene', 'sensor': sensor(ABOVE), **lights(), 'ball': ball,
              'sheet': sheet}
    shapes = {'waves': (WAVES, NULL, {'interior': medium}), 'floor': (FLOOR, DIFFUSE, {})}
    agreement = noise_agreement(*render_pair(common, shapes, max_depth=3, rr_depth=1))
    assert agreement.within_noise(), agreement


def test_hidden_lights_in_the_water_match_volpath():
    """A camera in the water under index-matched waves sees a sphere light and a rectangle
    light in it, with ``hide_emitters``: in a medium its rays stop at the lights' shapes,
    shaded as their BSDFs, and the lights' light reaches the rest through the water, as
    the sky's does through the waves."""
    medium = water()
    bulb = {'type': 'sphere', 'center': [0.1, 0.15, -0.08], 'radius': 0.1,
            'emitter': {'type': 'area', 'radiance': {'type': 'rgb', 'value': [4, 3, 2]}}}
    panel = {'type': 'rectangle', 'emitter': {'type': 'area', 'radiance': 3.0},
             'to_world': mi.ScalarTransform4f().translate([-0.2, 0.1, 0.0])
             .rotate([1, 0, 0], 60).scale(0.15)}
    camera = sensor(([0.4, -0.5, 0.0], [0.0, 0.1, -0.05]), medium=medium)
    common = {'type': 'scene', 'sensor': camera, 'sky': {'type': 'constant', 'radiance': 0.3},
              'bulb': bulb, 'panel': panel}
    shapes = {'waves': (WAVES, NULL, {'interior': medium}), 'floor': (FLOOR, DIFFUSE, {})}
    agreement = noise_agreement(*render_pair(common, shapes, max_depth=-1, hide_emitters=True))
    assert agreement.within_noise(), agreement


@pytest.mark.parametrize('max_depth, hide_emitters', [(2, False), (-1, True)])
def test_a_mask_without_media_renders_as_with_volpath(max_depth, hide_emitters):
    """Waves of checkerboard opacity (a ``mask``, its transparent part a null lobe) over
    the floor, and no medium: volpath's shadow rays pass the mask's null transmission,
    its depth does not count the crossings, and with ``hide_emitters`` the sky stays
    hidden through the mask. hf_volpath had rendered every scene without media with
    hf_path's kernel, which, as path, blocks those shadow rays and counts the crossings:
    9% and 12% darker than volpath (overall z -12.6 and -12.0)."""
    mask = {'type': 'mask', 'opacity': checkerboard(0.1, 0.9, (6, 4)), 'bsdf': DIFFUSE}
    common = {'type': 'scene', 'sensor': sensor(ABOVE), **lights()}
    shapes = {'waves': (WAVES, mask, {}), 'floor': (FLOOR, DIFFUSE, {})}
    agreement = noise_agreement(*render_pair(common, shapes, max_depth, hide_emitters))
    assert agreement.within_noise(), agreement


@pytest.mark.parametrize('channels', [(1.0,), (1.0, 0.5, 0.0)], ids=['grey', 'no blue'])
def test_a_heterogeneous_medium_matches_volpath(channels):
    """A density grid in a null cube over the terrain: delta tracking for the path, ratio
    tracking and null-surface crossings for shadow rays. In rgb without blue extinction a
    path that samples its distances in blue meets only null collisions, where red and
    green would scatter: delta tracking tells real collisions from null ones with the mean
    over the channels of sigma_t / majorant, as volpath does; with the path's own
    channel's ratio no blue path ever scattered, and the smoke lost a third of its red and
    green in-scattering (the image 4% darker in red, overall z -10.5)."""
    grey = np.random.default_rng(5).uniform(0, 1, (6, 6, 6, 1)).astype(np.float32)
    density = grey * np.array(channels, np.float32)
    common = {'type': 'scene', 'sensor': sensor(ABOVE), **lights(),
              'box': smoke_box(density, 3.0)}
    agreement = noise_agreement(*render_pair(common, {'terrain': (TERRAIN, DIFFUSE, {})},
                                             max_depth=6))
    assert agreement.within_noise(), agreement


@pytest.mark.parametrize('kind', ['fog', 'mask'])
def test_the_shapes_of_a_shapegroup_are_seen_as_volpath_sees_them(kind):
    """An ``instance`` of a ``shapegroup`` that holds a cube of fog (a null cube and its
    interior), or a cube under a ``mask``, over the terrain: ``scene.shapes()`` lists the
    instance, not the cube, whose medium and null lobe volpath meets through it. Judged by
    the scene's own shapes, hf_volpath had rendered the fog as absent and the mask with
    hf_path's kernel: 7.6% and 3.2% darker than volpath (overall z -13.4 and -11.1)."""
    surfaces = {'fog': {'bsdf': NULL, 'interior': fog()},
                'mask': {'bsdf': {'type': 'mask', 'opacity': 0.3, 'bsdf': DIFFUSE}}}
    cube = {'type': 'cube', 'to_world': mi.ScalarTransform4f().scale([0.4, 0.4, 0.3]),
            **surfaces[kind]}
    common = {'type': 'scene', 'sensor': sensor(ABOVE), **lights(),
              'group': {'type': 'shapegroup', 'cube': cube},
              'placed': {'type': 'instance', 'shapegroup': {'type': 'ref', 'id': 'group'},
                         'to_world': mi.ScalarTransform4f().translate([0, 0, 0.4])}}
    agreement = noise_agreement(*render_pair(common, {'terrain': (TERRAIN, DIFFUSE, {})},
                                             max_depth=4))
    assert agreement.within_noise(), agreement


def test_smoke_under_the_wave_field_matches_volpath():
    """Smoke of an rgb density grid fills the basin under index-matched waves, the camera
    in it: rays leave and enter the heterogeneous medium through the field, shadow rays
    are ratio-tracked through the smoke and cross the field."""
    density = np.random.default_rng(6).uniform(0, 1, (8, 8, 4, 3)).astype(np.float32)
    medium = smoke(density, 3.0, mi.ScalarTransform4f().translate([-1.3, -1.3, -0.35])
                   .scale([2.6, 2.6, 0.55]))
    common = {'type': 'scene', 'sensor': sensor(UNDERWATER, medium=medium), **lights()}
    shapes = {'waves': (WAVES, NULL, {'interior': medium}), 'floor': (FLOOR, DIFFUSE, {})}
    agreement = noise_agreement(*render_pair(common, shapes, max_depth=6))
    assert agreement.within_noise(), agreement


def test_a_dense_cloud_needs_more_null_collisions_than_surface_crossings():
    """A cloud of majorant 4000 per unit, mostly thin (a dense core in one voxel): about
    2000 null collisions per ray across it. Stopped after 1024 null events, as crossings
    of null surfaces are, its shadow rays had been dark (6% darker on average)."""
    peak = 4000.0
    density = np.full((8, 8, 8, 1), 1 / peak, np.float32)
    density[4, 4, 4] = 1
    common = {'type': 'scene', 'sensor': sensor(ABOVE, 24, 16), **lights(),
              'box': smoke_box(density, peak)}
    agreement = noise_agreement(*render_pair(common, {'terrain': (TERRAIN, DIFFUSE, {})},
                                             max_depth=2))
    assert agreement.within_noise(), agreement


def scene_of(medium=None, **extra):
    """A small scene: terrain under sun and sky, ``medium`` (if any) as its exterior."""
    media = {} if medium is None else {'exterior': medium}
    return load_dict({'type': 'scene', 'sensor': sensor(ABOVE, 32, 24), **lights(),
                      'integrator': {'type': 'hf_volpath', 'max_depth': 5},
                      'terrain': field(TERRAIN, DIFFUSE, **media), **extra})


def test_without_media_hf_volpath_renders_what_hf_path_renders():
    scene = scene_of()
    volumetric = np.array(mi.render(scene, spp=16, seed=3))
    path = np.array(mi.render(scene, integrator=mi.load_dict({'type': 'hf_path',
                                                              'max_depth': 5}),
                              spp=16, seed=3))
    assert volumetric.mean() > 0.05
    np.testing.assert_array_equal(volumetric, path)


@pytest.mark.parametrize('medium', [None, 'fog'])
def test_max_depth_0_sees_the_environment_as_volpath_does(medium):
    """With ``max_depth`` 0 ``volpath`` traces nothing and returns no light, but its samples
    have seen a visible environment (alpha 1; ``path`` counts none as seen): hf_volpath
    had returned hf_path's alpha 0."""
    exterior = {} if medium is None else {'exterior': fog()}
    view = sensor(ABOVE, 16, 12)
    view['film']['pixel_format'] = 'rgba'
    for hide_emitters in (False, True):
        integrator = {'max_depth': 0, 'hide_emitters': hide_emitters}
        images = [np.array(mi.render(load({'type': 'scene', 'sensor': view, **lights(),
                                           'integrator': {'type': kind, **integrator},
                                           'terrain': shape}), spp=4))
                  for load, kind, shape in [
                      (load_dict, 'hf_volpath', field(TERRAIN, DIFFUSE, **exterior)),
                      (mi.load_dict, 'volpath', mesh(TERRAIN, DIFFUSE, **exterior))]]
        np.testing.assert_array_equal(*images)
        assert (images[0][..., :3] == 0).all()
        assert (images[0][..., 3] == (0 if hide_emitters else 1)).all()


def test_passes_are_bounded_only_where_paths_are_packed():
    """A pass of packed paths keeps state per sample, so ``hf_path`` bounds it
    (``PACKED_WAVEFRONT`` samples); paths traced in one loop (media in ``hf_volpath``,
    ``compaction`` off, a sampler that cannot be packed) are bounded by the render loop
    alone."""
    independent, stratified = (mi.load_dict({'type': kind, 'sample_count': 4})
                               for kind in ('independent', 'stratified'))
    plain, foggy = scene_of(), scene_of(fog())
    volpath = foggy.integrator()
    unpacked = mi.load_dict({'type': 'hf_path', 'compaction': False})
    packed = HeightFieldVolPathIntegrator.PACKED_WAVEFRONT
    assert volpath.wavefront(plain, independent) == packed
    assert volpath.wavefront(foggy, independent) == WAVEFRONT_LIMIT
    assert plain.integrator().wavefront(plain, stratified) == WAVEFRONT_LIMIT
    assert unpacked.wavefront(plain, independent) == WAVEFRONT_LIMIT
    assert packed < WAVEFRONT_LIMIT


def test_the_kernel_compiles_only_what_the_media_call_for():
    smoke = {'type': 'heterogeneous', 'sigma_t': {'type': 'gridvolume', 'grid': mi.VolumeGrid(
        np.full((2, 2, 2, 1), 0.5, np.float32))}}
    scenes = {'none': scene_of(), 'homogeneous': scene_of(fog()),
              'heterogeneous': scene_of(mi.load_dict(smoke))}
    features = {name: scene.integrator().geometry(scene).features
                for name, scene in scenes.items()}
    assert features['none'] == SceneFeatures(embree=False, emitters=True)
    assert features['homogeneous'].media and not features['homogeneous'].heterogeneous_media
    assert features['heterogeneous'].heterogeneous_media
    kernels = {name: render_kernel(scene) for name, scene in scenes.items()}
    path = render_kernel(scenes['none'], mi.load_dict({'type': 'hf_path', 'max_depth': 5}))
    assert kernels['none']['hash'] == path['hash']
    assert len({kernel['hash'] for kernel in kernels.values()}) == 3
    counts = {name: kernel['operation_count'] for name, kernel in kernels.items()}
    assert counts['none'] < counts['homogeneous'] < counts['heterogeneous']


@pytest.mark.parametrize('flip_normals, mirror', [(False, False), (True, False),
                                                  (False, True), (True, True)])
def test_target_medium_is_the_meshes(flip_normals, mirror):
    """Rays from above and from below, continued both ways: the field's target medium
    equals that of its mesh with the same normals (the same medium objects)."""
    inside, outside = water(), fog()
    # A mirror turns the geometric normal down, on the mesh as on the field.
    to_world = (mi.ScalarTransform4f().scale([1, -1, 1]) if mirror else
                mi.ScalarTransform4f()) @ TO_WORLD
    shape = mi.load_dict({**field(TERRAIN, DIFFUSE, interior=inside, exterior=outside),
                          'to_world': to_world, 'flip_normals': flip_normals})
    reference = tessellate(TERRAIN, 1.0, to_world, flip_normals=flip_normals, interior=inside,
                           exterior=outside)
    rng = np.random.default_rng(9)
    count = 512
    xy = rng.uniform(-0.8, 0.8, (2, count))
    above = rng.uniform(0, 1, count) < 0.5
    origin = np.vstack([xy, np.where(above, 1.0, -1.0)])
    ray = mi.Ray3f(mi.Point3f(origin.astype(np.float32)),
                   mi.Vector3f(0, 0, np.where(above, -1.0, 1.0).astype(np.float32)))
    scene = mi.load_dict({'type': 'scene', 'mesh': reference})
    si_field = shape.compute_surface_interaction(ray, shape.ray_intersect_preliminary(ray))
    si_mesh = scene.ray_intersect(ray)
    assert dr.all(si_field.is_valid() & si_mesh.is_valid())[0]

    def medium_ids(si, d):
        return dr.reinterpret_array(mi.UInt32, si.target_medium(d)).numpy()
    for direction in (ray.d, -ray.d):
        np.testing.assert_array_equal(medium_ids(si_field, direction),
                                      medium_ids(si_mesh, direction))
    # Interior is the side opposite the normal: below the surface unless flipped.
    downwards = medium_ids(si_field, mi.Vector3f(0, 0, -1))
    expected = mi.MediumPtr(outside if flip_normals != mirror else inside)
    assert (downwards == dr.reinterpret_array(mi.UInt32, expected).numpy()[0]).all()


def test_hf_path_warns_once_that_it_ignores_media():
    scene = scene_of(fog())
    path = mi.load_dict({'type': 'hf_path', 'max_depth': 3})
    with logged_warnings() as warnings:
        for seed in range(3):
            mi.render(scene, integrator=path, spp=1, seed=seed)
        mi.render(scene, spp=1)  # hf_volpath renders them: no warning
    assert len(warnings) == 1
    assert "hf_path ignores participating media" in warnings[0]
    assert "shape 'terrain' (exterior)" in warnings[0]
    assert "hf_volpath" in warnings[0]


def test_media_of_shapes_and_sensors_without_an_id_are_named_so():
    # An XML shape or sensor without an id has an empty one: the warning had read "shape ''".
    scene = mi.load_string('''<scene version="3.0.0">
        <sensor type="perspective"><medium type="homogeneous"/></sensor>
        <shape type="sphere"><medium type="homogeneous" name="interior"/></shape>
        <shape type="sphere" id="ball"><medium type="homogeneous" name="exterior"/></shape>
    </scene>''')
    assert sorted(place for place, _ in scene_media(scene)) == [
        'a sensor without an id', 'a shape without an id (interior)', "shape 'ball' (exterior)"]


def test_volpath_is_switched_to_hf_volpath(tmp_path):
    base = {'type': 'scene', 'sensor': sensor(ABOVE, 16, 12),
            'terrain': field(TERRAIN, DIFFUSE, exterior=fog())}
    scene = load_dict({**base, 'integrator': {'type': 'volpath', 'max_depth': 7,
                                              'rr_depth': 3, 'hide_emitters': True}})
    integrator = scene.integrator()
    assert isinstance(integrator, HeightFieldVolPathIntegrator)
    assert (integrator.max_depth[0], integrator.rr_depth[0], integrator.hide_emitters) == \
        (7, 3, True)
    np.save(tmp_path / 'terrain.npy', TERRAIN)
    (tmp_path / 'fog.xml').write_text("""<scene version="3.0.0">
        <integrator type="volpath"><integer name="max_depth" value="4"/></integrator>
        <sensor type="perspective"><film type="hdrfilm"><integer name="width" value="8"/>
            <integer name="height" value="6"/></film></sensor>
        <shape type="heightfield"><string name="filename" value="terrain.npy"/>
            <medium type="homogeneous" name="exterior"><float name="sigma_t" value="0.5"/>
            </medium></shape>
    </scene>""")
    loaded = load_file(tmp_path / 'fog.xml')
    assert isinstance(loaded.integrator(), HeightFieldVolPathIntegrator)
    assert loaded.integrator().max_depth[0] == 4
    assert np.isfinite(np.array(mi.render(loaded, spp=2))).all()


def test_media_parameters_are_traversed_and_update_the_render():
    scene = scene_of(fog())
    params = mi.traverse(scene)
    key = 'terrain.exterior_medium.sigma_t.value.value'
    assert key in params

    def terrain_mean():  # the lower half of the frame sees the terrain
        return np.array(mi.render(scene, spp=32, seed=1))[12:].mean()
    before = terrain_mean()
    params[key] = 0.0  # clear air: the sun and sky light the terrain unattenuated
    params.update()
    assert terrain_mean() > 1.5 * before
