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
pixel centre, geometric normals) against the same frame traced with the exact bilinear
leaf. Timings: warm-up, then the median of ``repeats`` runs, all in one process.
Writes ``figures/pareto.md`` and ``figures/pareto.png``.
"""

import time
from dataclasses import dataclass

import numpy as np
import drjit as dr
import mitsuba as mi

from . import FIGURES, WORKLOADS, markdown_table, workload
from .scaling import VIEWS, evaluated, median_time
from ..preview import camera_rays, perspective_sensor, shade
from ..reference import grid_from_world, intersect, rays_to_grid
from ..shape import tensor
from ..tessellate import tessellate

SEARCH_STEPS = ((2, 1), (4, 2), (8, 4), (16, 8))
LOD_PIXELS = (0.5, 1, 2, 4)
SUBDIVISIONS = (1, 2, 4, 8)
FOV_DEGREES = 45.0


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
    def trace():
        pi = target.ray_intersect_preliminary(view.ray)
        evaluated(pi.t, pi.prim_uv, pi.prim_index)
        return pi
    seconds = median_time(trace, repeats)
    pi = trace()
    si = (pi.compute_surface_interaction(view.ray) if isinstance(target, mi.Scene)
          else target.compute_surface_interaction(view.ray, pi))
    disagree, median, p99 = t_errors(pi.t.numpy()[view.subset], view.reference)
    rays = dr.width(view.ray.o.x)
    return {'label': method.label, 'family': method.family, 'view': view.name,
            'build_s': build_seconds, 'mrays': rays / seconds / 1e6,
            'mrays_with_build': rays / (seconds + build_seconds) / 1e6,
            'disagree': disagree, 'median': median, 'p99': p99,
            'image': shade(view.ray, si, dr.isfinite(pi.t))}


def image_rmse(image, reference):
    """RMSE of ``image`` against ``reference``, relative to the reference's mean."""
    return float(np.sqrt(np.mean((image - reference) ** 2)) / np.mean(reference))


def workloads(quick):
    """(name, heights) pairs: fBm terrain and the real DEM, at one size."""
    n = 128 if quick else 512
    return [(f'{name} {n}x{n}', workload(name, n)) for name in WORKLOADS]


def camera_view(heights, name, rays_per_side, stride):
    origin, target = VIEWS[name]
    ray = camera_rays(perspective_sensor(origin, target, rays_per_side, rays_per_side,
                                         fov=FOV_DEGREES))
    evaluated(ray.o.x)
    subset = reference_subset(ray, rays_per_side, stride)
    return View(name, ray, subset, reference_hits(heights, ray, subset))


def run(name, heights, rays_per_side, stride, repeats, views=tuple(VIEWS)):
    """Rows for every method and view on one field; each method is built once."""
    cameras = [camera_view(heights, view, rays_per_side, stride) for view in views]
    rows = []
    for method in methods(heights, rays_per_side):
        target, seconds = build(method)
        rows += [measure(method, target, seconds, camera, repeats) for camera in cameras]
        del target
        print(f"  {name}: {method.label} done", flush=True)
    for camera in cameras:
        chosen = [row for row in rows if row['view'] == camera.name]
        exact = chosen[0]['image']
        for row in chosen:
            row['rmse'] = image_rmse(row.pop('image'), exact)
            row['workload'] = name
    return sorted(rows, key=lambda row: row['view'] != views[0])


def plot(rows, path):
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    panels = sorted({(r['workload'], r['view']) for r in rows})
    figure, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4), squeeze=False)
    markers = {'MMM exact': 'o', 'MMM search': '^', 'MMM LOD': 'D', 'Embree mesh': 's'}
    for axis, (workload, view) in zip(axes[0], panels):
        for family, marker in markers.items():
            chosen = [r for r in rows if r['family'] == family
                      and (r['workload'], r['view']) == (workload, view)]
            axis.plot([r['mrays'] for r in chosen], [max(r['median'], 1e-9) for r in chosen],
                      marker, label=family)
            if family == 'Embree mesh':
                axis.plot([r['mrays_with_build'] for r in chosen],
                          [max(r['median'], 1e-9) for r in chosen], 's', mfc='none',
                          color=axis.lines[-1].get_color(), label='Embree incl. BVH build')
        axis.set_xscale('log')
        axis.set_yscale('log')
        axis.set_xlabel('primary rays (Mrays/s)')
        axis.set_title(f'{workload}, {view}', fontsize=9)
        axis.grid(alpha=0.3)
    axes[0][0].set_ylabel('median relative t error vs float64 bilinear')
    axes[0][0].legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=120)


def main(quick=False, repeats=5, output=FIGURES):
    output.mkdir(exist_ok=True)
    rays_per_side, stride = (256, 16) if quick else (1024, 32)
    rows = []
    for name, heights in workloads(quick):
        rows += run(name, heights, rays_per_side, stride, repeats)
    table = markdown_table(
        ['workload', 'view', 'method', 'Mrays/s', 'Mrays/s incl. build (one frame)',
         'build (s)', 'hit/miss disagreement', 'rel. t error median / p99', 'image RMSE'],
        [[r['workload'], r['view'], r['label'], f"{r['mrays']:.2f}",
          f"{r['mrays_with_build']:.2f}", f"{r['build_s']:.3f}", f"{r['disagree']:.2e}",
          f"{r['median']:.1e} / {r['p99']:.1e}", f"{r['rmse']:.2e}"] for r in rows])
    note = (f"\n{rays_per_side}x{rays_per_side} primary rays (fov {FOV_DEGREES:g} degrees); "
            f"errors on every {stride}th ray in both directions against the float64 brute-force "
            f"bilinear reference; image RMSE (relative to the mean) of a flat-shaded frame "
            f"against the exact bilinear leaf's; median of {repeats} after a warm-up, all in "
            f"one process.\n")
    (output / 'pareto.md').write_text(table + note)
    plot(rows, output / 'pareto.png')
    print(table + note)
    return rows
