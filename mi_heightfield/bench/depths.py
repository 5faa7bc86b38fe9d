"""Where a path-traced frame's time goes: the ``frames`` benchmark's frame by path depth.

The frame of :mod:`mi_heightfield.bench.frames` (same camera, ``sunsky``, material, pixels)
is rendered with the maximum path depth at 1 (camera rays and what they see directly), 2
(and the first vertex's shadow and bounce rays) and the frames' own depth, each time by the
height field with ``hf_path``, the mesh with Mitsuba's ``path`` and the mesh with
``hf_path``, plus the sky alone (the scene without terrain, whose rays all miss). At each
depth the scenes take turns pass by pass (:func:`frames.paired_pass_seconds`).

Differences between depths, on the two sides that share the render loop (``hf_path``),
give what each stage of a path costs each kind of geometry: the camera rays and their hits
(depth 1 less the sky alone), the first vertex (depth 2 less depth 1) and the later
vertices, whose packets hold only the paths still alive (full depth less depth 2). A pass
of the full depth on those two sides is also split kernel by kernel
(:mod:`mi_heightfield.bench.kernels`). Writes ``depths.md`` (``depths_avx2.md`` for AVX2
kernels, see :func:`target_stem`).
"""

from pathlib import Path

import drjit as dr
import mitsuba as mi

from . import FIGURES, markdown_table, prose, target_stem
from . import kernels
from .frames import (MAX_DEPTH, PAIRED_PASSES, PAIRED_SEED, WORKLOADS, heightfield_shape,
                     mesh_shape, paired_pass_seconds, scene_dict)
from .secondary import cpu_description

DEPTHS = (1, 2, MAX_DEPTH)
# (renderer, geometry, integrator) at every depth; the sky alone is rendered once per field.
SIDES = (('heightfield', 'field', 'hf_path'), ('mesh', 'mesh', 'path'),
         ('mesh_hf_path', 'mesh', 'hf_path'))

NOTE = """
The `frames` benchmark's frame ({width}x{height} pixels, passes of {spp} spp, `sunsky`,
CPU: {cpu}) rendered with the maximum path depth at 1, 2 and {depth}: the median of {passes}
passes per side, the sides (and, at depth 1, the sky alone: the scene without terrain) taking
turns pass by pass after one untimed pass each.
"""

STAGES_NOTE = """
Stages, from the differences between the depths of the two sides rendered by `hf_path`
(the same render loop): the sky alone (camera, sampler, sky and film without geometry); the
camera rays and their hits (depth 1 less the sky alone); the first vertex: its shadow ray,
bounce ray and shading (depth 2 less depth 1); the later vertices (depth {depth} less depth
2), traced in packets that hold only the paths still alive.
"""

STAGES = ('the sky alone', 'camera rays and their hits', 'first vertex', 'later vertices')

KERNELS_NOTE = """
One pass of the full depth on each side rendered by `hf_path`, split by Dr.Jit's kernel
history (`execution_time` of every kernel of the pass, ms): the two passes launch the same
kernels in the same order, paired one to one and put in a part by the field's kernel (its
place in the pass and the traversal loops it holds). One pass each, after one untimed pass;
`mesh with path` is the mesh's pass by Mitsuba's `path` (one kernel), for the ratio the
goal is set in.
"""


def field_scene(shape, field, resolution, spp):
    """The frame's scene with ``shape`` (``None``: without terrain), rendered by the
    integrators of :func:`integrator_at`."""
    scene = scene_dict(shape, 'hf_path', field, resolution, spp)
    if shape is None:
        del scene['terrain']
    return mi.load_dict(scene)


def integrator_at(name, depth):
    """Integrator ``name`` (``path`` or ``hf_path``) with the maximum path depth ``depth``."""
    return mi.load_dict({'type': name, 'max_depth': depth})


def measure(name, n, resolution, pass_spp):
    """Paired-pass seconds of field ``name`` at ``n`` cells per depth and side:
    ``{'workload', 'N', 'sky', 'passes': {depth: {renderer: seconds}}}``. Each geometry's
    scene is loaded once (the mesh's BVH built once) and rendered by every side's
    integrator at every depth."""
    field = WORKLOADS[name](n)
    scenes = {'field': field_scene(heightfield_shape(field), field, resolution, pass_spp),
              'mesh': field_scene(mesh_shape(field), field, resolution, pass_spp)}
    sky = field_scene(None, field, resolution, pass_spp)
    row = {'workload': name, 'N': n, 'passes': {}}
    for depth in DEPTHS:
        sides = [(scenes[geometry], integrator_at(integrator, depth))
                 for _, geometry, integrator in SIDES]
        if depth == DEPTHS[0]:
            sides.append((sky, integrator_at('hf_path', depth)))
        for scene, integrator in sides:  # compile (or load) the kernels before timing
            dr.eval(mi.render(scene, integrator=integrator, spp=pass_spp, seed=PAIRED_SEED))
        seconds = paired_pass_seconds([scene for scene, _ in sides], pass_spp,
                                      integrators=[integrator for _, integrator in sides])
        row['passes'][depth] = dict(zip((renderer for renderer, _, _ in SIDES), seconds))
        if depth == DEPTHS[0]:
            row['sky'] = seconds[-1]
    passes = [kernels.pass_kernels(scenes[geometry], integrator_at(integrator, MAX_DEPTH),
                                   pass_spp) for _, geometry, integrator in SIDES]
    row['kernels'] = kernels.parts(passes[0], passes[2])
    row['kernel_totals'] = [sum(ms for ms, _, _ in kernel) for kernel in passes]
    return row


def stages(row, renderer):
    """Seconds of each of :data:`STAGES` for ``renderer`` (an ``hf_path`` side)."""
    passes = [row['passes'][depth][renderer] for depth in DEPTHS]
    return [row['sky'], passes[0] - row['sky'], passes[1] - passes[0], passes[2] - passes[1]]


def depth_table(rows):
    body = []
    for r in rows:
        for depth in DEPTHS:
            p = r['passes'][depth]
            body.append([r['workload'], r['N'], depth,
                         f"{p['heightfield']:.3f} / {p['mesh']:.3f}",
                         f"{p['heightfield'] / p['mesh']:.2f}x", f"{p['mesh_hf_path']:.3f}",
                         f"{p['heightfield'] / p['mesh_hf_path']:.2f}x"])
    return markdown_table(['field', 'N', 'max depth', 'pass (s) MMM / mesh', 'ratio',
                           'mesh with hf_path (s)', 'MMM / mesh with hf_path'], body)


def stage_table(rows):
    body = []
    for r in rows:
        full = r['passes'][DEPTHS[-1]]['heightfield']
        for stage, mmm, mesh in zip(STAGES, stages(r, 'heightfield'),
                                    stages(r, 'mesh_hf_path')):
            body.append([r['workload'], r['N'], stage, f"{mmm:.3f} / {mesh:.3f}",
                         f"{mmm - mesh:+.3f}", f"{mmm / full:.0%}"])
    return markdown_table(['field', 'N', 'stage', 's per pass: MMM / mesh (both hf_path)',
                           'MMM - mesh (s)', "share of MMM's pass"], body)


def kernel_table(rows):
    body = []
    for r in rows:
        if r['kernels'] is None:  # the passes launched different kernels: not paired
            continue
        for part, (mmm, mesh) in r['kernels'].items():
            body.append([r['workload'], r['N'], part, f"{mmm:.0f} / {mesh:.0f}"])
        field, path, mesh = r['kernel_totals']
        body.append([r['workload'], r['N'], 'the whole pass (its kernels)',
                     f"{field:.0f} / {mesh:.0f}; mesh with path {path:.0f} "
                     f"({field / path:.2f}x)"])
    return markdown_table(['field', 'N', 'part of the pass', 'ms: MMM / mesh (both hf_path)'],
                          body)


def main(n=1024, resolution=(640, 360), pass_spp=16, quick=False, output=FIGURES,
         workloads=tuple(WORKLOADS)):
    """Run the benchmark for ``workloads`` (both fields) at ``n`` cells and write
    ``depths.md`` into ``output``; ``quick=True`` renders N = 256 at 160x90 pixels in
    passes of 4 spp. Returns the rows of :func:`measure`."""
    if quick:
        n, resolution, pass_spp = 256, (160, 90), 4
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in workloads:
        rows.append(measure(name, n, resolution, pass_spp))
        print(f"{name} N={n}: {rows[-1]['passes']}", flush=True)
    text = (depth_table(rows) + '\n'
            + prose(NOTE, width=resolution[0], height=resolution[1], spp=pass_spp,
                    depth=MAX_DEPTH, passes=PAIRED_PASSES, cpu=cpu_description())
            + '\n' + stage_table(rows) + '\n' + prose(STAGES_NOTE, depth=MAX_DEPTH)
            + '\n' + kernel_table(rows) + '\n' + prose(KERNELS_NOTE))
    (output / f"{target_stem('depths')}.md").write_text(text)
    print(text)
    return rows

