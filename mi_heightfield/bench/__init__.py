"""Benchmarks and figures: ``python -m mi_heightfield.bench NAME`` writes into ``figures/``."""

import ctypes
import gc
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPOSITORY = Path(__file__).resolve().parents[2]
FIGURES = REPOSITORY / 'figures'
SCENES = REPOSITORY / 'scenes'


def check_repository():
    """Raise ``SystemExit`` unless the package runs from a clone of the repository, whose
    ``scenes/`` the benchmarks read and whose ``figures/`` they write: run from an installed
    package (a wheel ships neither folder), ``scenes`` had written an empty table into
    ``site-packages/figures/`` and the others their figures there."""
    if not SCENES.is_dir():
        raise SystemExit(
            f"python -m mi_heightfield.bench: the benchmarks read the repository's scenes/ "
            f"and write its figures/, but this mi_heightfield is installed in "
            f"{Path(__file__).resolve().parents[1]}, with no {SCENES.name}/ beside it; run "
            f"them from a clone of the repository (python3 -m pip install -e '.[test]' there)")


def markdown_table(header, rows):
    """A GitHub-flavoured Markdown table of ``rows`` (sequences) under ``header``."""
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(str(cell) for cell in row) + ' |' for row in rows]
    return '\n'.join(lines) + '\n'


def target_stem(stem):
    """A figure's file stem for the kernels' instruction set and the CPU family they run on:
    ``stem`` for AVX-512 kernels on Intel, ``stem_avx2`` for AVX2 kernels (8 lanes, 16
    registers; on an AVX2 CPU or compiled for AVX2 on an AVX-512 one,
    ``MI_HEIGHTFIELD_TARGET=avx2``), and ``stem_znverK`` (the LLVM target's name) for
    AVX-512 kernels on AMD Zen, whose Embree and memory system differ from Intel's."""
    from .. import runtime
    cpu, features, _ = runtime.llvm_target()
    if '+avx512f' not in features.split(','):
        return f'{stem}_avx2'
    return f'{stem}_{cpu}' if cpu.startswith('znver') else stem


def prose(template, **values):
    """Markdown prose from a triple-quoted ``template``: ``values`` filled in, each
    paragraph's lines joined into one (paragraphs are separated by blank lines)."""
    paragraphs = template.format(**values).strip().split('\n\n')
    return '\n'.join(' '.join(paragraph.split()) for paragraph in paragraphs) + '\n'


def times_in_turns(runs, repeats):
    """Wall times of ``repeats + 1`` rounds that call each of ``runs`` once, in turn: per
    run, ``(first, median of the others)`` in seconds. The first round compiles the kernels
    (or loads them from Dr.Jit's cache); taking turns makes a change in the machine's speed
    during the rounds affect every run alike, so their ratios hold."""
    times = [[] for _ in runs]
    for _ in range(repeats + 1):
        for run, taken in zip(runs, times):
            start = time.perf_counter()
            run()
            taken.append(time.perf_counter() - start)
    return [(taken[0], float(np.median(taken[1:]))) for taken in times]


def embree_method(repeats):
    """How the ray benchmarks time the height field against Embree, for their notes."""
    return (f"Embree traces the same triangles as a mesh, camera rays told they are coherent "
            f"(as Mitsuba's integrators trace them); median of {repeats} timed calls after a "
            f"first one, the field and the mesh taking turns call by call; each N in its own "
            f"process, the field and the mesh in the same one")


WORKLOADS = ('fbm', 'dem')
RELIEF = 0.3  # highest height over the [-1, 1]^2 footprint, in object units


def workload(name, n):
    """An ``(n + 1) x (n + 1)`` benchmark field with heights in ``[0, RELIEF]``.

    ``'fbm'``: synthetic fBm terrain; ``'dem'``: matplotlib's real DEM resampled to the
    grid (one tile, with fractal detail below the DEM's resolution) by
    :func:`mi_heightfield.terrain.jacksboro_terrain`, so every N shows the same ground.
    Both are normalised to the same relief so that the same cameras see comparable views
    of either.
    """
    from ..terrain import fbm, jacksboro_terrain
    if name == 'fbm':
        return fbm(n + 1, seed=n, amplitude=RELIEF)
    heights = jacksboro_terrain(n + 1, max_upsampling=np.inf)
    lo, hi = float(heights.min()), float(heights.max())
    heights -= lo
    heights *= RELIEF / (hi - lo)
    return heights


def memory_kib(field):
    """``VmRSS`` or ``VmHWM`` (peak) of this process in KiB, from ``/proc/self/status``."""
    with open('/proc/self/status') as status:
        return next(int(line.split()[1]) for line in status if line.startswith(field + ':'))


def reset_peak_memory():
    """Restart the peak-RSS high-water mark at the current RSS (Linux ``clear_refs``)."""
    with open('/proc/self/clear_refs', 'w') as refs:
        refs.write('5')


def settle_memory():
    """Return freed memory to the system: Python's garbage, Dr.Jit's cached allocations,
    then glibc's free heap, so that the resident set size shows what is really held."""
    import drjit as dr
    gc.collect()
    dr.sync_thread()
    dr.flush_malloc_cache()
    ctypes.CDLL(None).malloc_trim(0)


class MemoryGrowth:
    """Growth of this process's resident memory from now on, in bytes (Linux).

    Settles the memory (:func:`settle_memory`) and resets the kernel's high-water mark
    (``/proc/self/clear_refs``), so that each measurement sees its own peak rather than the
    process's, and reusing freed memory is counted too.
    """

    def __init__(self):
        settle_memory()
        reset_peak_memory()
        self.start = memory_kib('VmRSS')

    def peak(self):
        return 1024 * (memory_kib('VmHWM') - self.start)

    def process_peak(self):
        """The whole process's peak resident memory since the reset, in bytes."""
        return 1024 * memory_kib('VmHWM')

    def held(self):
        """What is still resident now, freed memory returned first."""
        settle_memory()
        return 1024 * (memory_kib('VmRSS') - self.start)


def measure_in_subprocess(module, *args):
    """Run ``python -m module *args`` in a fresh process (its own peak memory, caches and
    kernels) and return the JSON value it prints last."""
    printed = subprocess.run([sys.executable, '-m', module, *map(str, args)], check=True,
                             capture_output=True, text=True).stdout
    return json.loads(printed.strip().splitlines()[-1])


def measure_every_size(module, sizes, *args):
    """:func:`measure_in_subprocess` of ``module`` for every workload and N of ``sizes``, in
    that order (each result as it prints), with a line of progress after each."""
    results = []
    for name in WORKLOADS:
        for n in sizes:
            results.append(measure_in_subprocess(module, name, n, *args))
            print(f"{name} N={n} done", flush=True)
    return results


def write_results(output, stem, text, rows):
    """Write a benchmark's table (``stem.md``) and its raw rows (``stem.json``)."""
    (output / f'{stem}.md').write_text(text)
    (output / f'{stem}.json').write_text(json.dumps(rows, indent=1))


def pyplot():
    """matplotlib's ``pyplot`` drawing into files (the Agg backend)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def size_axes(*axes):
    """Format plots over the field size: log2 axis of N, legend and grid."""
    for axis in axes:
        axis.set_xscale('log', base=2)
        axis.set_xlabel('N (cells per side)')
        axis.legend(fontsize=6, ncol=2)
        axis.grid(alpha=0.3)
