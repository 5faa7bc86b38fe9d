"""The participating-media example: ``hf_volpath`` on height fields against ``volpath`` on
their meshes.

``scenes/water_volume.xml`` (water that absorbs and scatters under a wave surface, over a
sea floor) is rendered three times in one process: as the file says, its fields traced by
``hf_volpath`` (``load_file`` switches the file's ``volpath``); its fields with the
``triangles`` leaf and flat normals, the surface of the meshes below, by ``hf_volpath``;
and with every field tessellated into a mesh (k = 1, two triangles per cell, carrying the
field's BSDF and media objects) rendered by Mitsuba's ``volpath`` on Embree; all three
with the file's film (its Gaussian pixel filter: a box filter would splat each sample on
fewer pixels, and make a side cheaper). The second against the third compares the same
surfaces; the first against the second is the cost of the exact bilinear patches and
smooth normals. Per side: load and build (mipmaps, against tessellation and BVH), the
first pass (with kernel compilation), the whole render, and the median of
:data:`PAIRED_PASSES` more passes with the sides taking turns pass by pass (the ratios
least affected by the machine's changes of speed, see
:func:`mi_heightfield.bench.frames.paired_pass_seconds`). Writes ``water_volume.png``
(the fields' image) and ``media.md`` (``media_avx2.md`` for AVX2 kernels, see
:func:`mi_heightfield.bench.target_stem`).
"""

import time

import numpy as np
import drjit as dr
import mitsuba as mi

from . import FIGURES, SCENES, markdown_table, target_stem
from .frames import paired_pass_seconds
from ..loading import load_file
from ..preview import write_png
from ..progress import pass_plan, render_in_passes
from ..scene import height_fields
from ..validate import FieldGeometry
from ..variants import SceneVariants

SCENE = SCENES / 'water_volume.xml'
PAIRED_PASSES = 3
PASS_SPP = 16


def _timed_render(name, load, spp, integrator=None):
    """``(table row, image, scene)`` of the scene that ``load()`` returns, rendered at ``spp``
    (by ``integrator``, if given, instead of the scene's)."""
    start = time.perf_counter()
    scene = load()
    loaded = time.perf_counter() - start
    image, timings = render_in_passes(scene, spp, pass_spp=PASS_SPP,
                                      report=lambda *args: None, integrator=integrator)
    dr.sync_thread()
    size = scene.sensors()[0].film().size()
    return ([name, f'{size[0]}x{size[1]}', spp, f'{loaded:.2f}', f'{timings.first_pass:.2f}',
             f'{timings.render:.2f}'], np.array(image)[..., :3], scene)


def main(spp=32, output=FIGURES, path=SCENE, passes=PAIRED_PASSES):
    output.mkdir(parents=True, exist_ok=True)
    variants = SceneVariants(path, box_filter=False)  # every side with the file's film
    row, image, fields = _timed_render('height fields, hf_volpath', lambda: load_file(path),
                                       spp)
    write_png(output / f'{path.stem}.png', image)

    def triangle_fields():  # the file's volpath, replaced by hf_volpath below
        return variants.load_fields(leaf='triangles', normals='flat')
    hf_volpath = mi.load_dict({'type': 'hf_volpath', **variants.path_parameters})
    triangles_row, _, triangles = _timed_render(
        'height fields, triangles leaf, hf_volpath', triangle_fields, spp, hf_volpath)

    def meshes():
        fields = {field.id(): FieldGeometry.of(field) for field in
                  height_fields(triangle_fields())}
        return variants.load_meshes({key: part.mesh(1) for key, part in fields.items()})
    mesh_row, _, mesh = _timed_render('meshes (k = 1), volpath', meshes, spp)
    rows = [row, triangles_row, mesh_row]
    pass_spp = pass_plan(spp, PASS_SPP)[0][1]  # the renders' first pass
    paired = paired_pass_seconds([fields, triangles, mesh], pass_spp, passes,
                                 integrators=[None, hf_volpath, None])
    for side, seconds in zip(rows, paired):
        side += [f'{seconds:.2f}', f'{seconds / paired[-1]:.2f}x']
    table = markdown_table(['side', 'pixels', 'spp', 'load + build (s)',
                            'first pass incl. compile (s)', 'render (s)',
                            f'paired pass of {pass_spp} spp (s)', 'ratio to meshes'],
                           rows)
    (output / f"{target_stem('media')}.md").write_text(table)
    print(table)
