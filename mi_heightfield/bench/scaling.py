"""How the maximum mipmap scales against the Embree mesh, measured in one run.

For fBm fields of N x N cells: mipmap build and update time against tessellation plus
Embree BVH build, bytes per sample of both, primary-ray throughput for an oblique and a
grazing view (1024 x 1024 rays unless ``--rays`` says otherwise) and iterations per ray.
Every timing is the median of ``repeats`` runs after a warm-up run, with ``dr.eval`` and
``dr.sync_thread`` around the timed region; kernel compilation is in the warm-up only.
Writes ``figures/scaling.md`` and ``figures/scaling.png``.
"""

import time

import numpy as np
import drjit as dr
import mitsuba as mi

from . import FIGURES, markdown_table
from ..preview import camera_rays, perspective_sensor
from ..shape import tensor
from ..terrain import fbm
from ..tessellate import tessellate

VIEWS = {'oblique': ([1.5, -1.5, 1.1], [0, 0, 0.1]),
         'grazing': ([-0.95, -0.95, 0.36], [1.0, 0.6, 0.22])}


def median_time(run, repeats):
    """Median wall time of ``run()`` over ``repeats`` calls, after one warm-up call."""
    run()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return float(np.median(times))


def evaluated(*values):
    dr.eval(*values)
    dr.sync_thread()


def measure(n, rays, repeats):
    heights = fbm(n + 1, seed=n, amplitude=0.3)
    field = mi.load_dict({'type': 'heightfield', 'data': tensor(heights), 'leaf': 'triangles'})
    new_heights = mi.Float(heights.ravel() * 0.9)
    evaluated(new_heights)
    update = median_time(lambda: (field.mipmap.update(new_heights),
                                  evaluated(field.mipmap.maxima)), repeats)
    start = time.perf_counter()
    mesh = tessellate(heights)
    scene = mi.load_dict({'type': 'scene', 'mesh': mesh})
    evaluated(scene.bbox().min.x)
    mesh_build = time.perf_counter() - start
    samples = (n + 1) ** 2
    # Mesh data: float32 positions and uv per vertex, three uint32 per triangle.
    mesh_bytes = samples * (12 + 8) + 2 * n * n * 12
    row = {'N': n, 'update_ms': 1e3 * update, 'mesh_build_s': mesh_build,
           'mmm_bytes': field.mipmap.bytes_per_sample, 'mesh_bytes': mesh_bytes / samples}
    for view, (origin, target) in VIEWS.items():
        ray = camera_rays(perspective_sensor(origin, target, rays, rays))
        evaluated(ray.o.x)

        def ours():
            pi = field.ray_intersect_preliminary(ray)
            evaluated(pi.t, pi.prim_uv, pi.prim_index)

        def embree():
            pi = scene.ray_intersect_preliminary(ray)
            evaluated(pi.t, pi.prim_uv, pi.prim_index)
        t_ours, t_embree = median_time(ours, repeats), median_time(embree, repeats)
        iterations = field.trace(ray).iterations.numpy()
        row[view] = {'mmm': rays * rays / t_ours / 1e6, 'embree': rays * rays / t_embree / 1e6,
                     'mean': iterations.mean(), 'p99': np.percentile(iterations, 99),
                     'max': int(iterations.max())}
    del scene, mesh
    return row


def plot(rows, path):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    sizes = [r['N'] for r in rows]
    figure, (speed, steps) = plt.subplots(1, 2, figsize=(10, 4))
    for view, style in (('oblique', '-'), ('grazing', '--')):
        speed.plot(sizes, [r[view]['mmm'] for r in rows], 'o' + style, label=f'MMM {view}')
        speed.plot(sizes, [r[view]['embree'] for r in rows], 's' + style, label=f'Embree {view}')
        steps.plot(sizes, [r[view]['mean'] for r in rows], 'o' + style, label=f'mean {view}')
        steps.plot(sizes, [r[view]['p99'] for r in rows], '^' + style, label=f'p99 {view}')
    for axis in (speed, steps):
        axis.set_xscale('log', base=2)
        axis.set_xlabel('N (cells per side)')
        axis.legend(fontsize=8)
        axis.grid(alpha=0.3)
    speed.set_ylabel('primary rays (Mrays/s)')
    steps.set_ylabel('traversal iterations per ray')
    steps.set_yscale('log')
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main(sizes=(256, 512, 1024, 2048, 4096), rays=1024, repeats=5):
    FIGURES.mkdir(exist_ok=True)
    rows = []
    for n in sizes:
        rows.append(measure(n, rays, repeats))
        print(f"N={n} done", flush=True)
    table = markdown_table(
        ['N', 'MMM update (ms)', 'mesh + BVH build (s)', 'build ratio', 'MMM B/sample',
         'mesh B/sample (without BVH)', 'oblique Mrays/s MMM / Embree', 'grazing Mrays/s MMM / Embree',
         'iterations oblique mean / p99 / max', 'iterations grazing mean / p99 / max'],
        [[r['N'], f"{r['update_ms']:.1f}", f"{r['mesh_build_s']:.2f}",
          f"{r['mesh_build_s'] / (r['update_ms'] / 1e3):.0f}x", f"{r['mmm_bytes']:.2f}",
          f"{r['mesh_bytes']:.1f}"]
         + [f"{r[v]['mmm']:.1f} / {r[v]['embree']:.1f} ({r[v]['mmm'] / r[v]['embree']:.2f}x)"
            for v in VIEWS]
         + [f"{r[v]['mean']:.1f} / {r[v]['p99']:.0f} / {r[v]['max']}" for v in VIEWS]
         for r in rows])
    note = (f"\n{rays}x{rays} primary rays, fBm heights up to 0.3 over [-1, 1]^2, `triangles` "
            f"leaf against Embree on the same triangles; median of {repeats} after a warm-up, "
            f"all in one process.\n")
    (FIGURES / 'scaling.md').write_text(table + note)
    plot(rows, FIGURES / 'scaling.png')
    print(table + note)
