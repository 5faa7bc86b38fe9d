"""How the maximum mipmap scales against the Embree mesh, measured in one run.

For fBm and real-DEM fields of N x N cells (:func:`mi_heightfield.bench.workload`):
mipmap build and update time against tessellation plus Embree BVH build, bytes per
sample of both (data, and the process's peak resident memory), primary-ray throughput
for an oblique and a grazing view (1024 x 1024 rays unless ``--rays`` says otherwise)
and iterations per ray. Every timing is the median of ``repeats`` runs after a warm-up
run, with ``dr.eval`` and ``dr.sync_thread`` around the timed region; kernel compilation
is in the warm-up only. Each N runs in a fresh process (so that peak memory is its own),
the mipmap first, then the mesh on the same rays: every ratio is measured in that one
process. Above :data:`MESH_LIMIT` cells per side only the mipmap is measured.
Writes ``figures/scaling.md`` and ``figures/scaling.png``.
"""

import gc
import json
import subprocess
import sys
import time

import numpy as np
import drjit as dr
import mitsuba as mi

from . import FIGURES, WORKLOADS, markdown_table, memory_kib, reset_peak_memory, workload
from ..preview import camera_rays, perspective_sensor, render_preview, write_png
from ..shape import tensor
from ..tessellate import tessellate

VIEWS = {'oblique': ([1.5, -1.5, 1.1], [0, 0, 0.1]),
         'grazing': ([-0.95, -0.95, 0.36], [1.0, 0.6, 0.22])}
MESH_LIMIT = 4096
"""Largest N traced as a mesh: at 8192 the mesh alone (vertices, uv, indices) is 2.9 GB
before Embree's BVH, and its build would take about 2 minutes (4x the 4096 one)."""
SIZES = (256, 512, 1024, 2048, 4096, 8192, 16384)
QUICK_SIZES = (256, 512, 1024)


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


def trace_views(target, rays, repeats):
    """Mrays/s of ``target.ray_intersect_preliminary`` for every view."""
    speeds = {}
    for view, (origin, look_at) in VIEWS.items():
        ray = camera_rays(perspective_sensor(origin, look_at, rays, rays))
        evaluated(ray.o.x)

        def trace():
            pi = target.ray_intersect_preliminary(ray)
            evaluated(pi.t, pi.prim_uv, pi.prim_index)
        speeds[view] = rays * rays / median_time(trace, repeats) / 1e6
    return speeds


def iteration_counts(field, rays):
    counts = {}
    for view, (origin, look_at) in VIEWS.items():
        iterations = field.trace(camera_rays(perspective_sensor(origin, look_at, rays, rays)))
        iterations = iterations.iterations.numpy()
        counts[view] = {'mean': float(iterations.mean()),
                        'p99': float(np.percentile(iterations, 99)),
                        'max': int(iterations.max())}
    return counts


def measure(name, n, rays, repeats, output):
    """Every number of one (workload, N) row, the mipmap's and then the mesh's.

    Above :data:`MESH_LIMIT` a shaded oblique view of the field is also written to
    ``output/large_<name>_<N>.png`` (the proof that it renders, within the peak memory
    reported).
    """
    heights = workload(name, n)
    samples = (n + 1) ** 2
    row = {'workload': name, 'N': n}
    baseline = memory_kib('VmRSS')
    reset_peak_memory()
    start = time.perf_counter()
    field = mi.load_dict({'type': 'heightfield', 'data': tensor(heights), 'leaf': 'triangles'})
    evaluated(field.mipmap.maxima)
    row['mmm_build_s'] = time.perf_counter() - start
    new_heights = mi.Float(heights.ravel() * 0.9)
    evaluated(new_heights)
    row['update_ms'] = 1e3 * median_time(lambda: (field.mipmap.update(new_heights),
                                                  evaluated(field.mipmap.maxima)), repeats)
    field.mipmap.update(mi.Float(heights.ravel()))
    row['mmm_bytes'] = field.mipmap.bytes_per_sample
    row['mmm'] = trace_views(field, rays, repeats)
    row['iterations'] = iteration_counts(field, rays)
    if n > MESH_LIMIT:
        preview = render_preview(field, perspective_sensor(*VIEWS['oblique'], 960, 540))
        write_png(output / f'large_{name}_{n}.png', preview.image)
    row['mmm_rss'] = (memory_kib('VmHWM') - baseline) * 1024 / samples
    del field, new_heights
    gc.collect()
    if n > MESH_LIMIT:
        return row
    baseline = memory_kib('VmRSS')
    reset_peak_memory()
    start = time.perf_counter()
    scene = mi.load_dict({'type': 'scene', 'mesh': tessellate(heights)})
    evaluated(scene.bbox().min.x)
    row['mesh_build_s'] = time.perf_counter() - start
    # Mesh data: float32 positions and uv per vertex, three uint32 per triangle.
    row['mesh_bytes'] = (samples * (12 + 8) + 2 * n * n * 12) / samples
    row['embree'] = trace_views(scene, rays, repeats)
    row['mesh_rss'] = (memory_kib('VmHWM') - baseline) * 1024 / samples
    return row


def measure_in_subprocess(name, n, rays, repeats, output):
    """:func:`measure` in a fresh Python process (its own peak memory, its own caches)."""
    printed = subprocess.run(
        [sys.executable, '-m', 'mi_heightfield.bench.scaling', name, str(n), str(rays),
         str(repeats), str(output)], check=True, capture_output=True, text=True).stdout
    return json.loads(printed.strip().splitlines()[-1])


def _ratio(row, view):
    if 'embree' not in row:
        return f"{row['mmm'][view]:.1f} / - (mesh not built)"
    mmm, embree = row['mmm'][view], row['embree'][view]
    return f"{mmm:.1f} / {embree:.1f} ({mmm / embree:.2f}x)"


def table(rows, rays, repeats):
    def mesh(row, key, form):
        return form.format(row[key]) if key in row else '-'
    body = [[r['workload'], r['N'], f"{r['update_ms']:.1f}", f"{r['mmm_build_s']:.2f}",
             mesh(r, 'mesh_build_s', '{:.2f}'),
             f"{r['mesh_build_s'] / (r['update_ms'] / 1e3):.0f}x" if 'mesh_build_s' in r else '-',
             f"{r['mmm_bytes']:.2f} / {r['mmm_rss']:.1f}",
             f"{mesh(r, 'mesh_bytes', '{:.1f}')} / {mesh(r, 'mesh_rss', '{:.1f}')}"]
            + [_ratio(r, view) for view in VIEWS]
            + ["{mean:.1f} / {p99:.0f} / {max}".format(**r['iterations'][view]) for view in VIEWS]
            for r in rows]
    header = ['workload', 'N', 'MMM update (ms)', 'MMM load + build (s)',
              'mesh + BVH build (s)', 'update vs mesh build', 'MMM B/sample data / peak RSS',
              'mesh B/sample data / peak RSS', 'oblique Mrays/s MMM / Embree',
              'grazing Mrays/s MMM / Embree', 'iterations oblique mean / p99 / max',
              'iterations grazing mean / p99 / max']
    note = (f"\n{rays}x{rays} primary rays, heights up to 0.3 over [-1, 1]^2, `triangles` "
            f"leaf against Embree on the same triangles; median of {repeats} after a warm-up; "
            f"each N in its own process, MMM and mesh in the same one. Peak RSS is the "
            f"growth of the process's resident memory while building and tracing, per "
            f"height sample; it includes the rays' and results' buffers and the compiled "
            f"kernels, a constant that dominates at small N. The mesh is not built above N = {MESH_LIMIT}.\n")
    return markdown_table(header, body) + note


def plot(rows, path):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    figure, (speed, steps) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, colour in zip(WORKLOADS, ('tab:blue', 'tab:orange')):
        chosen = [r for r in rows if r['workload'] == name]
        meshed = [r for r in chosen if 'embree' in r]
        for view, style in (('oblique', '-'), ('grazing', '--')):
            speed.plot([r['N'] for r in chosen], [r['mmm'][view] for r in chosen], 'o' + style,
                       color=colour, label=f'MMM {name} {view}')
            speed.plot([r['N'] for r in meshed], [r['embree'][view] for r in meshed],
                       's' + style, color=colour, mfc='none', label=f'Embree {name} {view}')
            steps.plot([r['N'] for r in chosen], [r['iterations'][view]['mean'] for r in chosen],
                       'o' + style, color=colour, label=f'mean {name} {view}')
            steps.plot([r['N'] for r in chosen], [r['iterations'][view]['p99'] for r in chosen],
                       '^' + style, color=colour, mfc='none', label=f'p99 {name} {view}')
    for axis in (speed, steps):
        axis.set_xscale('log', base=2)
        axis.set_xlabel('N (cells per side)')
        axis.legend(fontsize=6, ncol=2)
        axis.grid(alpha=0.3)
    speed.set_ylabel('primary rays (Mrays/s)')
    steps.set_ylabel('traversal iterations per ray')
    steps.set_yscale('log')
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main(sizes=SIZES, rays=1024, repeats=5, output=FIGURES):
    output.mkdir(exist_ok=True)
    rows = []
    for name in WORKLOADS:
        for n in sizes:
            rows.append(measure_in_subprocess(name, n, rays, repeats, output))
            print(f"{name} N={n} done", flush=True)
    text = table(rows, rays, repeats)
    (output / 'scaling.md').write_text(text)
    (output / 'scaling.json').write_text(json.dumps(rows, indent=1))
    plot(rows, output / 'scaling.png')
    print(text)
    return rows


if __name__ == '__main__':
    import mi_heightfield  # noqa: F401  (variant, LLVM check, plugins)
    from pathlib import Path
    workload_name, size, ray_count, runs, folder = sys.argv[1:6]
    print(json.dumps(measure(workload_name, int(size), int(ray_count), int(runs), Path(folder))))
