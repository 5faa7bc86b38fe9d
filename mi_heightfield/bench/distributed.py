"""Rendering on a local Dask cluster: passes per second against the number of workers,
the fixed costs of a worker, and a 64-frame animation of the water scene.

The scene is ``scenes/water.xml`` at ``RESOLUTION``, rendered in passes of ``PASS_SPP``
spp. For each cluster (1 or 2 workers, each with a number of Dr.Jit threads), measured
on the cluster's client and on each worker, the slowest worker counting:

* start-up: :func:`~mi_heightfield.distributed.connect`: the worker processes started,
  each importing Mitsuba and the package (to set its Dr.Jit thread count);
* load: the scene file loaded by a worker (every mipmap built: with an empty kernel
  cache this includes compiling the build kernels);
* compile: a worker's first pass minus its steady pass, with an empty kernel cache (Dr.Jit
  caches compiled kernels under ``$HOME/.drjit``; each cluster gets a fresh ``HOME``, as a
  fresh machine has) and, once, with the cache the previous cluster filled;
* passes/s: ``PASSES`` passes rendered by :func:`~mi_heightfield.distributed.render` once
  every worker has loaded and compiled.

One process (``render_in_passes``, all cores) is the reference. The animation: ``FRAMES``
frames of the water surface moving as deep-water waves (:class:`WaterWaves`), one frame
per task, measured from the start (load and compilation, and the cluster's start-up,
included; kernel cache filled) in one process and on the local 2-worker cluster. Writes
``distributed.md`` and ``distributed.json`` (``distributed_avx2.*`` for AVX2 kernels, see
:func:`mi_heightfield.bench.target_stem`).
"""

import functools
import os
import subprocess
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from . import FIGURES, SCENES, markdown_table, target_stem, write_results
from .. import worker
from ..distributed import connect, render
from ..frames import render_frames
from ..heightmap import load_height_file
from ..loading import load_file
from ..progress import render_in_passes

WATER = SCENES / 'water.xml'
RESOLUTION = (320, 240)
PASS_SPP = 4
PASSES = 16
FRAMES = 64
STEADY_PASSES = 3
# (workers, Dr.Jit threads per worker, kernel cache): a worker per core, one worker using
# both cores, and that again with the kernels already cached.
CLUSTERS = [(1, 1, 'empty'), (2, 1, 'empty'), (1, 2, 'empty'), (1, 2, 'filled')]


def quiet(*progress):
    """A ``report`` that shows nothing."""


class WaterWaves:
    """Heights of the water scene's surface at frame ``f``: its waves (``waves.exr``, over
    ``extent`` metres) evolved for ``f * frame_seconds`` seconds with the deep-water
    dispersion relation omega = sqrt(g |k|). Pickled as its parameters; each process
    reads the file once."""

    def __init__(self, path=SCENES / 'waves.exr', extent=64.0, frame_seconds=1 / 24):
        self.path, self.extent, self.frame_seconds = str(path), extent, frame_seconds

    def __call__(self, frame):
        shape, spectrum, omega = _wave_spectrum(self.path, self.extent)
        phase = np.exp(-1j * omega * frame * self.frame_seconds)
        return np.fft.irfft2(spectrum * phase, s=shape).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _wave_spectrum(path, extent):
    """The heights' shape, their 2D real FFT, and each frequency's angular velocity."""
    heights = load_height_file(path)
    rows, cols = heights.shape
    ky = 2 * np.pi * np.fft.fftfreq(rows, extent / (rows - 1))
    kx = 2 * np.pi * np.fft.rfftfreq(cols, extent / (cols - 1))
    omega = np.sqrt(9.81 * np.hypot(ky[:, None], kx[None, :]))
    return heights.shape, np.fft.rfft2(heights), omega


def defines(resolution):
    return {'resx': str(resolution[0]), 'resy': str(resolution[1])}


def worker_costs(path, scene_defines, passes):
    """On a worker: seconds to load the scene, its first pass and its steady pass (the
    fastest of ``passes`` more: the least disturbed by other processes)."""
    import drjit as dr
    import mitsuba as mi
    start = time.perf_counter()
    scene = worker.scene(path, scene_defines)
    loaded = time.perf_counter()
    seconds = []
    for seed in range(1 + passes):
        begin = time.perf_counter()
        dr.eval(mi.render(scene, spp=PASS_SPP, seed=seed))
        dr.sync_thread()
        seconds.append(time.perf_counter() - begin)
    return {'load': loaded - start, 'first': seconds[0], 'steady': min(seconds[1:])}


def on_every_worker(client, function, *args):
    """``function(*args)`` run as a task on each worker of ``client`` at once; results."""
    futures = [client.submit(function, *args, workers=[address], pure=False)
               for address in client.nthreads()]
    return client.gather(futures)


@contextmanager
def home(folder):
    """``HOME`` (so Dr.Jit's kernel cache, ``HOME/.drjit``) of the worker processes started
    in the block."""
    saved = os.environ.get('HOME')
    os.environ['HOME'] = str(folder)
    try:
        yield
    finally:
        os.environ['HOME'] = saved


def measure_cluster(workers, threads, resolution, passes, steady):
    """A local cluster's fixed costs and its passes per second (one row)."""
    path, scene_defines = worker.scene_source(WATER, defines(resolution))
    start = time.perf_counter()
    with connect(workers=workers, threads=threads) as client:
        started = time.perf_counter()
        costs = on_every_worker(client, worker_costs, path, scene_defines, steady)
        result = render(client, path, passes * PASS_SPP, PASS_SPP, scene_defines, report=quiet)
    slowest = {key: max(cost[key] for cost in costs) for key in costs[0]}
    return {'workers': workers, 'threads': threads, 'startup': started - start, **slowest,
            'compile': slowest['first'] - slowest['steady'],
            'passes_per_second': passes / result.seconds}


def measure_clusters(resolution, passes, steady):
    """:func:`measure_cluster` for each of ``CLUSTERS``, each with an empty kernel cache
    or the one the cluster before filled."""
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for index, (workers, threads, cache) in enumerate(CLUSTERS):
            if cache == 'empty':
                folder = Path(scratch) / f'home{index}'
                folder.mkdir()
            with home(folder):
                rows.append({'kernel_cache': cache,
                             **measure_cluster(workers, threads, resolution, passes, steady)})
    return rows


def measure_one_process(resolution, passes):
    """Passes per second of ``render_in_passes`` in this process, after a first pass."""
    scene = load_file(WATER, **defines(resolution))
    render_in_passes(scene, PASS_SPP, PASS_SPP, report=quiet)
    _, timings = render_in_passes(scene, passes * PASS_SPP, PASS_SPP, report=quiet)
    return passes / timings.render


def measure_animation(resolution, frames, folder, workers=None):
    """Seconds for the whole animation, from nothing loaded (the cluster's start-up
    included) to the last frame written."""
    options = dict(frames=frames, spp=PASS_SPP, pass_spp=PASS_SPP, field='water',
                   defines=defines(resolution), report=quiet)
    output = str(Path(folder) / f'{workers or 0}' / 'frame_{:03d}.exr')
    start = time.perf_counter()
    if workers is None:
        render_frames(WATER, WaterWaves(), output, **options)
    else:
        with connect(workers=workers) as client:
            render_frames(WATER, WaterWaves(), output, client=client, **options)
    return time.perf_counter() - start


def cpu_model():
    lines = subprocess.run(['lscpu'], capture_output=True, text=True).stdout.splitlines()
    return next((line.split(':', 1)[1].strip() for line in lines
                 if line.startswith('Model name')), 'unknown CPU')


def table(results):
    rows = [[row['workers'], row['threads'], row['kernel_cache'], f"{row['startup']:.2f}",
             f"{row['load']:.3f}", f"{row['first']:.2f}",
             f"{row['steady']:.3f}", f"{row['compile']:.2f}", f"{row['passes_per_second']:.2f}",
             f"{row['passes_per_second'] / results['clusters'][0]['passes_per_second']:.2f}x"]
            for row in results['clusters']]
    rows.append(['one process', os.cpu_count(), 'in memory', '', '', '', '', '',
                 f"{results['one_process']:.2f}",
                 f"{results['one_process'] / results['clusters'][0]['passes_per_second']:.2f}x"])
    resx, resy = results['resolution']
    animation = results['animation']
    text = (f"Dask local cluster on {results['cpu']} ({os.cpu_count()} cores): "
            f"`scenes/water.xml` at {resx}x{resy}, passes of {PASS_SPP} spp; "
            f"passes/s over {results['passes']} passes after the fixed costs; costs in "
            f"seconds, the slowest worker's.\n\n")
    text += markdown_table(['workers', 'Dr.Jit threads each', 'kernel cache', 'start-up (s)',
                            'load (s)', 'first pass (s)', 'steady pass (s)',
                            'compile (s)', 'passes/s', 'vs 1 worker x 1 thread'], rows)
    text += (f"\nAnimation: {results['frames']} frames of moving water, {PASS_SPP} spp each, "
             f"from start to the last frame written (kernel cache filled):\n\n")
    text += markdown_table(
        ['where', 'total (s)', 'frames/s'],
        [[where, f'{seconds:.1f}', f"{results['frames'] / seconds:.2f}"]
         for where, seconds in [('one process', animation['one_process']),
                                ('local cluster, 2 workers', animation['cluster'])]])
    return text


def main(quick=False, output=FIGURES):
    output.mkdir(parents=True, exist_ok=True)
    resolution = (64, 48) if quick else RESOLUTION
    passes, frames, steady = (4, 8, 1) if quick else (PASSES, FRAMES, STEADY_PASSES)
    results = {'cpu': cpu_model(), 'resolution': resolution, 'passes': passes, 'frames': frames}
    with tempfile.TemporaryDirectory() as folder:
        results['animation'] = {'one_process': measure_animation(resolution, frames, folder)}
        results['animation']['cluster'] = measure_animation(resolution, frames, folder, 2)
    results['one_process'] = measure_one_process(resolution, passes)
    results['clusters'] = measure_clusters(resolution, passes, steady)
    text = table(results)
    write_results(output, target_stem('distributed'), text, results)
    print(text)
