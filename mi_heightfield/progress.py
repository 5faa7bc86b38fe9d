"""Rendering in passes, with a progress bar and timings, for long renders."""

import sys
import time
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi


@dataclass
class RenderTimings:
    passes: int
    first_pass: float  # seconds, including tracing and compiling the kernel
    render: float      # seconds for all passes


def progress_bar(done, total, elapsed, stream=None, width=30):
    """Redraw a one-line progress bar (on standard error unless ``stream`` is given)."""
    stream = sys.stderr if stream is None else stream
    filled = int(width * done / total)
    stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} spp  "
                 f"{elapsed:6.1f} s")
    if done == total:
        stream.write('\n')
    stream.flush()


def render_in_passes(scene, spp, pass_spp=16, report=progress_bar):
    """Render ``spp`` samples per pixel as passes of ``pass_spp``; their spp-weighted mean.

    Each pass has its own seed, so the result has the noise of one ``spp`` render; the
    kernel compiled for the first pass is reused by the others.
    """
    if spp < 1 or pass_spp < 1:
        raise ValueError(f"spp and pass_spp must be >= 1, got {spp} and {pass_spp}")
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
