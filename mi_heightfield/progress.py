"""Rendering in passes, with a progress bar and timings, for long renders.

The bar is tqdm's (``tqdm.auto``): samples per pixel done, elapsed time, the rate in spp/s
and the time remaining, on standard error in a terminal, as a widget in Jupyter (with
``ipywidgets``; tqdm's text bar otherwise). Measured on this machine: importing it costs
25-45 ms (Mitsuba's own import: 180 ms), redrawing it 26 us, once per pass. The
first pass includes compiling the kernels, so the rate and time remaining settle from the
second pass on (tqdm weighs recent passes most).
"""

import time
from contextlib import contextmanager
from dataclasses import dataclass

import drjit as dr
import mitsuba as mi
from tqdm.auto import tqdm


@dataclass
class RenderTimings:
    passes: int
    spp: int           # samples per pixel rendered (the sampler's rounding of each pass's)
    first_pass: float  # seconds, including tracing and compiling the kernel
    render: float      # seconds for all passes


class ProgressBar:
    """A ``report`` for :func:`render_in_passes`: a tqdm bar of ``total`` spp (or passes,
    frames: ``unit``), shown from its creation (so the first pass's compilation shows as
    elapsed time) until the last one. ``done``: the units done before it (a resumed
    render's), shown from the start and left out of the rate, which counted them as done in
    the moment after its creation (resumed at 50 of 100 passes of 1 s, the first pass said
    51 passes/s and no time remaining, 49 s from the end). ``**options`` go to ``tqdm``
    (e.g. ``file=``, ``disable=True``)."""

    def __init__(self, total, unit='spp', done=0, **options):
        self.bar = tqdm(total=total, unit=unit, initial=done,
                        bar_format='{l_bar}{bar}| {n_fmt}/{total_fmt} '
                        f'{unit} [{{elapsed}}<{{remaining}}, {{rate_fmt}}]', **options)

    def __call__(self, done, total, elapsed):
        self.bar.update(done - self.bar.n)
        if done == total:
            self.close()

    def close(self):
        """End the bar (again: no effect)."""
        self.bar.close()


@contextmanager
def reporting(report, total, unit, done=0):
    """``report``, or if it is None a :class:`ProgressBar` of ``total`` ``unit``, ``done``
    of them before it, that the block's end closes however it ends, so that an
    interrupted render's message follows the bar instead of being overwritten by it."""
    if report is not None:
        yield report
        return
    bar = ProgressBar(total, unit=unit, done=done)
    try:
        yield bar
    finally:
        bar.close()


def pass_plan(spp, pass_spp):
    """The passes of a render of ``spp`` samples per pixel: ``(seed, spp)`` pairs, seeds
    0, 1, ... and ``pass_spp`` samples each (the last pass takes the rest). These are the
    counts asked of ``mi.render``; the sampler may render more (:func:`rendered_spp`)."""
    if spp < 1 or pass_spp < 1:
        raise ValueError(f"spp and pass_spp must be >= 1, got {spp} and {pass_spp}")
    return [(seed, min(pass_spp, spp - start))
            for seed, start in enumerate(range(0, spp, pass_spp))]


def rendered_spp(scene, spp):
    """The samples per pixel ``mi.render(scene, spp=spp)`` really renders: ``spp`` as the
    sampler of the scene's first sensor (the one rendered) rounds it, asked of a clone so
    that the scene keeps its own count. Samplers that take only some counts round up, with
    a warning: ``stratified`` to a square, ``multijitter`` to a product of two near
    factors, ``orthogonal`` to the square of a prime (16 to 25), ``ldsampler`` to a power
    of 4 (8 to 16); ``independent`` keeps every count. This is a pass's weight in a sum of passes:
    weighted by the counts asked (16 and 4 where 25 and 4 were rendered), a rounding
    sampler's passes had made an unbiased image noisier than its samples allow, and a
    wrong count of them. The clone's warning is silenced: the render warns of the same
    rounding."""
    sampler = scene.sensors()[0].sampler().clone()
    logger = mi.logger()
    level = logger.log_level()
    logger.set_log_level(mi.LogLevel.Error)
    try:
        sampler.set_sample_count(spp)
    finally:
        logger.set_log_level(level)
    return sampler.sample_count()


def rendered_counts(scene, asked, integrator=None):
    """The samples per pixel :func:`rendered_spp` of passes of ``asked`` spp each, once
    each is known to render: a pass whose count (as the sampler rounds it) exceeds the
    ``samples_per_pass`` of ``integrator`` (by default the scene's) and is no multiple of
    it is refused, naming the options to change. The render loop refuses such a pass only
    when it reaches it: the last pass of 12 spp of ``--spp 28 --pass-spp 16`` under
    ``samples_per_pass`` 8 had failed after the first had been rendered (on a cluster,
    after all the others)."""
    counts = [rendered_spp(scene, count) for count in asked]
    per_pass = getattr(integrator or scene.integrator(), 'samples_per_pass', None)
    for count, rendered in zip(asked, counts):
        if per_pass is not None and rendered > per_pass and rendered % per_pass:
            rounded = f" ({count} asked, rounded by the scene's sampler)" \
                if rendered != count else ''
            raise ValueError(f"a pass of {rendered} spp{rounded} is no multiple of the "
                             f"integrator's samples_per_pass ({per_pass}), the spp of each "
                             f"of its wavefronts: make --spp and --pass-spp multiples of "
                             f"{per_pass}, or leave samples_per_pass out")
    return counts


class PassSum:
    """The spp-weighted sum of passes, added in seed order.

    Every way of rendering in passes (one process, a cluster, a resumed render) adds its
    passes through this one expression, so that equal passes in equal order give the same
    bits."""

    def __init__(self, total=None, spp=0):
        self.total, self.spp = total, spp

    def add(self, image, spp):
        """Add a pass of ``spp`` samples per pixel (its mean ``image``, a tensor): the count
        its sampler rendered (:func:`rendered_spp`), not the one asked of it."""
        weighted = image * spp
        self.total = weighted if self.total is None else self.total + weighted
        dr.eval(self.total)
        dr.sync_thread()
        self.spp += spp

    def mean(self):
        return self.total / self.spp


def render_in_passes(scene, spp, pass_spp=16, report=None, integrator=None):
    """Render ``spp`` samples per pixel as passes of ``pass_spp``; their spp-weighted mean.

    Each pass has its own seed (:func:`pass_plan`), so the result has the noise of one
    render of as many samples; the kernel compiled for the first pass is reused by the
    others. A pass is weighted by the samples its sampler renders (:func:`rendered_spp`),
    which :attr:`RenderTimings.spp` adds up: more than ``spp`` where the sampler rounds a
    pass's count up; passes that the integrator cannot render are refused before the
    first (:func:`rendered_counts`). ``report(done, total, elapsed seconds)``, in samples
    per pixel rendered, is called after every pass; by default a :class:`ProgressBar`.
    ``integrator`` replaces the scene's (as in ``mi.render``).
    """
    plan = pass_plan(spp, pass_spp)
    counts = rendered_counts(scene, [count for _, count in plan], integrator)
    total = sum(counts)
    passes = PassSum()
    start = time.perf_counter()
    first = None
    with reporting(report, total, 'spp') as report:
        for (seed, asked), count in zip(plan, counts):
            passes.add(mi.render(scene, spp=asked, seed=seed, integrator=integrator), count)
            first = first if first is not None else time.perf_counter() - start
            report(passes.spp, total, time.perf_counter() - start)
    return passes.mean(), RenderTimings(passes=len(plan), spp=passes.spp, first_pass=first,
                                        render=time.perf_counter() - start)
