"""hf_path and hf_aov against Mitsuba's path and aov on meshes, and their specialisation."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield import tensor
from mi_heightfield.agreement import noise_agreement
from mi_heightfield.integrators.compaction import PackedSampler
from mi_heightfield.integrators.hf_path import HeightFieldPathIntegrator
from mi_heightfield.loading import (IntegratorError, check_integrator, load_dict,
                                    load_file)
from mi_heightfield.images import write_image
from mi_heightfield.progress import render_in_passes
from mi_heightfield.terrain import fbm
from mi_heightfield.tessellate import tessellate

from conftest import terrain_scene_xml

HEIGHTS = fbm(97, 129, seed=21, amplitude=0.3)
TO_WORLD = mi.ScalarTransform4f().rotate([0, 0, 1], 10).scale([1.2, 0.9, 1])
VIEWS = {'oblique': ([1.6, -1.9, 1.2], [0, 0, 0.1]),
         'grazing': ([-1.1, -1.0, 0.38], [1.0, 0.7, 0.2])}
MATERIAL = {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.55, 0.5, 0.4]}}


def sensor(view, width=96, height=72, spp=16):
    origin, target = VIEWS[view]
    return {'type': 'perspective', 'fov': 45,
            'to_world': mi.ScalarTransform4f().look_at(origin=origin, target=target, up=[0, 0, 1]),
            'film': {'type': 'hdrfilm', 'width': width, 'height': height,
                     'rfilter': {'type': 'box'}},
            'sampler': {'type': 'independent', 'sample_count': spp}}


def field(bsdf=MATERIAL, **params):
    return {'type': 'heightfield', 'data': tensor(HEIGHTS), 'leaf': 'triangles',
            'normals': 'flat', 'to_world': TO_WORLD, 'bsdf': bsdf, **params}


def mesh(bsdf=MATERIAL):
    return tessellate(HEIGHTS, 1.0, TO_WORLD, bsdf=mi.load_dict(bsdf))


def lights():
    return {'sun': {'type': 'directional', 'direction': [-0.5, 0.6, -0.6], 'irradiance': 3.0},
            'sky': {'type': 'constant', 'radiance': 0.3}}


@pytest.mark.parametrize('view', sorted(VIEWS))
def test_aov_matches_mitsuba_aov_on_the_mesh(view):
    aovs = 'dd.y:depth,nn:sh_normal,gn:geo_normal,uv:uv,pp:position'
    ours = mi.render(load_dict({'type': 'scene', 'integrator': {'type': 'hf_aov', 'aovs': aovs},
                                'sensor': sensor(view, spp=1), 'field': field()}), spp=1)
    theirs = mi.render(mi.load_dict({'type': 'scene', 'integrator': {'type': 'aov', 'aovs': aovs},
                                     'sensor': sensor(view, spp=1), 'mesh': mesh()}), spp=1)
    ours, theirs = np.array(ours), np.array(theirs)
    assert ours.shape == theirs.shape == (72, 96, 12)
    depth, depth_mesh = ours[..., 0], theirs[..., 0]
    assert (depth_mesh > 0).mean() > 0.4
    same_hit = (depth > 0) == (depth_mesh > 0)
    assert same_hit.mean() >= 0.999
    both = (depth > 0) & (depth_mesh > 0)
    relative = np.abs(depth[both] - depth_mesh[both]) / depth_mesh[both]
    assert (relative < 1e-4).mean() >= 0.999
    # Normals, uv and position, per pixel, where both hit the same point.
    close = np.abs(ours - theirs)[both].max(axis=1) < 1e-4
    assert close.mean() >= 0.999


@pytest.mark.parametrize('spp', [1, 4])
def test_the_other_aov_types_match_mitsubas_aov_on_the_mesh(spp):
    """albedo (of a texture), dp_du, dp_dv, and duv_dx and duv_dy, from the camera rays'
    differentials, which the render loop scales by spp^-1/2, per pixel; zeros where rays
    escape, where aov's uv partials are NaN (and in the pixels such samples reach). At 1
    spp a pixel's prim_index is its cell, the mesh's triangle index halved, and its
    shape_index the field's. hf_aov had refused duv_dx and duv_dy."""
    aovs = 'a:albedo,du:dp_du,dv:dp_dv,x:duv_dx,y:duv_dy,i:prim_index,s:shape_index,d:depth'
    bsdf = {'type': 'diffuse', 'reflectance': TINTS}
    ours, theirs = (np.array(mi.render(load(
        {'type': 'scene', 'integrator': {'type': kind, 'aovs': aovs},
         'sensor': sensor('oblique', 48, 36, spp), 'shape': shape}), spp=spp, seed=3))
        for load, kind, shape in [(load_dict, 'hf_aov', field(bsdf)),
                                  (mi.load_dict, 'aov', mesh(bsdf))])
    assert ours.shape == theirs.shape == (36, 48, 16)
    assert np.isfinite(ours).all()
    hit = (ours[..., -1] > 0) & (theirs[..., -1] > 0)
    assert hit.mean() > 0.4 and (ours[~hit] == 0).all()
    finite = hit & np.isfinite(theirs).all(axis=-1)
    assert finite.sum() > 0.9 * hit.sum()
    partials = ours[..., 9:13][finite]
    assert np.abs(partials).min(axis=1).max() > 1e-3  # uv partials, not zeros
    close = np.abs(ours - theirs)[..., :13][finite].max(axis=1) < 1e-4
    assert close.mean() >= 0.999
    if spp == 1:
        assert np.array_equal(ours[hit, 13], np.floor(theirs[hit, 13] / 2))
        assert np.unique(ours[hit, 14]).size == 1


def independent_passes(scene, first_seed, passes=8, spp=32):
    """Per-pass images with seeds ``first_seed, first_seed + 1, ...``: (passes, H, W, 3)."""
    return np.stack([np.array(mi.render(scene, spp=spp, seed=first_seed + k))[..., :3]
                     for k in range(passes)])


def assert_agree_within_noise(ours, theirs):
    """Tile means of two independent Monte Carlo estimates differ only by noise."""
    agreement = noise_agreement(ours, theirs)
    assert agreement.within_noise(), agreement


def test_path_traced_field_matches_the_mesh():
    common = {'type': 'scene', 'sensor': sensor('oblique'), **lights(),
              'ball': {'type': 'sphere', 'center': [0.2, 0.1, 0.45], 'radius': 0.12,
                       'bsdf': {'type': 'roughconductor'}}}
    ours = load_dict({**common, 'integrator': {'type': 'hf_path', 'max_depth': 4},
                      'field': field()})
    theirs = mi.load_dict({**common, 'integrator': {'type': 'path', 'max_depth': 4},
                           'mesh': mesh()})
    assert_agree_within_noise(independent_passes(ours, 0), independent_passes(theirs, 1000))


def test_refraction_through_a_dielectric_field_matches_the_mesh():
    water = {'type': 'dielectric', 'int_ior': 1.33}
    floor = {'type': 'rectangle', 'to_world': mi.ScalarTransform4f().translate([0, 0, -0.4])
             .scale(3), 'bsdf': {'type': 'diffuse'}}
    common = {'type': 'scene', 'sensor': sensor('oblique'), **lights(), 'floor': floor}
    ours = load_dict({**common, 'integrator': {'type': 'hf_path', 'max_depth': 6},
                      'field': field(water)})
    theirs = mi.load_dict({**common, 'integrator': {'type': 'path', 'max_depth': 6},
                           'mesh': mesh(water)})
    assert_agree_within_noise(independent_passes(ours, 0), independent_passes(theirs, 1000))


# A coarse field of more columns than rows, under BSDFs that read the surface's
# parameterisation: textures through its uv, bump and normal maps through dp_du, dp_dv and
# the shading frame, anisotropic lobes along the tangent.
PATCHWORK = fbm(25, 33, seed=4, amplitude=0.3)
BELOW = mi.ScalarTransform4f().look_at(origin=[0.9, -1.2, -0.8], target=[0, 0, 0.1],
                                       up=[0, 0, 1])


def checkerboard(color0, color1, tiles):
    return {'type': 'checkerboard', 'color0': color0, 'color1': color1,
            'to_uv': mi.ScalarTransform4f().scale([*tiles, 1])}


def raw_bitmap(values):
    return {'type': 'bitmap', 'bitmap': mi.Bitmap(np.asarray(values, np.float32)), 'raw': True}


def tilted_normals(rows, cols):
    """A normal map's texels: unit normals tilted by waves along u and v, in [0, 1]^3."""
    v, u = np.mgrid[0:rows, 0:cols]
    normals = np.stack([0.5 * np.sin(u / 4), 0.4 * np.cos(v / 5), np.ones((rows, cols))], -1)
    return (normals / np.linalg.norm(normals, axis=-1, keepdims=True) + 1) / 2


TINTS = checkerboard({'type': 'rgb', 'value': [0.8, 0.25, 0.1]},
                     {'type': 'rgb', 'value': [0.1, 0.3, 0.8]}, (4, 6))
PARAMETERISED = {
    'bumpmap': {'type': 'bumpmap', 'scale': 0.05,
                'tex': raw_bitmap(fbm(25, 33, seed=5, amplitude=1, roughness=1.2)),
                'bsdf': {'type': 'roughconductor', 'alpha': 0.2}},
    'normalmap': {'type': 'normalmap', 'normalmap': raw_bitmap(tilted_normals(48, 40)),
                  'bsdf': {'type': 'roughplastic', 'alpha': 0.2}},
    'anisotropic': {'type': 'roughconductor', 'alpha_u': 0.05, 'alpha_v': 0.4},
    'twosided': {'type': 'twosided', 'bsdf': {'type': 'roughconductor', 'alpha': 0.1},
                 'bsdf2': {'type': 'diffuse', 'reflectance': TINTS}},
    'blendbsdf': {'type': 'blendbsdf', 'weight': checkerboard(0.15, 0.85, (5, 3)),
                  'bsdf_0': MATERIAL, 'bsdf_1': {'type': 'roughconductor', 'alpha': 0.1}},
    'plastic': {'type': 'plastic', 'diffuse_reflectance': TINTS},
    'roughplastic': {'type': 'roughplastic', 'alpha': 0.2, 'diffuse_reflectance': TINTS},
    'principled': {'type': 'principled', 'base_color': TINTS, 'roughness': 0.3,
                   'anisotropic': 0.7, 'metallic': 0.5, 'specular': 0.6},
}


def patchwork(bsdf, normals, integrators=('hf_path', 'path'), sky=True, below=False,
              size=(40, 30)):
    """The patchwork field under ``bsdf`` and its mesh, as scenes of ``integrators``
    (ours, Mitsuba's): ``normals='flat'`` the triangles leaf against the mesh of its
    triangles, ``'smooth'`` the bilinear leaf and its smooth normals against the mesh of
    8 x 8 triangle pairs per cell carrying them. Seen from above, or from below, by a
    film of ``size`` pixels."""
    view = sensor('oblique', *size, 16)
    view['film']['pixel_format'] = 'rgba'
    if below:
        view['to_world'] = BELOW
    common = {'type': 'scene', 'sensor': view, **lights()}
    if not sky:
        del common['sky']
    shape = {'type': 'heightfield', 'data': tensor(PATCHWORK), 'to_world': TO_WORLD,
             'bsdf': bsdf, 'normals': normals}
    if normals == 'flat':
        shape['leaf'] = 'triangles'
    mesh = tessellate(PATCHWORK, 1.0, TO_WORLD, subdivision=1 if normals == 'flat' else 8,
                      normals=normals, bsdf=mi.load_dict(bsdf))
    ours, theirs = integrators
    return (load_dict({**common, 'integrator': {'type': ours, 'max_depth': 4}, 'field': shape}),
            mi.load_dict({**common, 'integrator': {'type': theirs, 'max_depth': 4},
                          'mesh': mesh}))


def rgba_passes(scene, first_seed, passes=8, spp=16):
    return np.stack([np.array(mi.render(scene, spp=spp, seed=first_seed + k))
                     for k in range(passes)])


@pytest.mark.parametrize('name, normals', [
    *((name, 'flat') for name in PARAMETERISED),
    ('bumpmap', 'smooth'), ('normalmap', 'smooth'), ('anisotropic', 'smooth')])
def test_bsdfs_of_the_parameterisation_render_as_on_the_mesh(name, normals):
    """Each BSDF on the field renders as on its mesh, where the mesh's uv, dp_du, dp_dv
    and shading frame are Mitsuba's own (the twosided one seen from below, its back)."""
    field_scene, mesh_scene = patchwork(PARAMETERISED[name], normals, below=name == 'twosided')
    assert_agree_within_noise(rgba_passes(field_scene, 0), rgba_passes(mesh_scene, 1000))


@pytest.mark.parametrize('ours, theirs', [('hf_path', 'path'), ('hf_volpath', 'volpath')])
def test_a_mask_under_the_sun_alone_renders_as_on_the_mesh(ours, theirs):
    """A sample whose path crosses a ``mask``'s transparent part (its null lobe) and
    escapes has seen nothing: the film's alpha is the opacity, and ``path`` returns no
    light for it, not even what emitter sampling found at the crossing (``volpath`` keeps
    that). hf_path had counted no sample on a mask as seen (alpha 0 against 0.26 on
    average) and kept that light (21% brighter than path, overall z 9); hf_volpath,
    which had rendered hf_path's kernel in scenes without media, had the alpha 0 too."""
    mask = {'type': 'mask', 'opacity': checkerboard(0.1, 0.9, (6, 4)), 'bsdf': MATERIAL}
    field_scene, mesh_scene = patchwork(mask, 'flat', (ours, theirs), sky=False, size=(64, 48))
    passes = rgba_passes(field_scene, 0), rgba_passes(mesh_scene, 1000)
    assert passes[1][..., 3].mean() > 0.1
    assert_agree_within_noise(*passes)


THIN_MASK = {'type': 'mask', 'opacity': 0.3, 'bsdf': MATERIAL}


def masks_at_the_last_depth(ours, theirs, max_depth):
    """The patchwork field and a floor below it, both under a ``mask`` of opacity 0.3,
    under a sun alone (no environment), as scenes of ``ours`` (the field) and ``theirs``
    (its mesh), at ``max_depth``: a path's last vertex often lies on a mask."""
    view = sensor('oblique', 48, 36, 32)
    view['film']['pixel_format'] = 'rgba'
    floor = {'type': 'rectangle', 'bsdf': THIN_MASK,
             'to_world': mi.ScalarTransform4f().translate([0, 0, -0.4]).scale(3)}
    common = {'type': 'scene', 'sensor': view, 'sun': lights()['sun'], 'floor': floor}
    shape = {'type': 'heightfield', 'data': tensor(PATCHWORK), 'to_world': TO_WORLD,
             'bsdf': THIN_MASK, 'leaf': 'triangles', 'normals': 'flat'}
    mesh = tessellate(PATCHWORK, 1.0, TO_WORLD, bsdf=mi.load_dict(THIN_MASK))
    return (load_dict({**common, 'integrator': {'type': ours, 'max_depth': max_depth},
                       'field': shape}),
            mi.load_dict({**common, 'integrator': {'type': theirs, 'max_depth': max_depth},
                          'mesh': mesh}))


@pytest.mark.parametrize('ours, theirs, max_depth', [('hf_path', 'path', 1),
                                                     ('hf_path', 'path', 2),
                                                     ('hf_volpath', 'volpath', 1),
                                                     ('hf_volpath', 'volpath', 2)])
def test_a_mask_at_the_last_depth_is_seen_as_mitsuba_sees_it(ours, theirs, max_depth):
    """Mitsuba's path (JIT variants) samples the BSDF at a path's last vertex too, and
    counts the sample as having seen something where the lobe sampled is not a null one:
    on a mask of opacity 0.3 at the last depth, with probability 0.3. hf_path had drawn no
    sample there and counted nothing on a mask at the last depth as seen: alpha 0 against
    0.22 at max_depth 1, and at max_depth 2 (through the field's transparent part to the
    masked floor) 0.22 against 0.32, the image a third darker (what the sun gave the
    field's mask is dropped with the samples that saw nothing): overall z -6.8 and -7.0.
    volpath's depth does not count null crossings: hf_volpath, as it, sees the floor at
    max_depth 1. Over 8 sets of seeds the alpha's tile means differed by max |z| 2.8, mean
    |z| 0.80 and overall |z| 1.9 at most (noise_agreement's limits: 5, 1 and 4)."""
    field_scene, mesh_scene = masks_at_the_last_depth(ours, theirs, max_depth)
    passes = rgba_passes(field_scene, 0, passes=6, spp=32), \
        rgba_passes(mesh_scene, 1000, passes=6, spp=32)
    assert passes[1][..., 3].mean() > 0.15
    alpha = noise_agreement(passes[0][..., 3:], passes[1][..., 3:])
    assert alpha.within_noise(), alpha
    assert_agree_within_noise(*passes)


def hidden_light_scene(integrator, ground, fog):
    """The terrain behind a sphere light that the camera sees, a rectangle light above,
    the sky, ``hide_emitters``; ``fog`` a cube of fog on the terrain ``'beside'`` the light
    or ``'around'`` it (where Mitsuba's ``volpath`` skips no area light: its camera rays stop
    at the light's shape, shaded as its BSDF), or ``None``."""
    scene = {'type': 'scene', 'sensor': sensor('oblique', 48, 36), 'ground': ground,
             'integrator': {'type': integrator, 'max_depth': 3, 'hide_emitters': True},
             'sky': {'type': 'constant', 'radiance': 0.3},
             'bulb': {'type': 'sphere', 'center': [0.5, -0.6, 0.6], 'radius': 0.15,
                      'emitter': {'type': 'area', 'radiance': {'type': 'rgb', 'value': 3}}},
             'panel': {'type': 'rectangle', 'emitter': {'type': 'area', 'radiance': 2},
                       'to_world': mi.ScalarTransform4f().translate([0, 0, 1.5]).scale(0.4)
                       .rotate([1, 0, 0], 180)}}
    if fog:
        centre, size = {'beside': ([-0.4, 0.3, 0.3], 0.35), 'around': ([0.5, -0.6, 0.6], 0.3)}[fog]
        scene['fog'] = {'type': 'cube', 'bsdf': {'type': 'null'},
                        'interior': {'type': 'homogeneous', 'sigma_t': 0.5, 'albedo': 0.5},
                        'to_world': mi.ScalarTransform4f().translate(centre).scale(size)}
    return scene


@pytest.mark.parametrize('ours, theirs, fog', [('hf_path', 'path', None),
                                               ('hf_volpath', 'volpath', 'beside'),
                                               ('hf_volpath', 'volpath', 'around')])
def test_hidden_area_lights_are_seen_through_as_mitsuba_sees_through_them(ours, theirs, fog):
    # Mitsuba's camera rays pass through an area light's shape with hide_emitters, to the
    # terrain behind it (the sphere's pixels had shown its radiance, 3).
    field_scene = load_dict(hidden_light_scene(ours, field(), fog))
    mesh_scene = mi.load_dict(hidden_light_scene(theirs, mesh(), fog))
    passes = [independent_passes(scene, seed)
              for scene, seed in ((field_scene, 0), (mesh_scene, 1000))]
    assert passes[0].max() < 3  # no pixel shows the bulb
    assert_agree_within_noise(*passes)


def sky_bitmap():
    """A small procedural environment map: a gradient sky with a bright patch (a sun)."""
    v, u = np.mgrid[0:16, 0:32]
    rgb = np.stack([0.3 + 0.3 * np.sin(u / 5) ** 2, 0.4 + 0.1 * v / 16, 0.7 - 0.3 * v / 16], -1)
    rgb[3:5, 10:13] = 40
    return mi.Bitmap(rgb.astype(np.float32))


PANEL = {'type': 'rectangle', 'emitter': {'type': 'area', 'radiance': 2},
         'to_world': mi.ScalarTransform4f().translate([0.3, 0, 0.9]).rotate([1, 0, 0], 150)
         .scale(0.3)}
METER = {'type': 'disk', 'bsdf': MATERIAL,
         'to_world': mi.ScalarTransform4f().translate([0.1, 0.2, 0.8]).scale(0.2)
         .rotate([1, 0, 0], 180),
         'sensor': {'type': 'irradiancemeter', 'sampler': {'type': 'independent'},
                    'film': {'type': 'hdrfilm', 'width': 1, 'height': 1}}}
SPOT = {'type': 'spot', 'intensity': 8.0, 'cutoff_angle': 25,
        'to_world': mi.ScalarTransform4f().look_at(origin=[0.5, -0.5, 1.5], target=[0, 0, 0],
                                                   up=[0, 0, 1])}
# name -> (sensor, shapes and emitters, path's parameters, the field's BSDF)
SAME_SEED = {
    'orthographic': ({'type': 'orthographic', 'to_world': mi.ScalarTransform4f().look_at(
        origin=VIEWS['oblique'][0], target=VIEWS['oblique'][1], up=[0, 0, 1]).scale(1.5)},
        lights(), {}, MATERIAL),
    'thinlens-shutter': ({'type': 'thinlens', 'aperture_radius': 0.05, 'focus_distance': 2.5,
                          'shutter_open': 0, 'shutter_close': 1}, lights(), {}, MATERIAL),
    # Its ray meets the surface inside a cell (from [0.3, -0.2, 1] it meets an edge between
    # cells of different normals, which the field and the mesh give to different cells).
    'radiancemeter': ({'type': 'radiancemeter', 'origin': [0.31, -0.2, 1],
                       'direction': [-0.1, 0.2, -1]}, lights(), {}, MATERIAL),
    'irradiancemeter': (None, {**lights(), 'meter': METER}, {}, MATERIAL),  # the only sensor
    'crop-border-lanczos': ({'film': {'crop_offset_x': 3, 'crop_offset_y': 7, 'crop_width': 22,
                                      'crop_height': 11, 'sample_border': True,
                                      'rfilter': {'type': 'lanczos'}}}, lights(), {}, MATERIAL),
    'xyza': ({'film': {'pixel_format': 'xyza', 'width': 20, 'height': 30}}, lights(), {},
             MATERIAL),
    'point-spot': ({}, {'point': {'type': 'point', 'position': [0.2, -0.3, 1], 'intensity': 2},
                        'spot': SPOT}, {}, MATERIAL),
    'envmap-panel-mirror': ({}, {'env': {'type': 'envmap', 'bitmap': sky_bitmap()},
                                 'panel': PANEL}, {'max_depth': 3},
                            {'type': 'roughconductor', 'alpha': 0.05}),
    'hidden-envmap-panel': ({}, {'env': {'type': 'envmap', 'bitmap': sky_bitmap()},
                                'panel': PANEL}, {'hide_emitters': True},
                            {'type': 'roughconductor', 'alpha': 0.05}),
    'depth-1': ({}, {'env': {'type': 'envmap', 'bitmap': sky_bitmap()}, 'panel': PANEL},
                {'max_depth': 1}, MATERIAL),
    'roulette-from-1': ({}, lights(), {'rr_depth': 1, 'max_depth': -1}, MATERIAL),
    # The BSDF sample at the last depth, which decides the alpha (no environment).
    'mask-depth-1': ({}, {'sun': lights()['sun']}, {'max_depth': 1}, THIN_MASK),
}


@pytest.mark.parametrize('name', sorted(SAME_SEED))
def test_one_pass_draws_the_samples_path_draws_on_the_mesh(name):
    """In one pass, under BSDFs with smooth lobes, hf_path on the field draws the random
    numbers path draws on its mesh, in the same order, whatever the sensor, film and
    emitters: the same image for the same seed, but where a path's float rounding sends it
    elsewhere (at most 0.13% of the pixels, the means within 1.4e-5). Over more passes,
    or through delta lobes, the streams part (hf_path draws where a path scatters, path in
    every iteration of its loop), and the images agree within the noise."""
    view, others, parameters, bsdf = SAME_SEED[name]
    scene = {'type': 'scene', **others}
    if view is not None:  # the oblique perspective view, changed by ``view``
        film = {**sensor('oblique', 32, 24)['film'], 'pixel_format': 'rgba',
                **view.get('film', {})}
        scene['sensor'] = camera = {**sensor('oblique', 32, 24, 16), **view, 'film': film}
        if camera['type'] in ('orthographic', 'radiancemeter'):
            del camera['fov']
        if camera['type'] == 'radiancemeter':
            del camera['to_world']
            film.update(width=1, height=1)
    integrator = {'max_depth': 4, **parameters}
    spp = 16 if view is None or film['width'] > 1 else 4096
    ours, theirs = (np.array(mi.render(load({**scene, 'integrator': {'type': kind,
                                                                     **integrator},
                                             'shape': shape}), spp=spp, seed=5))
                    for load, kind, shape in [(load_dict, 'hf_path', field(bsdf)),
                                              (mi.load_dict, 'path', mesh(bsdf))])
    assert ours.shape == theirs.shape and np.isfinite(ours).all()
    assert theirs.mean() > 0.01
    differing = np.abs(ours - theirs).max(axis=-1) > 1e-3 * theirs.max()
    assert differing.mean() <= 0.01
    assert abs(ours.mean() / theirs.mean() - 1) < 1e-3


def test_hf_path_equals_path_without_height_fields():
    scene_dict = mi.cornell_box()
    scene_dict['sensor']['film'].update(width=64, height=64)
    ours = {**scene_dict, 'integrator': {'type': 'hf_path', 'max_depth': 5}}
    theirs = {**scene_dict, 'integrator': {'type': 'path', 'max_depth': 5}}
    assert_agree_within_noise(independent_passes(mi.load_dict(ours), 0),
                              independent_passes(mi.load_dict(theirs), 1000))


def test_packed_sampler_keeps_each_lanes_stream():
    """Narrowed to some lanes, the independent sampler draws what those lanes would have
    drawn; widened back, every lane goes on with its own stream."""
    packed, reference = (mi.load_dict({'type': 'independent'}) for _ in range(2))
    for s in (packed, reference):
        s.seed(7, 64)
        s.next_2d()
    lanes = mi.UInt32([1, 4, 5, 33, 63])
    narrowed = PackedSampler(packed, 64)
    assert narrowed.packable()
    narrowed.pack(lanes)
    chosen = dr.zeros(mi.Bool, 64)
    dr.scatter(chosen, True, lanes)
    for _ in range(3):
        expected = dr.gather(mi.Point2f, reference.next_2d(chosen), lanes)
        assert np.array_equal(np.array(packed.next_2d()), np.array(expected))
    narrowed.unpack()
    assert np.array_equal(np.array(packed.next_1d()), np.array(reference.next_1d()))


@pytest.mark.parametrize('sampler', ['stratified', 'multijitter', 'orthogonal', 'ldsampler'])
def test_samplers_tied_to_lane_positions_are_not_packed(sampler):
    """Samplers whose samples depend on a lane's place in the wavefront stay as they are."""
    instance = mi.load_dict({'type': sampler, 'sample_count': 4})
    instance.seed(7, 64)
    assert not PackedSampler(instance, 64).packable()


@pytest.mark.parametrize('sampler', ['independent', 'stratified'])
def test_packed_paths_render_the_image_of_one_loop(sampler, monkeypatch):
    """hf_path traces the paths still alive after the first bounce packed into a dense
    wavefront: the same samples, so the same image, pass after pass, as one loop over
    every path (an Embree shape and emitter sampling included); with a sampler that
    cannot be packed, one loop."""
    scene = {'type': 'scene', 'sensor': sensor('oblique', 48, 36, 16), **lights(),
             'field': field(), 'ball': {'type': 'sphere', 'center': [0.2, 0.1, 0.45],
                                        'radius': 0.12, 'bsdf': {'type': 'roughconductor'}}}
    scene['sensor']['sampler']['type'] = sampler
    monkeypatch.setattr(HeightFieldPathIntegrator, 'PACK_FROM', 1)  # pack this small pass
    images = [np.array(mi.render(load_dict({**scene, 'integrator': {
        'type': 'hf_path', 'max_depth': 6, 'compaction': compaction,
        'samples_per_pass': 4}}), spp=16, seed=3)) for compaction in (True, False)]
    assert images[0].mean() > 0.05
    assert np.abs(images[0] - images[1]).max() < 1e-5 * images[1].max() + 1e-6


def render_kernel(scene, integrator=None):
    """The largest kernel of a 1-spp render (the scene's integrator, or ``integrator``)."""
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history_clear()
        dr.eval(mi.render(scene, integrator=integrator, spp=1))
        kernels = [k for k in dr.kernel_history() if k['type'] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    return max(kernels, key=lambda k: k['operation_count'])


def test_the_kernel_is_specialised_to_the_scene():
    base = {'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 3},
            'sensor': sensor('oblique', 16, 12, 1), 'field': field()}
    plain = load_dict({**base, **lights()})
    with_embree = load_dict({**base, **lights(), 'ball': {'type': 'sphere', 'radius': 0.1}})
    no_emitters = load_dict(base)
    water = load_dict({**base, **lights(), 'field': field({'type': 'dielectric'})})
    assert plain.integrator().geometry(plain).features.embree is False
    assert with_embree.integrator().geometry(with_embree).features.embree is True
    assert no_emitters.integrator().geometry(no_emitters).features.emitters is False
    kernels = {name: render_kernel(scene) for name, scene in
               [('plain', plain), ('embree', with_embree), ('dark', no_emitters),
                ('water', water)]}
    assert len({k['hash'] for k in kernels.values()}) == 4
    assert kernels['embree']['operation_count'] > kernels['plain']['operation_count']
    assert kernels['dark']['operation_count'] < kernels['plain']['operation_count']
    # A camera under the field, looking up at it from below.
    under = {**base, 'sensor': {**sensor('oblique', 16, 12, 1), 'to_world':
             mi.ScalarTransform4f().look_at(origin=[0.1, 0.2, -0.2], target=[0.3, 0.5, 1],
                                            up=[0, 0, 1])}}
    assert np.isfinite(np.array(mi.render(load_dict(under), spp=1))).all()


def test_built_in_integrators_are_switched_or_refused():
    base = {'type': 'scene', 'sensor': sensor('oblique', 16, 12, 1), 'field': field()}
    switched = load_dict({**base, 'integrator': {'type': 'path', 'max_depth': 7}})
    assert isinstance(switched.integrator(), HeightFieldPathIntegrator)
    assert switched.integrator().max_depth[0] == 7
    assert isinstance(load_dict(base).integrator(), HeightFieldPathIntegrator)
    aov = load_dict({**base, 'integrator': {'type': 'aov', 'aovs': 'd:depth'}})
    assert aov.integrator().aov_names() == ['d.T']
    with pytest.raises(IntegratorError, match="'direct' cannot see them"):
        load_dict({**base, 'integrator': {'type': 'direct'}})
    # An integrator wrapping others is told what to do, not of hf_aov's nesting (moment
    # wraps ours: test_moment_of_hf_path_is_its_image_and_second_moment).
    with pytest.raises(IntegratorError) as refusal:
        load_dict({**base, 'integrator': {'type': 'stokes', 'inner': {'type': 'path'}}})
    assert "'stokes' (with nested integrators)" in str(refusal.value)
    assert str(refusal.value).endswith("an integrator that wraps others, as 'stokes' does, is "
                                       "not supported with height fields: render with the "
                                       "nested integrator alone)")
    with pytest.raises(IntegratorError, match="'direct' cannot see them"):  # nested in moment
        load_dict({**base, 'integrator': {'type': 'moment', 'inner': {'type': 'direct'}}})
    with pytest.raises(IntegratorError, match="hf_aov takes no nested integrator: render the "
                                              "image and the AOVs in two renders"):
        load_dict({**base, 'integrator': {'type': 'aov', 'aovs': 'd:depth',
                                          'inner': {'type': 'path'}}})
    # prb renders path's image: hf_path with prb's depth of 6 unless given.
    for given, depth in (({}, 6), ({'max_depth': 3}, 3)):
        prb = load_dict({**base, 'integrator': {'type': 'prb', **given}}).integrator()
        assert isinstance(prb, HeightFieldPathIntegrator) and prb.max_depth[0] == depth
    with pytest.raises(IntegratorError, match=r"\(PathProjectiveIntegrator\) cannot see them"):
        load_dict({**base, 'integrator': {'type': 'prb_projective'}})
    with pytest.raises(IntegratorError, match='cannot see them'):
        check_integrator(mi.load_dict({**base, 'integrator': {'type': 'path'}}))


def test_moment_of_hf_path_is_its_image_and_second_moment(tmp_path):
    # Mitsuba's moment renders with its nested integrators' sample(): around hf_path (its
    # path switched to hf_path, in a dict and a file) the colours are hf_path's own image of
    # the same seed, and the moments of one sample per pixel (box filter) that sample's XYZ
    # and its square; of more, the mean of the squares, above the mean's square where the
    # samples differ.
    base = {'type': 'scene', 'sensor': sensor('oblique', 16, 12, 1), 'field': field(),
            **lights()}
    moment = load_dict({**base, 'integrator': {'type': 'moment', 'inner': {'type': 'path'}}})
    path = load_dict({**base, 'integrator': {'type': 'hf_path'}})
    assert moment.integrator().aov_names() == ['inner.X', 'inner.Y', 'inner.Z', 'm2_inner.X',
                                               'm2_inner.Y', 'm2_inner.Z']
    to_xyz = np.array([[0.412453, 0.357580, 0.180423], [0.212671, 0.715160, 0.072169],
                       [0.019334, 0.119193, 0.950227]])
    for spp in (1, 4):
        image = np.array(mi.render(moment, spp=spp, seed=7))
        colours = np.array(mi.render(path, spp=spp, seed=7))
        np.testing.assert_allclose(image[..., :3], colours, rtol=1e-6, atol=1e-7)
        xyz, second = image[..., 3:6], image[..., 6:9]
        np.testing.assert_allclose(xyz, colours @ to_xyz.T, rtol=1e-5, atol=1e-6)
        assert xyz.max() > 0.1
        if spp == 1:
            np.testing.assert_allclose(second, xyz ** 2, rtol=1e-6, atol=1e-9)
        else:
            assert (second >= xyz ** 2 * (1 - 1e-6) - 1e-9).all()
            assert (second > xyz ** 2 * 1.01).mean() > 0.2  # the samples' variance
    mi.Bitmap(fbm(17, 17, seed=3)).write(str(tmp_path / 'terrain.exr'))
    scene = tmp_path / 'moment.xml'
    scene.write_text(terrain_scene_xml('moment').replace(
        '<integer name="max_depth" value="3"/>', '<integrator type="path"/>'))
    loaded = load_file(scene, resx='8')
    written = write_image(tmp_path / 'moment.exr', np.array(mi.render(loaded, spp=1)),
                          loaded.integrator().aov_names())
    names = [field.name for field in mi.Bitmap(str(written[0])).struct_()]
    assert len(names) == 9 and names[:3] == ['R', 'G', 'B'] and names[3].endswith('.X')


class DeeperPath(HeightFieldPathIntegrator):
    """A user's own integrator built on ``hf_path``, registered from Python."""


mi.register_integrator('deeper_path', lambda props: DeeperPath(props))


def test_integrators_registered_from_python_are_kept():
    base = {'type': 'scene', 'sensor': sensor('oblique', 16, 12, 1), 'field': field()}
    kept = load_dict({**base, 'integrator': {'type': 'deeper_path', 'max_depth': 3}})
    assert isinstance(kept.integrator(), DeeperPath)
    assert kept.integrator().max_depth[0] == 3
    instance = mi.load_dict({'type': 'hf_path', 'max_depth': 2})
    assert load_dict({**base, 'integrator': instance}).integrator() is instance
    # Under another key too (a default hf_path had been added beside it, and Mitsuba
    # refused the scene's two integrators); Mitsuba's path is refused by name.
    assert load_dict({**base, 'mine': instance}).integrator() is instance
    with pytest.raises(IntegratorError, match=r"\(PathIntegrator\) cannot see them"):
        load_dict({**base, 'mine': mi.load_dict({'type': 'path'})})


def test_render_in_passes_matches_one_render():
    scene = load_dict({'type': 'scene', 'sensor': sensor('oblique', 32, 24, 1), **lights(),
                       'integrator': {'type': 'hf_path', 'max_depth': 3}, 'field': field()})
    calls = []
    image, timings = render_in_passes(scene, 40, 16, report=lambda *a: calls.append(a))
    assert timings.passes == 3 and [c[0] for c in calls] == [16, 32, 40]
    reference = np.array(mi.render(scene, spp=256))
    assert abs(np.array(image).mean() - reference.mean()) < 0.02 * reference.mean()


def test_render_in_passes_weighs_each_pass_by_the_spp_its_sampler_renders():
    """An orthogonal sampler renders 20 spp asked in passes of 16 as 25 + 4 (a pass's count
    rounded up to the square of a prime): the mean weighs them 25 and 4, and the render
    counts 29 spp. The passes had been weighed 16 and 4, and counted as 20 spp."""
    orthogonal = sensor('oblique', 16, 12)
    orthogonal['sampler'] = {'type': 'orthogonal', 'sample_count': 4}
    scene = load_dict({'type': 'scene', 'sensor': orthogonal, **lights(),
                       'integrator': {'type': 'hf_path', 'max_depth': 2}, 'field': field()})
    calls = []
    image, timings = render_in_passes(scene, 20, 16, report=lambda *a: calls.append(a[:2]))
    assert timings.passes == 2 and timings.spp == 29 and calls == [(25, 29), (29, 29)]
    passes = [np.array(mi.render(scene, spp=spp, seed=seed)) for seed, spp in ((0, 16), (1, 4))]
    np.testing.assert_allclose(np.array(image), (25 * passes[0] + 4 * passes[1]) / 29,
                               rtol=1e-6, atol=1e-7)


def integrator_xml(plugin, parameters):
    """An ``<integrator>`` scene-file element of type ``plugin`` holding ``parameters``."""
    return f'<integrator version="3.0.0" type="{plugin}">{parameters}</integrator>'


#: hf_aov needs its AOVs; the other parameters are the same for the three integrators.
REQUIRED = {'hf_path': '', 'hf_volpath': '', 'hf_aov': '<string name="aovs" value="d:depth"/>'}


@pytest.mark.parametrize('plugin, name', [('hf_path', 'compaction'),
                                          ('hf_volpath', 'compaction'),
                                          ('hf_path', 'hide_emitters'),
                                          ('hf_volpath', 'hide_emitters'),
                                          ('hf_aov', 'hide_emitters')])
def test_boolean_parameters_must_be_booleans(plugin, name):
    """A boolean given as a string, or as an integer, is refused, naming the parameter;
    given as a boolean it is read."""
    for value in ('false', 'true'):
        xml = integrator_xml(plugin, REQUIRED[plugin] + f'<boolean name="{name}" value="{value}"/>')
        assert getattr(mi.load_string(xml), name) is (value == 'true')
        xml = integrator_xml(plugin, REQUIRED[plugin] + f'<string name="{name}" value="{value}"/>')
        with pytest.raises(RuntimeError, match=f"{plugin}: '{name}' must be a boolean; write "
                                               f"<boolean .*got the string '{value}'"):
            mi.load_string(xml)
    aovs = {'aovs': 'd:depth'} if plugin == 'hf_aov' else {}
    assert getattr(mi.load_dict({'type': plugin, **aovs, name: False}), name) is False
    for value, kind in [('false', 'string'), (0, 'integer')]:
        with pytest.raises(RuntimeError, match=f"'{name}' must be a boolean.*a Python bool in "
                                               f"a dict \\(got the {kind} {value!r}\\)"):
            mi.load_dict({'type': plugin, **aovs, name: value})


@pytest.mark.parametrize('plugin', ['hf_path', 'hf_volpath'])
def test_depths_must_be_integers(plugin):
    """``max_depth`` and ``rr_depth`` given as a string or a float are refused, naming
    the parameter, its range and how to write it."""
    for name, kind, value in [('max_depth', 'string', '3'), ('max_depth', 'float', '3.5'),
                              ('rr_depth', 'string', '5'), ('rr_depth', 'float', '5.0')]:
        xml = integrator_xml(plugin, f'<{kind} name="{name}" value="{value}"/>')
        with pytest.raises(RuntimeError, match=f"{plugin}: '{name}' must be an integer from "
                                               f"-?1 to 429496729[45].*write <integer "
                                               f"name=\"{name}\".*got the {kind}"):
            mi.load_string(xml)
    for value in (3.5, 3.0, True, '3'):
        with pytest.raises(RuntimeError, match="'max_depth' must be an integer from -1 to "
                                               "4294967294 \\(-1: no limit\\); write"):
            mi.load_dict({'type': plugin, 'max_depth': value})


@pytest.mark.parametrize('plugin', ['hf_path', 'hf_volpath'])
def test_depths_must_lie_in_their_range(plugin):
    """``max_depth`` is -1 (no limit) or 0 .. 2^32-2 (a UInt32, whose largest value means
    no limit), ``rr_depth`` 1 .. 2^32-1; the ends are kept, values beyond them refused."""
    def load(**parameters):
        xml = integrator_xml(plugin, ''.join(f'<integer name="{name}" value="{value}"/>'
                                             for name, value in parameters.items()))
        return mi.load_string(xml)

    assert load(max_depth=-1).max_depth[0] == 0xffffffff
    assert load(max_depth=0).max_depth[0] == 0
    assert load(max_depth=0xfffffffe).max_depth[0] == 0xfffffffe
    assert load(rr_depth=1).rr_depth[0] == 1
    assert load(rr_depth=0xffffffff).rr_depth[0] == 0xffffffff
    assert mi.load_dict({'type': plugin}).max_depth[0] == 0xffffffff
    assert mi.load_dict({'type': plugin}).rr_depth[0] == 5
    assert mi.load_dict({'type': plugin, 'max_depth': 3, 'rr_depth': 2}).rr_depth[0] == 2
    unlimited = 'from -1 to 4294967294 \\(-1: no limit\\)'
    for name, value, accepted in [('max_depth', -2, unlimited),
                                  ('max_depth', 0xffffffff, unlimited),
                                  ('rr_depth', 0, 'from 1 to 4294967295'),
                                  ('rr_depth', 5000000000, 'from 1 to 4294967295')]:
        with pytest.raises(RuntimeError, match=f"{plugin}: '{name}' must be an integer "
                                               f"{accepted}, got {value}"):
            load(**{name: value})
        with pytest.raises(RuntimeError, match=f"'{name}' must be an integer {accepted}"):
            mi.load_dict({'type': plugin, name: value})


@pytest.mark.parametrize('plugin', sorted(REQUIRED))
def test_samples_per_pass_must_be_a_positive_integer(plugin):
    """``samples_per_pass`` is an integer from 1 to 2^32-1 (left out: all samples in one
    pass); another type or value is refused before Mitsuba's constructor reads it."""
    def load(parameter):
        return mi.load_string(integrator_xml(plugin, REQUIRED[plugin] + parameter))

    assert load('').samples_per_pass is None
    assert load('<integer name="samples_per_pass" value="4"/>').samples_per_pass == 4
    for parameter, error in [
            ('<integer name="samples_per_pass" value="0"/>', ', got 0'),
            ('<integer name="samples_per_pass" value="-1"/>', ', got -1'),
            ('<integer name="samples_per_pass" value="4294967296"/>', ', got 4294967296'),
            ('<float name="samples_per_pass" value="4"/>', '; write <integer .*got the float'),
            ('<string name="samples_per_pass" value="4"/>', '; write <integer .*got the string')]:
        with pytest.raises(RuntimeError, match=f"{plugin}: 'samples_per_pass' must be an "
                                               f"integer from 1 to 4294967295 \\(leave it "
                                               f"out: all in one pass\\){error}"):
            load(parameter)


def test_hf_aov_refuses_a_nested_integrator_by_name():
    # Mitsuba's "unreferenced property" had named neither the cause nor the way out.
    with pytest.raises(RuntimeError, match="hf_aov: renders AOVs alone and takes no nested "
                                           "integrator \\(got 'inner'\\); render the image"):
        mi.load_dict({'type': 'hf_aov', 'aovs': 'dd:depth', 'inner': {'type': 'hf_path'}})


def test_aovs_must_be_a_string():
    with pytest.raises(RuntimeError, match="hf_aov: 'aovs' must be a string; write <string "
                                           "name=\"aovs\".*got the integer 3"):
        mi.load_string(integrator_xml('hf_aov', '<integer name="aovs" value="3"/>'))
    with pytest.raises(RuntimeError, match="'aovs' must be a string.*got a value of type "
                                           "Vector"):
        mi.load_dict({'type': 'hf_aov', 'aovs': [1, 2, 3]})


@pytest.mark.parametrize('variant', [('llvm_ad_spectral',), ('llvm_ad_mono',),
                                     ('llvm_ad_spectral', 'specfilm'),
                                     ('llvm_ad_mono_polarized',),
                                     ('llvm_ad_spectral_polarized', 'specfilm')])
def test_spectral_and_monochrome_variants_render_what_path_renders(variant):
    # The render loop converts a sample as Mitsuba's does (sRGB from the wavelengths, a
    # film's own sample format); it had put a Spectrum's .x into the film and failed, and
    # a polarized spectrum into a specfilm (a TypeError). In polarized variants hf_path
    # follows the Mueller matrices of a gold mirror's reflections as path does: its
    # throughput had started as a matrix of ones, not the identity, and its BSDF values
    # had stayed in their local Stokes frames (3.8% too bright on average, up to 0.23).
    # hf_volpath renders boxes of homogeneous and heterogeneous media on the terrain as
    # volpath does on the mesh (in polarized variants it had failed with a TypeError: a
    # Mueller matrix times an unpolarized spectrum, masked assignments to Mueller
    # matrices); the check sees the mesh's fog 20% denser (overall z 4.4 to 6.5).
    script = Path(__file__).with_name('variants_check.py')
    printed = subprocess.run([sys.executable, str(script), *variant], capture_output=True,
                             text=True, timeout=600, check=True).stdout
    result = json.loads(printed[printed.rindex('{"difference"'):])  # after Mitsuba's log
    assert result['difference'] <= 1e-6 * result['largest']  # the same samples
    assert all(np.isfinite(mean) and mean > 0 for mean in result['means'].values())
    # The PNG beside the EXR is grey where the image has one channel (it had failed).
    assert result['written'] == ['.exr', '.png']
    assert result['preview'][0][2] == 3 and result['preview'][1] > 0
    if 'specfilm' in variant:
        # Refused as the scene loads (it had been when rendered; Mitsuba's aov crashes then).
        assert result['aov_error'] == ("load: hf_aov: sensor 'sensor': SpecFilm has its own sample "
                                       "format and holds no AOVs; render AOVs into an "
                                       "'hdrfilm'")
    else:
        assert result['aov_error'] is None and result['means']['hf_aov'] > 0
        assert result['aov_difference'] < 1e-5  # the albedo as Mitsuba converts it
    media = result['media']
    assert media['finite'] and min(media['means']) > 0
    assert media['failures'] == [], media


@pytest.mark.parametrize('integrator', [{'type': 'hf_path'}, {'type': 'hf_volpath'},
                                        {'type': 'hf_aov', 'aovs': 'dd.y:depth'}])
def test_a_rendered_scene_is_freed_with_its_fields(integrator):
    # The integrator had kept the scene it rendered, and the scene holds its integrator: a
    # cycle through C++ that Python's collector cannot see, so every rendered scene, its
    # fields and their mipmaps stayed in memory for good.
    import gc
    import weakref

    def scene():
        return mi.load_dict({
            'type': 'scene', 'integrator': integrator, 'light': {'type': 'constant'},
            'sensor': {'type': 'perspective', 'film': {'type': 'hdrfilm', 'width': 8,
                                                       'height': 8,
                                                       'rfilter': {'type': 'box'}},
                       'to_world': mi.ScalarTransform4f().look_at([0, -3, 2], [0, 0, 0],
                                                                  [0, 0, 1])},
            'field': {'type': 'heightfield', 'data': tensor(fbm(17, 17, seed=3))}})

    # The box filter gives each sample one pixel. With a wider one, two threads may add a
    # pixel's samples in either order (Mitsuba's own film and `path` too), which changes the
    # image's last bits from one render to the next.
    rendered = scene()
    field = weakref.ref(rendered.shapes()[0])
    first = np.array(mi.render(rendered, spp=1))
    assert np.array_equal(np.array(mi.render(rendered, spp=1)), first)  # analysed once
    del rendered
    gc.collect()
    assert field() is None


def test_a_field_named_twice_by_a_ref_is_traced_once():
    # A top-level <ref> to a field lists it twice among the scene's shapes: it had been
    # intersected twice per ray (the same image, twice the traversal).
    shape = '<shape type="heightfield" id="f"><string name="filename" value="{}"/></shape>'
    xml = ('<scene version="3.0.0"><integrator type="hf_path"/>{}{}'
           '<sensor type="perspective"><transform name="to_world"><lookat origin="0, -3, 2" '
           'target="0, 0, 0" up="0, 0, 1"/></transform><film type="hdrfilm">'
           '<integer name="width" value="8"/>'
           '<integer name="height" value="6"/></film></sensor>'
           '<emitter type="constant"/></scene>')
    waves = Path(__file__).resolve().parent.parent / 'scenes' / 'waves.exr'
    once = mi.load_string(xml.format(shape.format(waves), ''))
    twice = mi.load_string(xml.format(shape.format(waves), '<ref id="f"/>'))
    assert len(twice.shapes()) == 2
    geometry = twice.integrator().geometry(twice)
    assert len(geometry.fields) == 1 and geometry.features.embree is False
    # (a second traversal adds about a thousand operations to the kernel)
    extra = render_kernel(twice)['operation_count'] - render_kernel(once)['operation_count']
    assert abs(extra) < 100, extra
    # (equal but for the order in which two threads add samples to a pixel)
    np.testing.assert_allclose(np.array(mi.render(twice, spp=2)),
                               np.array(mi.render(once, spp=2)), rtol=1e-5, atol=1e-6)
