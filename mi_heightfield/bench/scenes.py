"""Render every example scene in ``scenes/`` to ``figures/<name>.png``, with timings.

Each scene is rendered from a fresh Python state as a user would: load (including every
mipmap build), the first pass (including tracing and compiling the kernel) and the rest
of the samples, all measured in this process. The table goes to ``figures/scenes.md``
(``scenes_avx2.md`` for AVX2 kernels, see :func:`mi_heightfield.bench.target_stem`).
"""

import time

import numpy as np
import drjit as dr

from . import FIGURES, SCENES, markdown_table, target_stem
from ..loading import load_file
from ..preview import write_png
from ..progress import render_in_passes
from ..scene import height_fields


def render_scene(path, spp, output, pass_spp=16):
    start = time.perf_counter()
    scene = load_file(path)
    loaded = time.perf_counter() - start
    image, timings = render_in_passes(scene, spp, pass_spp)
    dr.sync_thread()
    film = scene.sensors()[0].film().size()
    samples = sum(f.mipmap.rows * f.mipmap.cols for f in height_fields(scene))
    write_png(output / f'{path.stem}.png', np.array(image)[..., :3])
    return [path.stem, f'{film[0]}x{film[1]}', spp, f'{samples:,}', f'{loaded:.2f}',
            f'{timings.first_pass:.2f}', f'{timings.render:.2f}',
            f'{time.perf_counter() - start:.2f}']


def main(spp=64, names=None, output=FIGURES):
    output.mkdir(parents=True, exist_ok=True)
    rows = [render_scene(path, spp, output) for path in sorted(SCENES.glob('*.xml'))
            if names is None or path.stem in names]
    table = markdown_table(['scene', 'pixels', 'spp', 'height samples', 'load + build (s)',
                            'first pass incl. compile (s)', 'render (s)', 'total (s)'], rows)
    (output / f"{target_stem('scenes')}.md").write_text(table)
    print(table)
