"""Benchmarks and figures: ``python -m mi_heightfield.bench NAME`` writes into ``figures/``."""

import ctypes
import gc
from pathlib import Path

import numpy as np

REPOSITORY = Path(__file__).resolve().parents[2]
FIGURES = REPOSITORY / 'figures'
SCENES = REPOSITORY / 'scenes'


def markdown_table(header, rows):
    """A GitHub-flavoured Markdown table of ``rows`` (sequences) under ``header``."""
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(str(cell) for cell in row) + ' |' for row in rows]
    return '\n'.join(lines) + '\n'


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
