"""Rendering in passes, with a progress bar and timings, for long renders.

The bar is tqdm's (``tqdm.auto``): samples per pixel done, elapsed time, the rate in spp/s
and the time remaining, on standard error in a terminal, as a widget in Jupyter (with
``ipywidgets``; tqdm's text bar otherwise). Measured on this machine: importing it costs
25-45 ms (Mitsuba's own import: 180 ms), redrawing it 26 us, once per pass. The
first pass includes compiling the kernels, so the rate and time remaining settle from the
second pass on (tqdm weighs recent passes most).
"""

import time
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
from tqdm.auto import tqdm


@dataclass
class RenderTimings:
    passes: int
    first_pass: float  # seconds, including tracing and compiling the kernel
    render: float      # seconds for all passes


class ProgressBar:
    """A ``report`` for :func:`render_in_passes`: a tqdm bar of ``total`` spp, shown from
    its creation (so the first pass's compilation shows as elapsed time) until the last
    sample. ``**options`` go to ``tqdm`` (e.g. ``file=``, ``disable=True``)."""

    def __init__(self, total, **options):
        self.bar = tqdm(total=total, unit='spp', bar_format='{l_bar}{bar}| {n_fmt}/{total_fmt} '
                        'spp [{elapsed}<{remaining}, {rate_fmt}]', **options)

    def __call__(self, done, total, elapsed):
        self.bar.update(done - self.bar.n)
        if done == total:
            self.bar.close()


def render_in_passes(scene, spp, pass_spp=16, report=None):
    """Render ``spp`` samples per pixel as passes of ``pass_spp``; their spp-weighted mean.

    Each pass has its own seed, so the result has the noise of one ``spp`` render; the
    kernel compiled for the first pass is reused by the others. ``report(done, spp,
    elapsed seconds)`` is called after every pass; by default a :class:`ProgressBar`.
    """
    if spp < 1 or pass_spp < 1:
        raise ValueError(f"spp and pass_spp must be >= 1, got {spp} and {pass_spp}")
    report = ProgressBar(spp) if report is None else report
    total, done, seed = None, 0, 0
    start = time.perf_counter()
    first = None
    while done < spp:
        count = min(pass_spp, spp - done)
        image = mi.render(scene, spp=count, seed=seed) * count
        total = image if total is None else total + image
        dr.eval(total)
        dr.sync_thread()
        done, seed = done + count, seed + 1
        first = first if first is not None else time.perf_counter() - start
        report(done, spp, time.perf_counter() - start)
    return total / spp, RenderTimings(passes=seed, first_pass=first,
                                      render=time.perf_counter() - start)
