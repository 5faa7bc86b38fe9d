"""Shared fixtures: camera rays, fields as shapes, and their Embree meshes."""

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager

import numpy as np
import pytest

import mi_heightfield  # noqa: F401  (selects the variant, registers the plugin)
import drjit as dr
import mitsuba as mi
from mi_heightfield import preview, tensor
from mi_heightfield.exr_threads import EXR_THREADS
from mi_heightfield.tessellate import tessellate

# In a process allowed one core Dr.Jit's pool has one thread, and the tests' own EXR files
# (mi.Bitmap(...).write, mi.Bitmap(path)) hung for good (mi_heightfield/exr_threads.py).
if dr.thread_count() < EXR_THREADS:
    dr.set_thread_count(EXR_THREADS)


TERRAIN_SCENE = """<scene version="3.0.0">
    <default name="spp" value="4"/>
    <default name="resx" value="48"/>
    <integrator type="{integrator}"><integer name="max_depth" value="3"/></integrator>
    <sensor type="perspective">
        <transform name="to_world"><lookat origin="1.6,-1.9,1.2" target="0,0,0" up="0,0,1"/></transform>
        <film type="hdrfilm"><integer name="width" value="$resx"/><integer name="height" value="36"/>
            <rfilter type="{rfilter}"/></film>
        <sampler type="{sampler}"><integer name="sample_count" value="$spp"/></sampler>
    </sensor>
    <emitter type="directional"><vector name="direction" value="-0.5,0.6,-0.6"/></emitter>
    <shape type="heightfield" id="terrain">
        <string name="filename" value="{heights}"/>
        <float name="scale" value="0.5"/>
        <bsdf type="diffuse"/>
    </shape>
</scene>"""


def terrain_scene_xml(integrator='hf_path', rfilter='gaussian', heights='terrain.exr',
                      sampler='independent'):
    """A small scene file's XML: a sunlit height field (the file ``heights``, relative to
    the scene's folder) seen by a 48 x 36 film (``-D resx=...``) with filter ``rfilter``
    and a ``sampler`` of 4 spp (``-D spp=...``)."""
    return TERRAIN_SCENE.format(integrator=integrator, rfilter=rfilter, heights=heights,
                                sampler=sampler)


def camera_rays(origin, target, width, height=None, fov=45.0):
    """Primary rays through pixel centres of a perspective camera (z up)."""
    return preview.camera_rays(preview.perspective_sensor(origin, target, width, height, fov))


def launched_kernels(compute):
    """The hashes of the Dr.Jit kernels launched while ``compute()`` runs, sorted (a
    kernel compiled in an earlier process is a cache hit: the hash tells it apart)."""
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history_clear()
        compute()
        return sorted(kernel['hash'] for kernel in dr.kernel_history()
                      if kernel['type'] == dr.KernelType.JIT)
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)


def heightfield(heights, **params):
    """A ``heightfield`` shape of the array ``heights`` (NumPy) with plugin ``params``."""
    return mi.load_dict({'type': 'heightfield', 'data': tensor(heights), **params})


def mesh_scene(heights, scale=1.0, to_world=None, subdivision=1):
    """A Mitsuba scene holding only the tessellated field (Embree's reference)."""
    mesh = tessellate(heights, scale, to_world, subdivision)
    return mi.load_dict({'type': 'scene', 'mesh': mesh})


def ray_arrays(ray):
    """(origins, directions, maxt) of a Mitsuba ray as float64 NumPy arrays."""
    return (np.array(ray.o, dtype=np.float64).T, np.array(ray.d, dtype=np.float64).T,
            np.array(ray.maxt, dtype=np.float64))


def weighted_sum(image):
    """A loss that weighs every pixel and channel of ``image`` differently."""
    weights = np.linspace(0.5, 1.5, image.shape[0] * image.shape[1] * image.shape[2])
    return dr.sum(image * mi.TensorXf(weights.reshape(image.shape).astype(np.float32)),
                  axis=None)


def image_gradient(scene, key, spp=16, seed=1):
    """The gradient of the weighted sum of ``scene``'s image with respect to its parameter
    ``key``, as a NumPy array."""
    params = mi.traverse(scene)
    dr.enable_grad(params[key])
    params.update()
    dr.backward(weighted_sum(mi.render(scene, params, spp=spp, seed=seed)))
    return np.array(dr.grad(params[key]))


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def random_rays(rng, heights, scale, to_world, count):
    """World-space rays from around the field towards random points of its bounding box.

    Origins lie up to one field-width beside the field and up to 1.5 height ranges
    above it (some below), so the set mixes steep, oblique and grazing rays, rays that
    start inside the bounding box, and misses.
    """
    lo, hi = scale * float(heights.min()), scale * float(heights.max())
    span = max(abs(hi - lo), 0.05)  # flat fields: no rays below float32 resolution
    target = np.stack([rng.uniform(-1.05, 1.05, count), rng.uniform(-1.05, 1.05, count),
                       rng.uniform(min(lo, hi), max(lo, hi), count)], -1)
    origin = np.stack([rng.uniform(-2, 2, count), rng.uniform(-2, 2, count),
                       target[:, 2] + rng.uniform(-0.5, 1.5, count) * span], -1)
    matrix = np.array(to_world.matrix, dtype=np.float64)
    origin, target = (points @ matrix[:3, :3].T + matrix[:3, 3] for points in (origin, target))
    direction = target - origin
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    return mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                    d=mi.Vector3f(direction.T.astype(np.float32)))


def pytest_addoption(parser):
    parser.addoption('--long', action='store_true', default=False,
                     help='run the fuzzing, property and ray-count tests at 10x their size')


def pytest_configure(config):
    # Read by test modules at import (collection comes after configuration).
    os.environ['MI_HEIGHTFIELD_TEST_SCALE'] = '10' if config.getoption('--long') else '1'


def long_run_scale():
    """1 by default, 10 with ``--long``: multiplies ray counts and fuzzing budgets."""
    return int(os.environ.get('MI_HEIGHTFIELD_TEST_SCALE', '1'))


@pytest.fixture
def scale_factor():
    return long_run_scale()


class _Warnings(mi.Appender):
    """Collects the warnings Mitsuba's logger writes."""

    def __init__(self):
        super().__init__()
        self.texts = []

    def append(self, level, text):
        if level == mi.LogLevel.Warn:
            self.texts.append(text)

    def log_progress(self, *args):
        pass


@contextmanager
def logged_warnings():
    """The texts of the warnings Mitsuba logs inside the block (a list, filled as they
    come)."""
    warnings = _Warnings()
    mi.logger().add_appender(warnings)
    try:
        yield warnings.texts
    finally:
        mi.logger().remove_appender(warnings)


def interrupted_command(arguments, ready, folder, timeout=120):
    """Run ``mi-heightfield arguments`` in a process group of its own, send the group
    SIGINT, as a terminal's Ctrl-C does, once ``ready(its stderr so far, its process id)``
    holds, and
    return its exit code and what it printed to stderr. SIGINT is restored to its default
    in the child: a test run started in the background (as by a CI script) has it ignored,
    and its children would inherit that."""
    stderr = folder / 'stderr.txt'
    with open(stderr, 'w') as errors:
        process = subprocess.Popen(
            [sys.executable, '-m', 'mi_heightfield.cli', *arguments], stdout=subprocess.DEVNULL,
            stderr=errors, start_new_session=True,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + timeout
        while (not ready(stderr.read_text(), process.pid) and process.poll() is None
               and time.monotonic() < deadline):
            time.sleep(0.05)
        assert process.poll() is None, f"ended before the interrupt: {stderr.read_text()}"
        os.killpg(process.pid, signal.SIGINT)
        code = process.wait(timeout=timeout)
    finally:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGKILL)
    return code, stderr.read_text()
