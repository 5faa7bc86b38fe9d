"""Benchmarks and figures: ``python -m mi_heightfield.bench NAME`` writes into ``figures/``."""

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

    ``'fbm'``: synthetic fBm terrain; ``'dem'``: matplotlib's real DEM resampled (and
    mirrored into tiles beyond 4x upsampling, with fractal detail) by
    :func:`mi_heightfield.terrain.jacksboro_terrain`. Both are normalised to the same
    relief so that the same cameras see comparable views of either.
    """
    from ..terrain import fbm, jacksboro_terrain
    if name == 'fbm':
        return fbm(n + 1, seed=n, amplitude=RELIEF)
    heights = jacksboro_terrain(n + 1)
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
