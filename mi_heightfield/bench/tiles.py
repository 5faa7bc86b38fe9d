"""A terrain in tiles: k x k height fields against one field and against the tiles' meshes.

A DEM often comes in tiles, and a scene may hold them as separate fields. The ``frames``
benchmark's DEM frame (:mod:`mi_heightfield.bench.frames`: camera, ``sunsky``, material) is
rendered with its field cut into k x k tiles that share their border samples, each a
``heightfield`` shape placed where its part of the field lies, and the same tiles
tessellated into k x k meshes for Mitsuba's ``path`` on Embree. Measured per k: the first
pass (compiling the kernels) and the paired passes (the sides taking turns,
:func:`frames.paired_pass_seconds`). Tiles of one kind are traced as
one table (:mod:`mi_heightfield.field_table`): merged into one field where they are one
lattice, else each lane walking its own ray's tiles; what a pass of tiles costs beyond one
field is what that leaves. The last split is rendered
once more under a water surface over all the tiles (:func:`water_over`), which the table
leaves out and traces beside its grid, once more cut into tiles of 5/4 its tiles' size from
the corner, the rest in the last row and column, which merge, and once more (3 x 3 at
least) in tiles of two sizes in turn, which do not merge into one field
(:mod:`mi_heightfield.merged_grid`: only a last row and column may hold another size).
Writes ``tiles.md`` (``tiles_avx2.md`` for AVX2 kernels, see :func:`target_stem`).
"""

import time
from pathlib import Path

import numpy as np
import mitsuba as mi

from . import FIGURES, markdown_table, prose, target_stem
from .frames import (MATERIAL, PAIRED_PASSES, PAIRED_SEED, Field, dem_field,
                     paired_pass_seconds, relative_rmse, scene_dict)
from .secondary import cpu_description
from ..loading import load_dict
from ..scene import height_fields
from ..shape import tensor
from ..tessellate import tessellate

SPLITS = (1, 2, 4, 8)
QUICK_SPLITS = (1, 2)

NOTE = """
The `frames` benchmark's DEM frame (N = {n} cells, {width}x{height} pixels, passes of {spp}
spp, max depth {depth}, `sunsky`) with the field cut into k x k tiles of N/k cells that share
their border samples: MMM, k x k `heightfield` shapes (`triangles` leaf, flat normals) with
`hf_path`; mesh, the same tiles tessellated into k x k meshes with Mitsuba's `path` on
Embree. Traced as: tiles of one size that share their borders are merged into one field
(`mi_heightfield.merged_grid`), and so are tiles of one size but for the last row and
column (the row before the last: tiles of 5N/4k cells from the corner, the rest in the last
row and column, as `gdal_retile.py -overlap 1` cuts a raster); the last row's tiles, of two
sizes in turn (a DEM of N + k/2 cells, k at least 3), are walked one by one, each lane along
its ray's tiles. First pass: the first pass after
loading, which compiles the kernels (or loads them from Dr.Jit's kernel cache), the mesh's
side for comparison. Paired pass: the median of
{passes} passes per side, the two taking turns pass by pass after the first. Against one
field: the tiles' paired pass over the k = 1 row's. Under water: the last row's tiles under a
water surface of {water}² samples (`triangles`, flat normals, a blue diffuse BSDF) a quarter of
the way up the heights, over the tiles and a little beyond them, on both sides: the table
holds the tiles, walked along their grid, and the water is traced beside it. Table's own
B/sample: the bytes of the table's samples, maxima and minima that share no memory with the
fields' own mipmaps, per sample of the field (a walked table pools the fields' arrays: 0; a
merged grid's samples are the tiles', its levels its own). Rel.
RMSE: the first passes' images (the same seed), RMS difference over the mesh image's mean.
CPU: {cpu}.
"""


def tiled(field, k):
    """``field`` (a :class:`frames.Field`) as ``k x k`` fields (:func:`tiles_between`): of
    ``N/k`` cells each, or where ``k`` does not divide ``N``, of the nearest whole numbers
    of cells (tiles of two sizes)."""
    n = field.heights.shape[0] - 1
    return tiles_between(field, np.rint(np.linspace(0, n, k + 1)).astype(int))


def edges_by_size(n, cells):
    """The sample indices at which a grid of ``n`` cells along an axis is cut into tiles of
    ``cells`` cells from its corner, the last taking the rest (as ``gdal_retile.py -ps
    cells+1 -overlap 1`` cuts a raster): the ``edges`` of :func:`tiles_between`."""
    return [*range(0, n, cells), n]


def tiles_between(field, edges):
    """``field`` (a :class:`frames.Field`) cut at the sample indices ``edges`` (from 0 to
    ``N``, along both axes) into fields that share their border samples, row-major from
    the field's corner at grid (0, 0), each with the part of the field's ``[-1, 1]^2``
    object square it covers."""
    n = field.heights.shape[0] - 1
    k = len(edges) - 1
    tiles = []
    for i in range(k):
        for j in range(k):
            heights = field.heights[edges[i]:edges[i + 1] + 1, edges[j]:edges[j + 1] + 1]
            centre = [-1 + (edges[j] + edges[j + 1]) / n, -1 + (edges[i] + edges[i + 1]) / n, 0]
            half = [(edges[j + 1] - edges[j]) / n, (edges[i + 1] - edges[i]) / n, 1]
            to_world = field.to_world @ mi.ScalarTransform4f().translate(centre).scale(half)
            tiles.append(Field(np.ascontiguousarray(heights), field.scale, to_world,
                               field.half_width))
    return tiles


#: The water surface of the ``under water`` row: a quarter of the way up the DEM's height
#: range, with ripples of a thousandth of it, on WATER_SAMPLES² samples over the tiles and
#: a little beyond them (WATER_WIDENING), in a blue diffuse material.
WATER_LEVEL, WATER_RIPPLES, WATER_SAMPLES, WATER_WIDENING = 0.25, 0.001, 129, 1.02
WATER_MATERIAL = {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.1, 0.2, 0.4]}}


def water_over(field):
    """The water surface over ``field`` (a :class:`frames.Field` in the field's units)."""
    low, span = float(field.heights.min()), float(np.ptp(field.heights))
    ripples = np.random.default_rng(PAIRED_SEED).standard_normal((WATER_SAMPLES,) * 2)
    heights = (low + WATER_LEVEL * span + WATER_RIPPLES * span * ripples).astype(np.float32)
    to_world = field.to_world @ mi.ScalarTransform4f().scale([WATER_WIDENING,
                                                             WATER_WIDENING, 1])
    return Field(heights, field.scale, to_world, field.half_width)


def tiles_scene(tiles, field, renderer, resolution, spp, depth, water=None):
    """The frame's scene with ``tiles`` (and ``water``, a :class:`frames.Field` in
    :data:`WATER_MATERIAL`, if given) as height fields (``renderer`` ``'heightfield'``) or
    as meshes (``'mesh'``)."""
    integrator = 'hf_path' if renderer == 'heightfield' else 'path'
    scene = scene_dict(None, integrator, field, resolution, spp, max_depth=depth)
    del scene['terrain']
    parts = {f'tile_{index}': (tile, MATERIAL) for index, tile in enumerate(tiles)}
    if water is not None:
        parts['water'] = (water, WATER_MATERIAL)
    for name, (part, material) in parts.items():
        if renderer == 'heightfield':
            scene[name] = {'type': 'heightfield', 'data': tensor(part.heights),
                           'scale': part.scale, 'to_world': part.to_world,
                           'leaf': 'triangles', 'normals': 'flat', 'bsdf': material}
        else:
            scene[name] = tessellate(part.heights, part.scale, part.to_world,
                                     bsdf=mi.load_dict(material))
    return load_dict(scene)


def rendered_tables(scene):
    """The tables of fields ``scene``'s integrator renders with (its first pass made them)."""
    return scene.integrator()._analysis.field_tables()


def extra_table_bytes(scene):
    """The bytes the tables ``scene`` renders with hold beyond its fields' own mipmaps: their
    samples, maxima and minima that share no memory with theirs (a table pools the fields'
    arrays, :func:`~mi_heightfield.mipmap.pooled`; a merged grid's samples are its
    tiles', its levels its own, :mod:`~mi_heightfield.merged_grid`); 0 without a table."""
    owned = [getattr(field.mipmap, name).numpy() for field in height_fields(scene)
             for name in ('samples', 'maxima', 'minima')]
    held = (array.numpy() for table in rendered_tables(scene) for array in table.arrays)
    return sum(array.nbytes for array in held
               if not any(np.shares_memory(array, mine) for mine in owned))


def merged_tiles(scene):
    """Whether the tables ``scene`` renders with walk their tiles as one merged field."""
    return any(table.merged is not None for table in rendered_tables(scene))


def measure(field, tiles, resolution, spp, depth, water=False):
    """First-pass and paired-pass seconds of ``field`` cut into ``tiles`` (k x k of them,
    :func:`tiled` or :func:`tiles_between`; under :func:`water_over` it, if ``water``), both
    sides, and the table's bytes per sample beyond the fields' own."""
    k = round(len(tiles) ** 0.5)
    row = {'k': k, 'cells': sorted({tile.heights.shape[0] - 1 for tile in tiles}),
           'water': water}
    surface = water_over(field) if water else None
    scenes, images = [], []
    for renderer in ('heightfield', 'mesh'):
        scene = tiles_scene(tiles, field, renderer, resolution, spp, depth, surface)
        start = time.perf_counter()
        images.append(np.array(mi.render(scene, spp=spp, seed=PAIRED_SEED))[..., :3])
        row[renderer] = {'first_pass': time.perf_counter() - start}
        scenes.append(scene)
    row['table_bytes'] = extra_table_bytes(scenes[0]) / field.heights.size
    row['traced'] = 'one field' if k == 1 else 'merged' if merged_tiles(scenes[0]) else 'walked'
    row['rmse'] = relative_rmse(*images)
    for renderer, seconds in zip(('heightfield', 'mesh'), paired_pass_seconds(scenes, spp)):
        row[renderer]['paired_pass'] = seconds
    return row


def table(rows):
    one = rows[0]['heightfield']['paired_pass']
    body = [[f"{r['k']} x {r['k']}{' under water' if r['water'] else ''}",
             ' and '.join(str(cells) for cells in r['cells']),
             r['traced'],
             f"{r['heightfield']['first_pass']:.1f} / {r['mesh']['first_pass']:.1f}",
             f"{r['heightfield']['paired_pass']:.3f} / {r['mesh']['paired_pass']:.3f}",
             f"{r['heightfield']['paired_pass'] / r['mesh']['paired_pass']:.2f}x",
             '—' if r['water'] else f"{r['heightfield']['paired_pass'] / one:.2f}x",
             f"{r['table_bytes']:.2f}", f"{r['rmse']:.4f}"]
            for r in rows]
    return markdown_table(['tiles', 'cells per tile', 'traced as', 'first pass (s) MMM / mesh',
                           'paired pass (s) MMM / mesh', 'ratio', 'MMM against one field',
                           "table's own B/sample", 'image rel. RMSE'], body)


def main(n=1024, splits=SPLITS, resolution=(320, 180), spp=16, depth=4, quick=False,
         output=FIGURES):
    """Run the benchmark and write ``tiles.md`` into ``output``; ``quick`` renders the
    DEM at N = 256 in up to 2 x 2 tiles, 160 x 90 pixels, 4 spp."""
    if quick:
        n, splits, resolution, spp = 256, QUICK_SPLITS, (160, 90), 4
    field = dem_field(n)
    last = splits[-1]
    cases = [(field, tiled(field, k), False) for k in splits] + [(field, tiled(field, last), True)]
    # Tiles of 5/4 the last split's size from the corner, the rest in the last row and
    # column (as gdal_retile cuts a raster), which merge.
    cases.append((field, tiles_between(field, edges_by_size(n, 5 * n // (4 * last))), False))
    # The last split (3 x 3 at least) once more of a DEM half a cell wider per tile: tiles
    # of N / k and N / k + 1 cells in turn, which do not merge (only a last row and column
    # may differ), walked one by one.
    uneven = max(last, 3)
    wider = dem_field(n + uneven // 2)
    cases.append((wider, tiled(wider, uneven), False))
    rows = []
    for field_of_case, tiles, water in cases:
        rows.append(measure(field_of_case, tiles, resolution, spp, depth, water))
        print(f"{rows[-1]['k']} x {rows[-1]['k']} tiles{' under water' if water else ''} "
              f"of {' and '.join(map(str, rows[-1]['cells']))} cells ({rows[-1]['traced']}): "
              f"paired pass "
              f"{rows[-1]['heightfield']['paired_pass']:.3f} / "
              f"{rows[-1]['mesh']['paired_pass']:.3f} s (MMM / mesh)", flush=True)
    text = table(rows) + '\n' + prose(NOTE, n=n, width=resolution[0], height=resolution[1],
                                      spp=spp, depth=depth, passes=PAIRED_PASSES,
                                      water=WATER_SAMPLES, cpu=cpu_description())
    output = Path(output)
    (output / f"{target_stem('tiles')}.md").write_text(text)
    print(text)
    return rows
