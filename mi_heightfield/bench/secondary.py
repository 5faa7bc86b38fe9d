"""Rays that start on the surface: bounce and shadow rays, the height field against Embree.

A path-traced frame traces far more rays from surface points than from the camera: one
bounce and one shadow ray per vertex of every path. This benchmark measures exactly
those rays. For fBm and real-DEM fields of N x N cells (the benchmarks' shared
:func:`mi_heightfield.bench.workload`), the oblique camera of the scaling benchmark shoots
one ray per pixel at the field tessellated into a mesh; Embree's hits are the surface
points. From each point Mitsuba's ``spawn_ray`` starts

* a **bounce** ray, cosine-distributed about the geometric normal (closest hit), and
* a **shadow** ray towards a sun from the south-west at 15, 30 and 60 degrees above the
  horizon (any hit, unbounded),

and the same rays are traced by the ``heightfield`` shape (``triangles`` leaf: the mesh's
own surface) and by Embree on the mesh, in one process. Reported per case: Mrays/s of
both and their ratio, the height field's mean, p99 and maximum iterations, and how often
the two agree on hit or miss (rays that graze a ridge may differ by rounding). A second
table traces the bounce rays with only a share of the lanes active, as the paths alive
after a few bounces (:func:`measure_occupancy`); a third, the shadow rays from the points
that face the sun alone, the ones ``hf_path`` traces (:func:`measure_lit_side`). Writes
``figures/secondary.md`` and ``figures/secondary.png`` (``secondary_avx2.*`` for AVX2
kernels, see :func:`target_stem`).
"""

import json
import os
import sys

import numpy as np
import drjit as dr
import mitsuba as mi

from . import (FIGURES, WORKLOADS, embree_method, markdown_table, measure_every_size,
               measure_in_subprocess, prose, pyplot, size_axes, target_stem, times_in_turns,
               workload, write_results)
from .. import runtime
from .scaling import VIEWS, evaluated
from ..grouping import field_axes, in_direction_order, ordered_rays
from ..preview import camera_rays, perspective_sensor
from ..shape import tensor
from ..tessellate import tessellate

SIZES = (512, 1024, 2048, 4096)
QUICK_SIZES = (256, 512)
SUN_ELEVATIONS = (15, 30, 60)  # degrees above the horizon
SUN_AZIMUTH = np.radians(225)   # the sun stands in the south-west, as in the frames
SEED = 7
#: The bounce rays once more, the field tracing them grouped by direction, as ``hf_path``
#: traces its first bounces (:class:`GroupedQueries`).
GROUPED_BOUNCE = 'bounce, grouped'

# Bounces traced by the occupancy measurement (measure_occupancy), and its field size.
OCCUPANCY_VERTICES = 4
OCCUPANCY_N = 1024

OCCUPANCY_NOTE = """
Sparse packets: the bounce rays above, of which only a random share of the lanes is
traced, as the paths still alive at the given bounce of a path tracer (the share is the
bounce rays' hit fraction to the power of the bounce's number minus one: every path that
escapes ends). Mrays/s count the active rays only; packet iterations are the mean over
packets of their slowest active lane's (0 where none is active).
"""

LIT_SIDE_NOTE = """
Lit side: the shadow rays of the first table from the points whose geometric normal faces
the sun, traced on their own (in the order of their pixels). The others point into the
surface, and `spawn_ray` starts them just under it; Mitsuba's `path` traces them, `hf_path`
does not (its BSDF is zero there).
"""

NOTE = """
CPU: {cpu}. Primary: the camera rays that found the surface points. Packet iterations: the
mean over SIMD packets of their slowest lane's iterations (what a packet's time follows);
ns per packet iteration: one core's time per loop iteration of a packet.

Rays from Embree's hits of the oblique camera's {rays}x{rays} pixels on the tessellated
field, started with Mitsuba's `spawn_ray`: bounce rays cosine-distributed about the normal
(closest hit), shadow rays towards a south-west sun at the given elevation (any hit). MMM:
the `heightfield` shape, `triangles` leaf. {method}. Bounce, grouped: the same bounce rays,
which the field traces in an order grouped by direction, as `hf_path` traces the first
bounces of its paths (the ordering, the gather of the rays and the scatter of the hits back
into their order timed with it; Embree traces them in their own order, as Mitsuba's `path`
does); packet iterations in the order traced.
"""


def sun_direction(elevation_degrees):
    """Unit vector towards a sun ``elevation_degrees`` up, in the south-west (z up)."""
    e = np.radians(elevation_degrees)
    return [float(np.cos(e) * np.cos(SUN_AZIMUTH)), float(np.cos(e) * np.sin(SUN_AZIMUTH)),
            float(np.sin(e))]


def surface_points(scene, rays):
    """Embree's hits of the oblique camera's ``rays x rays`` pixels on ``scene``'s mesh,
    and the camera rays that found them."""
    ray = camera_rays(perspective_sensor(*VIEWS['oblique'], rays, rays))
    si = scene.ray_intersect(ray)
    index = mi.UInt32(np.flatnonzero(si.is_valid().numpy()).astype(np.uint32))
    si, ray = dr.gather(mi.SurfaceInteraction3f, si, index), dr.gather(mi.Ray3f, ray, index)
    dr.eval(si, ray)
    return si, ray


def cosine_directions(si, seed=SEED):
    """World directions cosine-distributed about each point's geometric normal."""
    rng = np.random.default_rng(seed)
    sample = mi.Point2f(*rng.random((2, dr.width(si.t)), dtype=np.float32))
    return mi.Frame3f(si.n).to_world(mi.warp.square_to_cosine_hemisphere(sample))


def ray_sets(si, camera_ray):
    """``{kind: (ray, any_hit)}``: the camera rays that found the surface points, the
    bounce rays and one shadow set per sun elevation."""
    sets = {'primary': (camera_ray, False),
            'bounce': (si.spawn_ray(cosine_directions(si)), False)}
    for elevation in SUN_ELEVATIONS:
        direction = mi.Vector3f(sun_direction(elevation))
        sets[f'shadow {elevation}°'] = (si.spawn_ray(direction + 0 * si.p), True)
    for ray, _ in sets.values():
        dr.make_opaque(ray)
    return sets


def coherent(kind):
    """Whether Embree is told the rays of ``kind`` are coherent: camera rays are, as
    Mitsuba's integrators trace them (up to 1.7x faster on a grazing view); rays from
    surface points are not."""
    return kind == 'primary'


class GroupedQueries:
    """A field's queries as ``hf_path`` traces a wavefront's bounce and shadow rays: in an
    order grouped by direction (:mod:`mi_heightfield.grouping`), the ordering, the rays'
    gather and the results' scatter back included (Embree traces the rays in their own
    order, as Mitsuba's ``path`` does; in that order it is not faster)."""

    def __init__(self, field):
        self.field = field
        self.axes = field_axes([field])

    def _grouped(self, query, ray, active):
        return in_direction_order(lambda r, a: query(r, active=a), ray, active, self.axes)

    def ray_intersect_preliminary(self, ray, coherent=False, active=True):
        return self._grouped(self.field.ray_intersect_preliminary, ray, active)

    def ray_test(self, ray, coherent=False, active=True):
        return self._grouped(self.field.ray_test, ray, active)

    def trace(self, ray, active=True, any_hit=False):
        """The traversal of the rays in the order the lanes trace them (whose packets'
        iterations are what the grouping changes)."""
        _, ordered, ordered_active = ordered_rays(ray, active, self.axes)
        return self.field.trace(ordered, ordered_active, any_hit=any_hit)


def timed_query(target, ray, any_hit, coherent_rays=False, active=True):
    """A call that traces ``ray`` on ``target`` (any hit or closest hit) where ``active``,
    waits for it and returns whether each ray hit (or was blocked)."""
    def run():
        if any_hit:
            blocked = target.ray_test(ray, coherent=coherent_rays, active=active)
            evaluated(blocked)
            return blocked
        pi = target.ray_intersect_preliminary(ray, coherent=coherent_rays, active=active)
        evaluated(pi.t, pi.prim_uv, pi.prim_index)
        return dr.isfinite(pi.t)
    return run


def paired_throughput(targets, ray, any_hit, repeats, coherent_rays=False, active=None):
    """Mrays/s of each of ``targets`` on ``ray`` (on its ``active`` rays, if given): the
    median of ``repeats`` timed calls after a first one, the targets taking turns in every
    round, so that a change in the machine's load over the run affects them alike."""
    traced = dr.width(ray.o) if active is None else int(dr.count(active)[0])
    active = True if active is None else active
    runs = [timed_query(target, ray, any_hit, coherent_rays, active) for target in targets]
    return [traced / median / 1e6 for _, median in times_in_turns(runs, repeats)]


def throughput_row(field, scene, ray, any_hit, repeats, coherent_rays=False, **labels):
    """``labels`` with both sides' Mrays/s on ``ray`` (:func:`paired_throughput`) and the
    field's packet iterations: one row of the tables that compare a ray set alone."""
    iterations = field.trace(ray, any_hit=any_hit).iterations.numpy()
    mmm, embree = paired_throughput((field, scene), ray, any_hit, repeats, coherent_rays)
    return {**labels, 'mmm': mmm, 'embree': embree, 'packet': packet_iterations(iterations)}


def ratio_cells(row):
    """A row's table cells: both sides' Mrays/s, their ratio and the packet iterations."""
    return [f"{row['mmm']:.2f} / {row['embree']:.2f}", f"{row['mmm'] / row['embree']:.2f}x",
            f"{row['packet']:.1f}"]


def hits(query, ray, any_hit):
    if any_hit:
        return query.ray_test(ray).numpy()
    return np.isfinite(query.ray_intersect_preliminary(ray).t.numpy())


def hit_statistics(field_hits, mesh_hits):
    """How often the mesh is hit (or blocks), and how often both sides agree."""
    return {'hit_fraction': float(mesh_hits.mean()),
            'agreement': float((field_hits == mesh_hits).mean())}


def packet_iterations(iterations):
    """Mean over SIMD packets (consecutive rays, the CPU's vector width) of the most
    iterations a lane of the packet takes: a packet loops until its last lane is done,
    so this, not the mean, is what a wavefront's time follows."""
    width = runtime.llvm_target()[2]
    whole = len(iterations) // width * width
    return float(iterations[:whole].reshape(-1, width).max(axis=1).mean())


def cpu_description():
    """The CPU's model name (``lscpu``), and the LLVM target and vector width the
    kernels are compiled for (an emulated AVX2 target says so)."""
    model = next((line.split(':', 1)[1].strip() for line in open('/proc/cpuinfo')
                  if line.startswith('model name')), 'unknown CPU')
    cpu, _, width = runtime.llvm_target()
    emulated = ' (AVX2 emulated: MI_HEIGHTFIELD_TARGET=avx2)' if runtime.EMULATED_AVX2 else ''
    return (f"{model}, {os.cpu_count()} cores; kernels for LLVM target {cpu}, "
            f"{width} lanes{emulated}")


def field_and_mesh(name, n):
    """The benchmark field ``name`` of ``n`` cells as a ``heightfield`` (``triangles``
    leaf, flat normals) and as a mesh scene."""
    heights = workload(name, n)
    field = mi.load_dict({'type': 'heightfield', 'data': tensor(heights), 'leaf': 'triangles',
                          'normals': 'flat'})
    return field, mi.load_dict({'type': 'scene', 'mesh': tessellate(heights)})


def field_and_rays(name, n, rays):
    """:func:`field_and_mesh`, and the ray sets of :func:`ray_sets` from the mesh's hits
    of the oblique camera's ``rays x rays`` pixels."""
    field, scene = field_and_mesh(name, n)
    return field, scene, ray_sets(*surface_points(scene, rays))


def measure(name, n, rays, repeats):
    """Every row of one (workload, N): each ray kind on the field and on the mesh."""
    field, scene, sets = field_and_rays(name, n, rays)
    grouped = GroupedQueries(field)
    sides = {kind: field for kind in sets}
    sets[GROUPED_BOUNCE], sides[GROUPED_BOUNCE] = sets['bounce'], grouped
    rows = []
    for kind, (ray, any_hit) in sets.items():
        iterations = sides[kind].trace(ray, any_hit=any_hit).iterations.numpy()
        rows.append({
            'workload': name, 'N': n, 'kind': kind, 'rays': dr.width(ray.o),
            **dict(zip(('mmm', 'embree'), paired_throughput((sides[kind], scene), ray,
                                                            any_hit, repeats,
                                                            coherent(kind)))),
            'mean': float(iterations.mean()), 'p99': float(np.percentile(iterations, 99)),
            'max': int(iterations.max()), 'packet': packet_iterations(iterations),
            **hit_statistics(hits(sides[kind], ray, any_hit), hits(scene, ray, any_hit))})
    for row in rows:  # one core's seconds per packet iteration, from the median time
        packets = row['rays'] / runtime.llvm_target()[2]
        row['packet_ns'] = 1e3 * os.cpu_count() / row['mmm'] * row['rays'] / (
            packets * row['packet'])
    return rows


def measure_occupancy(name, n, rays, repeats, vertices=OCCUPANCY_VERTICES):
    """Bounce rays of which only the paths still alive are traced: at the ``k``-th
    bounce, a random share ``hit^k`` of the lanes (``hit``: the bounce rays' hit fraction,
    as if every path that escapes ended there), for ``k`` in ``range(vertices)``.

    In a path-traced frame the rays of one bounce are traced by one SIMD packet per group
    of lanes, alive or not. Embree's time follows the rays it is given; the traversal's
    follows its packets' slowest lane, so the sparser the packets, the less it gains.
    """
    field, scene, sets = field_and_rays(name, n, rays)
    ray, _ = sets['bounce']
    hit = float(hits(scene, ray, False).mean())
    rng = np.random.default_rng(SEED)
    rows = []
    for vertex in range(vertices):
        share = hit ** vertex
        active = mi.Bool(rng.random(dr.width(ray.o)) < share)
        dr.make_opaque(active)
        iterations = field.trace(ray, active).iterations.numpy()
        mmm, embree = paired_throughput((field, scene), ray, False, repeats, active=active)
        rows.append({'workload': name, 'N': n, 'bounce': vertex + 1,
                     'active': float(active.numpy().mean()), 'mmm': mmm, 'embree': embree,
                     'packet': packet_iterations(iterations)})
    return rows


def measure_lit_side(name, n, rays, repeats):
    """The shadow rays of :func:`ray_sets` from the surface points whose geometric normal
    faces the sun (``n . sun > 0``): the shadow rays a path tracer that skips directions
    under the surface traces. Per sun elevation: their share, both sides' Mrays/s on them
    alone and the height field's packet iterations."""
    field, scene = field_and_mesh(name, n)
    si, camera_ray = surface_points(scene, rays)
    sets = ray_sets(si, camera_ray)
    normals = np.asarray(si.n.numpy()).T  # one row per surface point
    rows = []
    for elevation in SUN_ELEVATIONS:
        kind = f'shadow {elevation}°'
        lit = np.flatnonzero(normals @ np.array(sun_direction(elevation)) > 0)
        ray = dr.gather(mi.Ray3f, sets[kind][0], mi.UInt32(lit.astype(np.uint32)))
        dr.make_opaque(ray)
        rows.append(throughput_row(field, scene, ray, True, repeats, workload=name, N=n,
                                   kind=kind, lit=len(lit) / dr.width(si.t)))
    return rows


def lit_side_table(rows):
    body = [[r['workload'], r['N'], r['kind'], f"{r['lit']:.1%}", *ratio_cells(r)]
            for r in rows]
    header = ['workload', 'N', 'rays', 'facing the sun', 'Mrays/s MMM / Embree', 'ratio',
              'packet iterations']
    return markdown_table(header, body) + '\n' + prose(LIT_SIDE_NOTE)


def occupancy_table(rows):
    body = [[r['workload'], r['N'], r['bounce'], f"{r['active']:.1%}", *ratio_cells(r)]
            for r in rows]
    header = ['workload', 'N', 'bounce', 'lanes active', 'Mrays/s of active rays MMM / Embree',
              'ratio', 'packet iterations']
    return markdown_table(header, body) + '\n' + prose(OCCUPANCY_NOTE)


def table(rows, rays, repeats):
    body = [[r['workload'], r['N'], r['kind'], f"{r['rays']:,}",
             f"{r['mmm']:.2f} / {r['embree']:.2f}", f"{r['mmm'] / r['embree']:.2f}x",
             f"{r['mean']:.1f} / {r['p99']:.0f} / {r['max']}", f"{r['packet']:.1f}",
             f"{r['packet_ns']:.0f}", f"{r['hit_fraction']:.1%}",
             f"{r['agreement']:.4%}"] for r in rows]
    header = ['workload', 'N', 'rays', 'count', 'Mrays/s MMM / Embree', 'ratio',
              'iterations mean / p99 / max', 'packet iterations', 'ns per packet iteration',
              'blocked or hit', 'hit/miss agreement']
    note = prose(NOTE, cpu=cpu_description(), rays=rays, method=embree_method(repeats))
    return markdown_table(header, body) + '\n' + note


def plot(rows, path):
    plt = pyplot()
    kinds = list(dict.fromkeys(r['kind'] for r in rows))
    figure, (ratio, steps) = plt.subplots(1, 2, figsize=(11, 4.2))
    for kind, colour in zip(kinds, plt.cm.viridis(np.linspace(0, 0.9, len(kinds)))):
        for name, style in zip(WORKLOADS, ('-', '--')):
            chosen = [r for r in rows if r['kind'] == kind and r['workload'] == name]
            sizes = [r['N'] for r in chosen]
            ratio.plot(sizes, [r['mmm'] / r['embree'] for r in chosen], 'o' + style,
                       color=colour, label=f'{kind}, {name}')
            steps.plot(sizes, [r['mean'] for r in chosen], 'o' + style, color=colour,
                       label=f'{kind}, {name}')
    ratio.axhline(1.0, color='grey', lw=0.8)
    ratio.axhline(1.5, color='grey', lw=0.8, ls=':')
    ratio.set_ylabel('throughput MMM / Embree')
    steps.set_ylabel('mean traversal iterations per ray')
    size_axes(ratio, steps)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main(sizes=SIZES, rays=1024, repeats=5, output=FIGURES):
    output.mkdir(exist_ok=True)
    rows = [row for rows in measure_every_size(__name__, sizes, rays, repeats) for row in rows]
    occupancy_n = min(sizes, key=lambda n: abs(n - OCCUPANCY_N))
    occupancy, lit_side = ([row for name in WORKLOADS for row in measure_in_subprocess(
        __name__, name, occupancy_n, rays, repeats, part)] for part in ('occupancy', 'lit'))
    text = (table(rows, rays, repeats) + '\n' + occupancy_table(occupancy) + '\n'
            + lit_side_table(lit_side))
    stem = target_stem('secondary')
    write_results(output, stem, text, {'rays': rows, 'occupancy': occupancy,
                                       'lit_side': lit_side})
    plot(rows, output / f'{stem}.png')
    print(text)
    return rows


if __name__ == '__main__':
    import mi_heightfield  # noqa: F401  (variant, LLVM check, plugins)
    workload_name, size, ray_count, runs = sys.argv[1:5]
    measurement = {'occupancy': measure_occupancy, 'lit': measure_lit_side}.get(
        (sys.argv[5:] or [None])[0], measure)
    print(json.dumps(measurement(workload_name, int(size), int(ray_count), int(runs))))
