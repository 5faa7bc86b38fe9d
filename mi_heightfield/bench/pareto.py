"""What accuracy costs in time: error against throughput for every way to trace a field.

Methods, all on the same field and the same 1024 x 1024 camera rays of one view:

* the maximum mipmap with the exact ``bilinear`` leaf, the ``triangles`` leaf, the
  ``search`` leaf at several (linear, binary) step counts, and the bilinear leaf with
  level of detail (``lod_angle`` of 0.5 to 4 pixels);
* the field tessellated into an Embree mesh subdivided ``k = 1, 2, 4, 8`` times per cell
  (``k = 1`` is the ``triangles`` surface, larger ``k`` converge to the bilinear one). Its
  throughput is reported without the BVH build (a static scene) and with it, for one
  frame of rays (a field that changes every frame).

Errors are measured against the brute-force float64 bilinear reference
(:func:`mi_heightfield.reference.intersect`) on a regular subset of the rays: the hit/miss
disagreement rate and the relative error of ``t`` (median and p99 over rays both hit).
The image error is the RMSE, relative to the mean, of a flat-shaded frame (one ray per
pixel centre, geometric normals) against the converged frame: the exact bilinear leaf
averaged over 4 x 4 rays per pixel. The exact leaf's own error is then its aliasing,
the floor every method shares. Timings: warm-up, then the median of ``repeats`` runs, all
in one process.

Level of detail only prunes nodes narrower than a pixel, which a 512^2 field seen by
1024^2 rays hardly has; :func:`lod_study` measures it again on a 4096^2 field, against
the exact leaf on every ray. Writes ``figures/pareto.md``, ``figures/pareto.png`` and
``figures/lod.md`` (``pareto_avx2.*`` and ``lod_avx2.md`` for AVX2 kernels, see
:func:`mi_heightfield.bench.target_stem`).
"""

import json
import time
from dataclasses import dataclass

import numpy as np
import drjit as dr
import mitsuba as mi

from . import FIGURES, WORKLOADS, markdown_table, target_stem, workload
from .scaling import VIEWS as SCALING_VIEWS, evaluated, median_time
from ..preview import camera_rays, perspective_sensor, shade
from ..reference import grid_from_world, intersect, rays_to_grid
from ..shape import tensor
from ..tessellate import tessellate

SEARCH_STEPS = ((2, 1), (4, 2), (8, 4), (16, 8))
LOD_PIXELS = (0.5, 1, 2, 4)
SUBDIVISIONS = (1, 2, 4, 8)
FOV_DEGREES = 45.0
#: The scaling benchmark's two views from above the box (what accuracy costs does not
#: depend on where a ray starts).
VIEWS = {name: SCALING_VIEWS[name] for name in ('oblique', 'grazing')}


@dataclass
class Method:
    """One way of tracing the field: a label, a family (for the plot) and how to build it."""
    label: str
    family: str
    build: object  # () -> object with ray_intersect_preliminary / compute_surface_interaction


def methods(heights, rays_per_side):
    """Every method of the module docstring, built lazily (one at a time in memory)."""
    data = tensor(heights)
    pixel = np.radians(FOV_DEGREES) / rays_per_side

    def field(**params):
        return lambda: mi.load_dict({'type': 'heightfield', 'data': data, **params})

    def mesh(k):
        return lambda: mi.load_dict({'type': 'scene', 'mesh': tessellate(heights, subdivision=k)})
    found = [Method('MMM bilinear (exact)', 'MMM exact', field(leaf='bilinear')),
             Method('MMM triangles (exact)', 'MMM exact', field(leaf='triangles'))]
    found += [Method(f'MMM search {a}+{b}', 'MMM search',
                     field(leaf='search', search_linear_steps=a, search_binary_steps=b))
              for a, b in SEARCH_STEPS]
    found += [Method(f'MMM bilinear, LOD {p} px', 'MMM LOD',
                     field(leaf='bilinear', lod_angle=p * pixel)) for p in LOD_PIXELS]
    found += [Method(f'Embree mesh k={k}', 'Embree mesh', mesh(k)) for k in SUBDIVISIONS]
    return found


def reference_subset(ray, rays_per_side, stride):
    """Indices of every ``stride``-th ray in both image directions."""
    rows = np.arange(0, rays_per_side, stride)
    return (rows[:, None] * rays_per_side + rows[None, :]).ravel()


def reference_hits(heights, ray, subset):
    """Float64 brute-force ``t`` of the rays ``subset`` against the bilinear surface."""
    rows, cols = heights.shape
    matrix = grid_from_world(rows, cols)
    o = np.stack([c.numpy() for c in ray.o], -1)[subset]
    d = np.stack([c.numpy() for c in ray.d], -1)[subset]
    o, d = rays_to_grid(matrix, o, d)
    return intersect(heights, o, d, leaf='bilinear')[0]


def t_errors(t, reference):
    """Hit/miss disagreement rate and relative t error (median, p99) where both hit."""
    hit, hit_ref = np.isfinite(t), np.isfinite(reference)
    both = hit & hit_ref
    relative = np.abs(t[both] - reference[both]) / reference[both]
    return float(np.mean(hit != hit_ref)), float(np.median(relative)), \
        float(np.percentile(relative, 99))


@dataclass
class View:
    """The rays of one camera view, with the subset and float64 reference for errors."""
    name: str
    sensor: object
    ray: object
    subset: np.ndarray
    reference: np.ndarray


def build(method):
    """``(target, seconds)``: the method's shape or mesh scene, built (BVH or mipmap)."""
    start = time.perf_counter()
    target = method.build()
    evaluated(target.bbox().min.x)
    return target, time.perf_counter() - start


def measure(method, target, build_seconds, view, repeats):
    """Time and score one built method on one view: a row of results."""
    def trace():  # camera rays: coherent, as Mitsuba's integrators trace them
        pi = target.ray_intersect_preliminary(view.ray, coherent=True)
        evaluated(pi.t, pi.prim_uv, pi.prim_index)
        return pi
    seconds = median_time(trace, repeats)
    pi = trace()
    si = (pi.compute_surface_interaction(view.ray) if isinstance(target, mi.Scene)
          else target.compute_surface_interaction(view.ray, pi))
    disagree, median, p99 = t_errors(pi.t.numpy()[view.subset], view.reference)
    rays = dr.width(view.ray.o.x)
    iterations = (float('nan') if isinstance(target, mi.Scene)
                  else float(target.trace(view.ray).iterations.numpy().mean()))
    return {'label': method.label, 'family': method.family, 'view': view.name,
            'build_s': build_seconds, 'mrays': rays / seconds / 1e6,
            'mrays_with_build': rays / (seconds + build_seconds) / 1e6,
            'disagree': disagree, 'median': median, 'p99': p99, 'iterations': iterations,
            'image': shade(view.ray, si, dr.isfinite(pi.t))}


CONVERGED_SAMPLES = 4  # per pixel and axis: the converged image averages 4 x 4 rays


def converged_image(field, sensor):
    """The exact field's flat-shaded frame averaged over stratified sub-pixel positions:
    what an anti-aliased render converges to (``(pixels, 3)`` NumPy)."""
    image = 0
    for i in range(CONVERGED_SAMPLES):
        for j in range(CONVERGED_SAMPLES):
            offset = ((i + 0.5) / CONVERGED_SAMPLES, (j + 0.5) / CONVERGED_SAMPLES)
            ray = camera_rays(sensor, offset)
            pi = field.ray_intersect_preliminary(ray)
            image = image + shade(ray, field.compute_surface_interaction(ray, pi),
                                  dr.isfinite(pi.t))
    return image / CONVERGED_SAMPLES ** 2


def image_rmse(image, reference):
    """RMSE of ``image`` against ``reference``, relative to the reference's mean."""
    return float(np.sqrt(np.mean((image - reference) ** 2)) / np.mean(reference))


def workloads(quick):
    """(name, heights) pairs: fBm terrain and the real DEM, at one size."""
    n = 128 if quick else 512
    return [(f'{name} {n}x{n}', workload(name, n)) for name in WORKLOADS]


def camera_view(heights, name, rays_per_side, stride, reference=None):
    """One view's rays with its error reference: the float64 brute force on every
    ``stride``-th ray, or ``reference(ray)`` (t of every ray) when given."""
    origin, target = VIEWS[name]
    sensor = perspective_sensor(origin, target, rays_per_side, rays_per_side, fov=FOV_DEGREES)
    ray = camera_rays(sensor)
    evaluated(ray.o.x)
    if reference is not None:
        return View(name, sensor, ray, np.arange(rays_per_side ** 2), reference(ray))
    subset = reference_subset(ray, rays_per_side, stride)
    return View(name, sensor, ray, subset, reference_hits(heights, ray, subset))


def run(name, cameras, candidates, repeats):
    """Rows for every candidate method and camera on one field; each method is built
    once. The first candidate must be the exact bilinear leaf: its anti-aliased frame
    (:func:`converged_image`) is the reference of every image RMSE."""
    rows, converged = [], {}
    for method in candidates:
        target, seconds = build(method)
        rows += [measure(method, target, seconds, camera, repeats) for camera in cameras]
        if not converged:
            converged = {camera.name: converged_image(target, camera.sensor)
                         for camera in cameras}
        del target
        print(f"  {name}: {method.label} done", flush=True)
    for row in rows:
        row['rmse'] = image_rmse(row.pop('image'), converged[row['view']])
        row['workload'] = name
    return sorted(rows, key=lambda row: row['view'] != cameras[0].name)


def exact_cameras(heights, rays_per_side):
    """Every view with the exact bilinear leaf's distance on each of its rays as the
    reference; the field it takes is freed on return, before anything is timed."""
    exact = mi.load_dict({'type': 'heightfield', 'data': tensor(heights)})
    return [camera_view(heights, view, rays_per_side, 1,
                        reference=lambda ray: exact.trace(ray).t.numpy()) for view in VIEWS]


def lod_study(n, rays_per_side, repeats):
    """Level of detail where it matters, on an fBm field of ``n`` cells whose cells are
    smaller than a pixel: errors against the exact bilinear leaf on every ray."""
    heights = workload('fbm', n)
    cameras = exact_cameras(heights, rays_per_side)
    candidates = [m for m in methods(heights, rays_per_side)
                  if m.family == 'MMM LOD' or m.label == 'MMM bilinear (exact)']
    return run(f'fbm {n}x{n}', cameras, candidates, repeats)


ERROR_FLOOR = {'median': 1e-9, 'rmse': 1e-4}  # errors of 0 are drawn at these floors


def plot(rows, path):
    """Error against throughput: median relative t error (top) and image RMSE (bottom)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    panels = sorted({(r['workload'], r['view']) for r in rows})
    figure, axes = plt.subplots(2, len(panels), figsize=(4.2 * len(panels), 7.5), squeeze=False)
    markers = {'MMM exact': 'o', 'MMM search': '^', 'MMM LOD': 'D', 'Embree mesh': 's'}
    for column, panel in enumerate(panels):
        for axis, error in zip(axes[:, column], ERROR_FLOOR):
            for family, marker in markers.items():
                chosen = [r for r in rows if r['family'] == family
                          and (r['workload'], r['view']) == panel]
                errors = [max(r[error], ERROR_FLOOR[error]) for r in chosen]
                axis.plot([r['mrays'] for r in chosen], errors, marker, label=family)
                if family == 'Embree mesh':
                    axis.plot([r['mrays_with_build'] for r in chosen], errors, 's', mfc='none',
                              color=axis.lines[-1].get_color(), label='Embree incl. BVH build')
            axis.set_xscale('log')
            axis.set_yscale('log')
            axis.set_xlabel('primary rays (Mrays/s)')
            axis.set_title(', '.join(panel), fontsize=9)
            axis.grid(alpha=0.3)
    axes[0][0].set_ylabel('median relative t error vs float64 bilinear')
    axes[1][0].set_ylabel('image RMSE vs converged frame')
    axes[0][0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)


COLUMNS = ['workload', 'view', 'method', 'Mrays/s', 'Mrays/s incl. build (one frame)',
           'build (s)', 'iterations (mean)', 'hit/miss disagreement',
           'rel. t error median / p99', 'image RMSE']


def table(rows):
    return markdown_table(COLUMNS, [
        [r['workload'], r['view'], r['label'], f"{r['mrays']:.2f}",
         f"{r['mrays_with_build']:.2f}", f"{r['build_s']:.3f}",
         '-' if np.isnan(r['iterations']) else f"{r['iterations']:.1f}", f"{r['disagree']:.2e}",
         f"{r['median']:.1e} / {r['p99']:.1e}", f"{r['rmse']:.2e}"] for r in rows])


def main(quick=False, repeats=5, output=FIGURES):
    output.mkdir(exist_ok=True)
    rays_per_side, stride = (256, 16) if quick else (1024, 32)
    rows = []
    for name, heights in workloads(quick):
        cameras = [camera_view(heights, view, rays_per_side, stride) for view in VIEWS]
        rows += run(name, cameras, methods(heights, rays_per_side), repeats)
    lod_size = 1024 if quick else 4096
    lod_rows = lod_study(lod_size, rays_per_side, repeats)
    note = (f"\n{rays_per_side}x{rays_per_side} primary rays (fov {FOV_DEGREES:g} degrees); "
            f"errors on every {stride}th ray in both directions against the float64 brute-force "
            f"bilinear reference; image RMSE (relative to the mean) of a flat-shaded frame "
            f"(one ray per pixel centre) against the converged frame (the exact bilinear "
            f"leaf, {CONVERGED_SAMPLES}x{CONVERGED_SAMPLES} rays per pixel); median of "
            f"{repeats} after a warm-up, all in one process; every method is told the rays "
            f"are coherent (Embree's meshes use it, as Mitsuba's integrators do for camera "
            f"rays).\n")
    lod_note = (f"\nLevel of detail on fBm {lod_size}x{lod_size}, where a cell is smaller than "
                f"a pixel: errors on every ray against the exact bilinear leaf (itself within "
                f"1e-7 of the float64 reference above); otherwise as above.\n")
    stem = target_stem('pareto')
    (output / f'{stem}.md').write_text(table(rows) + note)
    (output / f"{target_stem('lod')}.md").write_text(table(lod_rows) + lod_note)
    (output / f'{stem}.json').write_text(json.dumps(rows + lod_rows, indent=1))
    plot(rows, output / f'{stem}.png')
    print(table(rows) + note + table(lod_rows) + lod_note)
    return rows + lod_rows
