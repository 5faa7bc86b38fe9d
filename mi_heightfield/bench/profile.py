"""Where the traversal's iterations go, per kind of ray: the secondary benchmark's rays.

For the rays of :mod:`mi_heightfield.bench.secondary` (camera rays, bounce rays and
shadow rays towards a sun at 15, 30 and 60 degrees, from Embree's hits on the tessellated
field), :class:`mi_heightfield.counters.TraversalCounters` records what every iteration of
every ray did at its node, and what every SIMD packet ran:

* per ray: the descent (refinements), the steps among siblings, up because the parent
  changes, the climbs of rising rays that cleared the parent (the levels above the cells
  together), and the cell visits, hits and misses, with the share of them that went on to
  the float64 solve inside the loop (a ray that surely crosses a cell's surface is solved
  after it, or not at all if it is a shadow ray);
* per packet: its iterations (the slowest lane's), and how many of them ran the cell
  branch (four corner gathers and the float32 screen) and the float64 solve, with the
  mean number of lanes that needed each. A branch costs a packet its time whenever any
  lane takes it, so this says where the time goes; the instructions of each part (the
  step, the cell, the solve, counted in the compiled kernels) are quoted in the README.

Writes ``figures/profile.md`` (``profile_avx2.md`` for AVX2 kernels).
"""

import json
import sys

import drjit as dr

from . import FIGURES, markdown_table, measure_every_size, prose, target_stem, write_results
from .. import runtime
from ..counters import OUTCOMES, TraversalCounters
from .secondary import cpu_description, field_and_rays

SIZES = (1024, 4096)
QUICK_SIZES = (256,)
NOTE = """
CPU: {cpu}. The rays of `secondary.md` ({rays}x{rays} camera pixels); `triangles` leaf. Per
ray: iterations above the cells by what they did (refine: the descent into a child; sibling:
a step within the parent; up: the parent changes; climb: a rising ray cleared the parent),
and cell visits. Per packet of {width} lanes (4096 packets spread over the rays): its
iterations, the share of them that ran the cell branch and the float64 solve, and the mean
number of lanes that needed it there. The solves counted are those inside the loop: a ray
that surely crosses a cell's surface ends there without one (shadow rays) or is solved after
the loop (the others).
"""


def measure(name, n, rays):
    """One row per ray kind for the field ``name`` of ``n`` cells."""
    field, _, sets = field_and_rays(name, n, rays)
    rows = []
    for kind, (ray, any_hit) in sets.items():
        counters = TraversalCounters.new(field.mipmap.top + 1, runtime.llvm_target()[2],
                                         dr.width(ray.o))
        result = field.trace(ray, any_hit=any_hit, counters=counters)
        dr.eval(result.hit)
        summary = counters.summary()
        per_level = summary.pop('per_level')
        above = per_level[1:].sum(axis=0)
        rows.append({'workload': name, 'N': n, 'kind': kind,
                     'iterations': float(result.iterations.numpy().mean()),
                     **{outcome: float(above[i]) for i, outcome in enumerate(OUTCOMES)
                        if not outcome.startswith('cell')},
                     'cell hits': float(per_level[0, 0]), 'cell misses': float(per_level[0, 1]),
                     **summary})
    return rows


def table(rows, rays):
    body = [[r['workload'], r['N'], r['kind'], f"{r['iterations']:.1f}",
             f"{r['refine']:.2f} / {r['sibling']:.2f} / {r['up']:.2f} / {r['climb']:.2f}",
             f"{r['cell hits'] + r['cell misses']:.2f} ({r['cell hits']:.2f} hits)",
             f"{r['solves']:.0%}", f"{r['packet_iterations']:.1f}",
             f"{r['cell_share']:.0%} ({r['cell_lanes']:.1f} lanes)",
             f"{r['solve_share']:.0%} ({r['solve_lanes']:.1f} lanes)"] for r in rows]
    header = ['workload', 'N', 'rays', 'iterations per ray',
              'above the cells: refine / sibling / up / climb', 'cell visits per ray',
              'cells solved in float64', 'packet iterations', 'packet iterations with a cell',
              'with a float64 solve']
    width = runtime.llvm_target()[2]
    note = '\n' + prose(NOTE, cpu=cpu_description(), rays=rays, width=width)
    return markdown_table(header, body) + note


def main(sizes=SIZES, rays=1024, output=FIGURES):
    output.mkdir(exist_ok=True)
    rows = [row for rows in measure_every_size(__name__, sizes, rays) for row in rows]
    text = table(rows, rays)
    write_results(output, target_stem('profile'), text, rows)
    print(text)
    return rows


if __name__ == '__main__':
    import mi_heightfield  # noqa: F401  (variant, LLVM check, plugins)
    workload_name, size, ray_count = sys.argv[1:4]
    print(json.dumps(measure(workload_name, int(size), int(ray_count))))
