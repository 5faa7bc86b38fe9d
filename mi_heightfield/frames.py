"""Frame sequences of dynamic fields: one frame per task, in one process or on a cluster.

Frame ``i`` gives one height field of the scene the heights of frame ``i`` (a height map
file, or an array from a Python callable) through ``mi.traverse`` and renders the scene
(:func:`mi_heightfield.worker.render_frame`): each process loads the scene once, rebuilds
the mipmap in place for every frame and reuses its compiled kernels. Every frame is
rendered with the same seeds, so a static part of the scene has the same noise in every
frame and a frame does not depend on where it was rendered. Frames are written as they
finish, atomically, so a frame file that exists is complete and ``resume`` skips it.
Without a Dask client nothing imports ``distributed``.
"""

import glob
import os
import re
import time
from contextlib import closing
from pathlib import Path

from . import worker
from .checkpoint import scene_digest
from .heightmap import check_height_file
from .images import write_image
from .progress import reporting


def height_files(pattern):
    """The height map files matching the glob ``pattern`` in natural order (frame ``i`` =
    file ``i``), or ``FileNotFoundError`` naming the pattern. Natural: the digits in a
    name compare as numbers, so that ``f_2`` comes before ``f_10`` as frame numbers
    without leading zeros ask (plain sorting had put frame 10 second); zero-padded names
    keep their order."""
    files = sorted(glob.glob(str(pattern)), key=_natural_key)
    if not files:
        raise FileNotFoundError(f"--heights {pattern}: no file matches")
    return files


def _natural_key(name):
    """``name`` split into text and numbers, the numbers as integers (for
    :func:`height_files`): ``'f_10.exr'`` -> ``('f_', 10, '.exr')``, with the name itself
    last, so that names equal as numbers (``f_2``, ``f_02``) keep a fixed order."""
    parts = re.split(r'(\d+)', name)
    return (tuple((0, int(part)) if part.isdigit() else (1, part) for part in parts), name)


def frame_path(output, frame):
    """The file of ``frame``: ``output`` is a pattern with one ``str.format`` field for
    the frame number, e.g. ``out/frame_{:04d}.exr``."""
    try:
        path = output.format(frame)
    except (IndexError, KeyError, ValueError) as error:
        raise ValueError(f"-o {output}: not a frame pattern ({error}); use one field for "
                         f"the frame number, e.g. frame_{{:04d}}.exr") from None
    if path == output.format(frame + 1):
        raise ValueError(f"-o {output}: every frame would be written to {path}; add a field "
                         f"for the frame number, e.g. frame_{{:04d}}.exr")
    return Path(path)


def render_frames(scene, heights, output, frames=None, spp=16, pass_spp=16, field=None,
                  defines=(), client=None, resume=False, report=None):
    """Render a frame sequence of the scene file ``scene`` into the files of ``output``
    (:func:`frame_path`) and return their paths, in frame order.

    ``heights``: a list of height map files (frame ``i`` is file ``i``), a glob pattern of
    them (a ``str`` or path, as ``--heights``: :func:`height_files`), or a callable from
    the frame number to an array with ``frames`` frames (with files, ``frames`` may be
    omitted or their number; called where the frame is
    rendered: on a cluster it must be picklable, e.g. a module-level function or a lambda
    of picklable values). ``field``: the id of the height field to animate (may be omitted
    if the scene has one). ``spp``, ``pass_spp``, ``defines``: as for ``render``.
    ``client``: a Dask client to render on (see :mod:`mi_heightfield.distributed`), else
    this process. ``resume``: skip frames whose file exists. ``report(frames done,
    frames, elapsed seconds)`` after every frame; by default a
    :class:`~mi_heightfield.progress.ProgressBar` of frames.
    """
    path, defines = worker.scene_source(scene, defines)
    if isinstance(heights, (str, os.PathLike)):  # iterated, its characters had been files
        heights = height_files(heights)
    if callable(heights):
        if frames is None or frames < 1:
            raise ValueError(f"frames must be >= 1 with a callable of heights, got {frames}")
        sources = [heights] * frames
    else:
        # Every file checked before the first frame: one that is no height map (a text
        # file the pattern matched) had stopped the sequence once the frames before it
        # were rendered.
        sources = [str(check_height_file(file).resolve()) for file in heights]
        if frames is not None and frames != len(sources):  # had been ignored
            raise ValueError(f"frames={frames} with {len(sources)} height map files: the "
                             f"files are the frames; give those to render (e.g. "
                             f"files[:{frames}])")
    paths = [frame_path(output, frame) for frame in range(len(sources))]
    todo = [frame for frame, file in enumerate(paths) if not (resume and file.exists())]
    done, start = len(paths) - len(todo), time.perf_counter()
    digest, software = scene_digest(path, defines), worker.software()
    tasks = [(frame, (path, defines, digest, field, frame, sources[frame], spp, pass_spp,
                       software))
             for frame in todo]
    if client is None:
        finished = ((frame, worker.render_frame(*args)) for frame, args in tasks)
    else:
        from .distributed import map_unordered
        finished = map_unordered(client, worker.render_frame, tasks)
    # Closed however the loop ends (Ctrl-C while a frame is written, a report that raises),
    # so that the frames still queued on a cluster are cancelled before this returns.
    with reporting(report, len(paths), 'frame', done=done) as report, closing(finished):
        report(done, len(paths), 0.0)
        for frame, (image, channels) in finished:
            write_image(paths[frame], image, channels, preview=False)
            done += 1
            report(done, len(paths), time.perf_counter() - start)
    return paths
