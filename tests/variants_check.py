"""Run by ``test_integrators.py`` in a process of its own (a Mitsuba variant is chosen
once per process): ``python3 tests/variants_check.py VARIANT [specfilm]``.

Renders a terrain mesh with Mitsuba's ``path`` and with ``hf_path`` (the same samples, so
the same image up to float rounding; in polarized variants a gold mirror), and a height field with each of the package's
integrators; then the terrain under two boxes of media (homogeneous fog, a heterogeneous
density grid) with ``hf_volpath`` on the height field and Mitsuba's ``volpath`` on its mesh,
independent passes of each. Prints one JSON line: the largest difference of the two mesh
images and their largest value, each height-field image's mean, the error ``hf_aov`` raises
with a film that holds no AOVs, after whether at the load or the render (else the largest difference of its albedo from Mitsuba's
``aov`` on the mesh), the files the command line's writer makes of the image
with the shape and mean of its PNG preview, and the media images' means and z-scores
(:func:`mi_heightfield.agreement.noise_agreement`)."""

import json
import sys
import tempfile
from pathlib import Path

import mitsuba as mi

mi.set_variant(sys.argv[1])

import numpy as np  # noqa: E402
import mi_heightfield  # noqa: E402
from mi_heightfield.agreement import noise_agreement  # noqa: E402
from mi_heightfield.images import write_image  # noqa: E402
from mi_heightfield.terrain import fbm  # noqa: E402
from mi_heightfield.tessellate import tessellate  # noqa: E402

FILM = {'type': 'hdrfilm', 'width': 24, 'height': 16, 'rfilter': {'type': 'box'}}
if 'specfilm' in sys.argv[2:]:
    FILM = {'type': 'specfilm', 'width': 24, 'height': 16, 'rfilter': {'type': 'box'},
            'band': {'type': 'regular', 'wavelength_min': 400, 'wavelength_max': 700,
                     'values': '1, 1'}}


def scene(integrator, geometry):
    return {'type': 'scene', 'integrator': integrator, 'geometry': geometry,
            'sensor': {'type': 'perspective', 'film': FILM, 'to_world':
                       mi.ScalarTransform4f().look_at([0, -3, 2], [0, 0, 0], [0, 0, 1])},
            'sky': {'type': 'constant'},
            'sun': {'type': 'directional', 'direction': [1, 1, -1], 'irradiance': 3.0}}


# In polarized variants, a gold mirror: paths of several reflections, each changing the
# polarization (its samples do not depend on the random numbers a mirror does not draw).
BSDF = {'type': 'conductor', 'material': 'Au'} if mi.is_polarized else {'type': 'diffuse'}
heights = fbm(17, 17, seed=4)
mesh = [np.array(mi.render(mi.load_dict(scene({'type': name, 'max_depth': 4},
                                              tessellate(heights, bsdf=mi.load_dict(BSDF)))),
                           spp=16, seed=3))
        for name in ('path', 'hf_path')]
field = {'type': 'heightfield', 'data': mi_heightfield.tensor(heights), 'bsdf': BSDF}
means = {name: float(np.array(mi.render(mi_heightfield.load_dict(scene(
    {'type': name, 'max_depth': 4}, field)), spp=16)).mean())
    for name in ('hf_path', 'hf_volpath')}
aov_difference, stage = None, 'load'
try:
    aovs = 'dd.y:depth,alb:albedo'
    aov_scene = mi_heightfield.load_dict(scene({'type': 'hf_aov', 'aovs': aovs}, field))
    stage = 'render'
    aov = np.array(mi.render(aov_scene, spp=1, seed=5))
    aov_error, means['hf_aov'] = None, float(aov.mean())
    mesh_aov = np.array(mi.render(mi.load_dict(scene(
        {'type': 'aov', 'aovs': aovs}, tessellate(heights, bsdf=mi.load_dict(BSDF)))), spp=1,
        seed=5))
    aov_difference = float(np.abs(aov[..., 1:4] - mesh_aov[..., 1:4]).max())  # the albedo
except Exception as error:
    aov_error = f"{stage}: {error.__cause__ or error}"


def media():
    """A box of fog and a box of smoke (null boundaries) standing on the terrain, apart
    (where two boxes share a face, which boundary a ray crosses first is left to chance)."""
    fog = {'type': 'homogeneous', 'sigma_t': 3.0, 'albedo': 0.7,
           'phase': {'type': 'hg', 'g': 0.5}}
    density = np.random.default_rng(5).uniform(0, 1, (4, 4, 4, 1)).astype(np.float32)
    smoke = {'type': 'heterogeneous', 'scale': 4.0, 'albedo': 0.8, 'sigma_t': {
        'type': 'gridvolume', 'grid': mi.VolumeGrid(density),
        'to_world': mi.ScalarTransform4f().translate([0.05, -0.45, -0.2]).scale(0.9)}}
    return {name: {'type': 'cube', 'bsdf': {'type': 'null'}, 'interior': mi.load_dict(medium),
                   'to_world': mi.ScalarTransform4f().translate([x, 0, 0.25]).scale(0.45)}
            for name, medium, x in (('fog', fog, -0.5), ('smoke', smoke, 0.5))}


boxes = media()
volumes = []  # independent passes of hf_volpath on the field, volpath on the mesh
for name, load, geometry, first_seed in (
        # the same surface on both sides: the mesh's diagonals and face normals
        ('hf_volpath', mi_heightfield.load_dict,
         {**field, 'leaf': 'triangles', 'normals': 'flat'}, 0),
        ('volpath', mi.load_dict, tessellate(heights, bsdf=mi.load_dict(BSDF)), 100)):
    volume_scene = load({**scene({'type': name, 'max_depth': 4}, geometry), **boxes})
    volumes.append(np.stack([np.array(mi.render(volume_scene, spp=16, seed=first_seed + k))
                             for k in range(8)]))
agreement = noise_agreement(*volumes, tile=2)
with tempfile.TemporaryDirectory() as folder:  # as the command line writes its image
    written = write_image(Path(folder) / 'out.exr', mesh[1])
    preview = np.array(mi.Bitmap(str(written[-1])))
print(json.dumps({'difference': float(np.abs(mesh[0] - mesh[1]).max()),
                  'largest': float(np.abs(mesh[0]).max()), 'means': means,
                  'aov_error': aov_error, 'aov_difference': aov_difference, 'written': [path.suffix for path in written],
                  'preview': [list(preview.shape), float(preview.mean())],
                  'media': {'means': [float(images.mean()) for images in volumes],
                            'finite': bool(np.isfinite(volumes[0]).all()),
                            'failures': agreement.failures(), 'max_z': agreement.max_z,
                            'mean_z': agreement.mean_z, 'overall_z': agreement.overall_z}}))
