"""How the maximum mipmap scales against the Embree mesh, measured in one run.

For fBm and real-DEM fields of N x N cells (:func:`mi_heightfield.bench.workload`):
mipmap build and update time against tessellation plus Embree BVH build, bytes per
sample of both (data, and the process's peak resident memory), primary-ray throughput
for an oblique and a grazing view from above the field's box and a low view from inside
it, below its highest peaks (1024 x 1024 rays unless ``--rays`` says otherwise), and
iterations per ray; the same rays also started at their camera's horizon table, as the
render loop traces them (:mod:`mi_heightfield.bench.viewed`), and the table's making. Every timing is the median of ``repeats`` runs after a warm-up
run, with ``dr.eval`` and ``dr.sync_thread`` around the timed region; kernel compilation
is in the warm-up only. Each N runs in a fresh process (so that peak memory is its own),
the mipmap first, then the mesh on the same rays; then the two are traced again in turns,
round by round, for the ratios: every ratio is measured in that one process, by calls that
alternate. Above :data:`MESH_LIMIT` cells per side only the mipmap is measured.
Writes ``figures/scaling.md`` and ``figures/scaling.png`` (``scaling_avx2.*`` for AVX2
kernels, see :func:`mi_heightfield.bench.target_stem`).
"""

import json
import sys
import time

import numpy as np
import drjit as dr
import mitsuba as mi

from . import (FIGURES, WORKLOADS, MemoryGrowth, embree_method, markdown_table,
               measure_every_size, prose, pyplot, size_axes, target_stem, times_in_turns,
               workload, write_results)
from .viewed import ViewedQueries, table_build
from ..horizon import PinholeView
from ..preview import camera_rays, perspective_sensor, render_preview, write_png
from ..shape import tensor
from ..tessellate import tessellate

#: Cameras ``(origin, target)`` in world space, over heights up to 0.3 on [-1, 1]^2: the
#: oblique and grazing views look from above the field's box, the low one from inside it
#: (0.26 high, over a corner no higher than 0.21 in either workload).
VIEWS = {'oblique': ([1.5, -1.5, 1.1], [0, 0, 0.1]),
         'grazing': ([-0.95, -0.95, 0.36], [1.0, 0.6, 0.22]),
         'low': ([-0.95, -0.95, 0.26], [1.0, 0.6, 0.12])}
MESH_LIMIT = 4096
"""Largest N traced as a mesh: at 8192 the mesh alone (vertices, uv, indices) is 2.9 GB
before Embree's BVH, and its build would take about 2 minutes (4x the 4096 one)."""

NOTE = """
{rays}x{rays} primary rays, heights up to 0.3 over [-1, 1]^2, `triangles` leaf. {method};
the first call's extra time (kernel compilation, or loading it from Dr.Jit's cache) is in
its own column. Memory per height sample: the data (mipmap; mesh vertices, uv and indices
without the BVH), the growth of the process's resident memory once built and traced (freed
memory returned first), and its peak growth while loading (the input array's copies) and
tracing; both include the rays' and results' buffers and the kernels, a constant that
dominates at small N. Process peak RSS: the whole process's while building and tracing,
the input array included. The mesh is not built above N = {mesh_limit}.
"""
HORIZON_NOTE = """
The same camera rays started where their camera's horizon table says they may first meet
the field (`horizon.py`), as `hf_path` and `hf_volpath` trace a pinhole camera's
rays; the same hits. The table is made once per camera position and field (the median of 5
makings after a first, not in the ray rate); the field, the field from the table and the
mesh take turns call by call.
"""
SIZES = (256, 512, 1024, 2048, 4096, 8192, 16384)
QUICK_SIZES = (256, 512, 1024)
PREVIEW_SIZES = (16384,)  # sizes also rendered to an image, the proof that they fit


def median_time(run, repeats):
    """Median wall time of ``run()`` over ``repeats`` calls, after one warm-up call."""
    return times_in_turns([run], repeats)[0][1]


def evaluated(*values):
    dr.eval(*values)
    dr.sync_thread()


def view_sensors(rays):
    """``(view, sensor)`` for every view of :data:`VIEWS`: its camera with a film of
    ``rays x rays`` pixels."""
    for view, (origin, look_at) in VIEWS.items():
        yield view, perspective_sensor(origin, look_at, rays, rays)


def as_is(target):
    """A target of :func:`trace_views` that traces every view's rays alike."""
    return lambda sensor: target


def from_horizon_table(field):
    """A target of :func:`trace_views`: ``field`` tracing each view's camera rays from
    its horizon table, as the render loop does (the table made before the timed calls)."""
    return lambda sensor: ViewedQueries(field, PinholeView.of(sensor))


def trace_views(makers, rays, repeats):
    """Per target, Mrays/s of its ``ray_intersect_preliminary`` for every view, and the
    seconds its first call took beyond the median (kernel compilation or cache load, per
    view): ``[(speeds, first_calls), ...]``. ``makers`` give each view's target from the
    view's sensor (:func:`as_is`, :func:`from_horizon_table`). The targets take turns in
    every timed round, so that a change in the machine's speed during the run affects them
    alike."""
    results = [({}, {}) for _ in makers]
    for view, sensor in view_sensors(rays):
        ray = camera_rays(sensor)
        evaluated(ray.o.x)
        targets = [make(sensor) for make in makers]

        def tracer(target):
            def trace():  # camera rays: coherent, as Mitsuba's integrators trace them
                pi = target.ray_intersect_preliminary(ray, coherent=True)
                evaluated(pi.t, pi.prim_uv, pi.prim_index)
            return trace
        timings = times_in_turns([tracer(target) for target in targets], repeats)
        for (speeds, first_calls), (first, median) in zip(results, timings):
            speeds[view] = rays * rays / median / 1e6
            first_calls[view] = first - median
    return results


def iteration_counts(make, rays):
    """Per view, the mean, p99 and maximum traversal iterations of its camera rays traced
    by ``make(sensor)`` (a maker of :func:`trace_views`)."""
    counts = {}
    for view, sensor in view_sensors(rays):
        iterations = make(sensor).trace(camera_rays(sensor)).iterations.numpy()
        counts[view] = {'mean': float(iterations.mean()),
                        'p99': float(np.percentile(iterations, 99)),
                        'max': int(iterations.max())}
    return counts


def table_costs(field, rays):
    """Per view, ``(milliseconds, bytes)`` of making its camera's horizon table over
    ``field`` (:func:`mi_heightfield.bench.viewed.table_build`)."""
    return {view: table_build(field, PinholeView.of(sensor))
            for view, sensor in view_sensors(rays)}


def benchmark_field(heights):
    """The ``heightfield`` of ``heights`` that the mesh is compared with (``triangles``
    leaf: the mesh's own surface)."""
    return mi.load_dict({'type': 'heightfield', 'data': tensor(heights), 'leaf': 'triangles'})


def update_ms(field, heights, repeats):
    """Milliseconds a rebuild of ``field``'s mipmap from new heights takes (the median)."""
    new_heights = mi.Float(heights.ravel() * 0.9)
    evaluated(new_heights)
    return 1e3 * median_time(lambda: (field.mipmap.update(new_heights),
                                      evaluated(field.mipmap.maxima)), repeats)


def measure(name, n, rays, repeats, output):
    """Every number of one (workload, N) row, the mipmap's and then the mesh's.

    At :data:`PREVIEW_SIZES` a shaded oblique view of the field is also written to
    ``output/large_<name>_<N>.png`` (the proof that it renders, within the peak memory
    reported).
    """
    heights = workload(name, n)
    samples = (n + 1) ** 2
    row = {'workload': name, 'N': n}
    memory = MemoryGrowth()
    start = time.perf_counter()
    field = benchmark_field(heights)
    evaluated(field.mipmap.maxima)
    row['mmm_build_s'] = time.perf_counter() - start
    row['mmm_bytes'] = field.mipmap.bytes_per_sample
    (row['mmm'], row['mmm_compile']), = trace_views([as_is(field)], rays, repeats)
    row['iterations'] = iteration_counts(as_is(field), rays)
    if n in PREVIEW_SIZES:
        preview = render_preview(field, perspective_sensor(*VIEWS['oblique'], 960, 540))
        write_png(output / f'large_{name}_{n}.png', preview.image)
    row['mmm_rss'] = memory.peak() / samples
    row['mmm_process_peak'] = memory.process_peak() / 2 ** 30
    row['mmm_steady'] = memory.held() / samples
    row['update_ms'] = update_ms(field, heights, repeats)
    # The camera rays from their horizon tables, after the memory measured above (a table
    # is kept on the field for its camera).
    row['iterations_table'] = iteration_counts(from_horizon_table(field), rays)
    row['table'] = table_costs(field, rays)
    if n > MESH_LIMIT:
        (row['mmm'], _), (row['mmm_table'], _) = trace_views(
            [as_is(field), from_horizon_table(field)], rays, repeats)
        return row
    del field
    memory = MemoryGrowth()
    start = time.perf_counter()
    scene = mi.load_dict({'type': 'scene', 'mesh': tessellate(heights)})
    evaluated(scene.bbox().min.x)
    row['mesh_build_s'] = time.perf_counter() - start
    # Mesh data: float32 positions and uv per vertex, three uint32 per triangle.
    row['mesh_bytes'] = (samples * (12 + 8) + 2 * n * n * 12) / samples
    (row['embree'], row['embree_compile']), = trace_views([as_is(scene)], rays, repeats)
    row['mesh_rss'] = memory.peak() / samples
    row['mesh_process_peak'] = memory.process_peak() / 2 ** 30
    row['mesh_steady'] = memory.held() / samples
    # The ratios: the field (built again, its memory measured above) and the mesh traced
    # in turns, round by round.
    field = benchmark_field(heights)
    (row['mmm'], _), (row['mmm_table'], _), (row['embree'], _) = trace_views(
        [as_is(field), from_horizon_table(field), as_is(scene)], rays, repeats)
    return row


def _ratio(row, view, key='mmm'):
    if 'embree' not in row:
        return f"{row[key][view]:.1f} / - (mesh not built)"
    mmm, embree = row[key][view], row['embree'][view]
    return f"{mmm:.1f} / {embree:.1f} ({mmm / embree:.2f}x)"


def table(rows, rays, repeats):
    def mesh(row, key, form):
        return form.format(row[key]) if key in row else '-'

    def first_call(row, key):  # the slower view's
        return f"{max(row[key].values()):.2f}" if key in row else '-'
    body = [[r['workload'], r['N'], f"{r['update_ms']:.1f}", f"{r['mmm_build_s']:.2f}",
             mesh(r, 'mesh_build_s', '{:.2f}'),
             f"{r['mesh_build_s'] / (r['update_ms'] / 1e3):.0f}x" if 'mesh_build_s' in r else '-',
             f"{r['mmm_bytes']:.2f} / {r['mmm_steady']:.1f} / {r['mmm_rss']:.1f}",
             f"{mesh(r, 'mesh_bytes', '{:.1f}')} / {mesh(r, 'mesh_steady', '{:.1f}')} / "
             f"{mesh(r, 'mesh_rss', '{:.1f}')}"]
            + [_ratio(r, view) for view in VIEWS]
            + ["{mean:.1f} / {p99:.0f} / {max}".format(**r['iterations'][view]) for view in VIEWS]
            + [f"{first_call(r, 'mmm_compile')} / {first_call(r, 'embree_compile')}",
               f"{r['mmm_process_peak']:.2f} / {mesh(r, 'mesh_process_peak', '{:.2f}')}"]
            for r in rows]
    header = (['workload', 'N', 'MMM update (ms)', 'MMM load + build (s)',
               'mesh + BVH build (s)', 'update vs mesh build',
               'MMM B/sample: data / RSS after / peak RSS',
               'mesh B/sample: data / RSS after / peak RSS']
              + [f'{view} Mrays/s MMM / Embree' for view in VIEWS]
              + [f'iterations {view} mean / p99 / max' for view in VIEWS]
              + ['first call extra (s) MMM / Embree', 'process peak RSS (GiB) MMM / mesh'])
    note = prose(NOTE, rays=rays, method=embree_method(repeats), mesh_limit=MESH_LIMIT)
    return markdown_table(header, body) + '\n' + note + '\n' + horizon_table(rows)


def horizon_table(rows):
    """The camera rays traced from their horizon tables, as the render loop traces them."""
    body = [[r['workload'], r['N']] + [_ratio(r, view, 'mmm_table') for view in VIEWS]
            + ["{mean:.1f} / {p99:.0f}".format(**r['iterations_table'][view]) for view in VIEWS]
            + [' / '.join(f"{r['table'][view][0]:.0f}" for view in VIEWS),
               ' / '.join(f"{r['table'][view][1] / 1e6:.1f}" for view in VIEWS)]
            for r in rows]
    header = (['workload', 'N'] + [f'{view} from the table: Mrays/s MMM / Embree'
                                   for view in VIEWS]
              + [f'iterations {view} mean / p99' for view in VIEWS]
              + [f'table making (ms) {" / ".join(VIEWS)}', 'table size (MB)'])
    return markdown_table(header, body) + '\n' + prose(HORIZON_NOTE)


def plot(rows, path):
    plt = pyplot()
    figure, (speed, steps) = plt.subplots(1, 2, figsize=(11, 4.2))
    for name, colour in zip(WORKLOADS, ('tab:blue', 'tab:orange')):
        chosen = [r for r in rows if r['workload'] == name]
        meshed = [r for r in chosen if 'embree' in r]
        for view, style in zip(VIEWS, ('-', '--', ':')):
            speed.plot([r['N'] for r in chosen], [r['mmm'][view] for r in chosen], 'o' + style,
                       color=colour, label=f'MMM {name} {view}')
            speed.plot([r['N'] for r in meshed], [r['embree'][view] for r in meshed],
                       's' + style, color=colour, mfc='none', label=f'Embree {name} {view}')
            steps.plot([r['N'] for r in chosen], [r['iterations'][view]['mean'] for r in chosen],
                       'o' + style, color=colour, label=f'mean {name} {view}')
            steps.plot([r['N'] for r in chosen], [r['iterations'][view]['p99'] for r in chosen],
                       '^' + style, color=colour, mfc='none', label=f'p99 {name} {view}')
    size_axes(speed, steps)
    speed.set_ylabel('primary rays (Mrays/s)')
    steps.set_ylabel('traversal iterations per ray')
    steps.set_yscale('log')
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main(sizes=SIZES, rays=1024, repeats=5, output=FIGURES):
    output.mkdir(exist_ok=True)
    rows = measure_every_size(__name__, sizes, rays, repeats, output)
    text = table(rows, rays, repeats)
    stem = target_stem('scaling')
    write_results(output, stem, text, rows)
    plot(rows, output / f'{stem}.png')
    print(text)
    return rows


if __name__ == '__main__':
    import mi_heightfield  # noqa: F401  (variant, LLVM check, plugins)
    from pathlib import Path
    workload_name, size, ray_count, runs, folder = sys.argv[1:6]
    print(json.dumps(measure(workload_name, int(size), int(ray_count), int(runs), Path(folder))))
