"""A thread pool that Mitsuba's OpenEXR reads and writes can finish in.

Mitsuba 3.9.1 reads and writes OpenEXR files (``mi.Bitmap``: a ``bitmap`` texture's or an
``envmap``'s file, an ``.exr`` output) with tasks on Dr.Jit's thread pool and waits for
them. With one thread in the pool, or none (``dr.set_thread_count(1)``, as each worker of a
local cluster with as many workers as cores has, and Dr.Jit's default in a process allowed
one core; ``dr.set_thread_count(0)`` leaves the pool as 1 does), the tasks never run and the
process hangs for good: measured with Dr.Jit 1.5.0, an 8 x 8 RGB EXR written or the 344 x 403
radiance map of ``scenes/lava.xml`` read never returns, while two threads read it at once.
Nothing else was seen to hang with one thread: PNG, JPEG, HDR and PFM files read and
written, ``convert`` and ``resample``, ``ply``, ``obj`` and ``serialized`` meshes, a
``gridvolume``'s ``.vol`` file, ``sunsky``, every plugin built with its defaults, the parser's
parallel instantiation of many shapes and textures, Embree's builds and renders, in RGB,
spectral and monochrome variants.
The package's own height-map reader reads ``.exr`` files with the OpenEXR module, which does
not use the pool; its reader of ``.png`` and ``.pfm`` files, ``mi.Bitmap``, reads an OpenEXR
file under one of those names by its content: such a frame's heights hung ``frames`` on a
local cluster, and are read with enough threads too.
"""

from contextlib import contextmanager

import drjit as dr

#: The fewest threads with which Mitsuba's OpenEXR reads and writes return.
EXR_THREADS = 2


@contextmanager
def exr_safe_threads():
    """Within the block, Dr.Jit's pool has at least :data:`EXR_THREADS` threads; its size
    is restored after (a worker that renders with one thread loads its scene with two).
    Blocks run in one thread of a process at a time, as the package's loads do: one
    thread's restore would shrink the pool under another's block. (A lock would not do:
    a scene's load reads its height maps in the pool's threads, in blocks of their own.)"""
    count = dr.thread_count()
    if count >= EXR_THREADS:
        yield
        return
    dr.set_thread_count(EXR_THREADS)
    try:
        yield
    finally:
        dr.set_thread_count(count)
