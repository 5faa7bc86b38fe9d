"""What each process of a render does with its share of the work: passes and frames.

The functions here run on Dask workers (:mod:`mi_heightfield.distributed`) and, for frame
sequences, in the one process that renders them without a cluster. A scene is loaded from
its file by the process that renders it, once: the client ships a file name and ``-D``
values, never the scene. Loaded scenes are kept in this module, one per (file, values,
purpose), for the life of the process, so the kernels compiled by a process's first pass
or frame are reused by every later one; a scene file modified since, or one it includes, is
loaded again (the files it refers to, height maps and textures, are not watched: restart
the workers after changing them). A frame sequence changes a field's heights, so each
animated field keeps a scene of its own, apart from the one that renders passes of the
unchanged file.

A task carries the digest of the scene's description as the client read it when the
render started (:func:`~mi_heightfield.checkpoint.scene_digest`): a worker that finds the
file edited since refuses the task (:class:`SceneChanged`) rather than render the new
scene into the old one's image. It also carries the client's Mitsuba and Dr.Jit versions
(:func:`software`): a worker with others refuses the task (:class:`SoftwareDiffers`), since
its passes would not have the bits of the others' (kernels compiled by another Dr.Jit,
another Mitsuba's plugins) and would average into the image unseen. A process renders one
task at a time (:data:`RENDERING`): its scenes are shared, and a worker with several
threads (``dask worker`` starts one per core) had rendered two passes into one scene at
once, or one frame with another's heights (images off by up to 7% on a third of the
pixels, different in every run); Dr.Jit's own threads use the cores.
"""

import hashlib
import os
import threading
from pathlib import Path

import numpy as np
import drjit as dr
import mitsuba as mi

from .checkpoint import files_digest
from .exr_threads import exr_safe_threads
from .loading import (explicit_variables, load_file, readable_scene_file, scene_files,
                      switches_unlogged)
from .progress import render_in_passes, rendered_counts
from .scene import height_fields
from .shape import tensor

_SCENES = {}   # (path, defines, purpose) -> (files, modification times, digest, scene)
LOADS = []     # the keys this process loaded, in order (a key twice: a scene loaded twice)
RENDERING = threading.Lock()  # held by the task that renders in this process


class SceneChanged(RuntimeError):
    """The scene file, or one it includes, was edited after its render started."""


class SoftwareDiffers(RuntimeError):
    """The worker's Mitsuba or Dr.Jit is another version than the client's."""


def software():
    """The versions that decide a render's bits besides the scene: ``{package: version}``
    of Mitsuba and Dr.Jit in this process."""
    return {'mitsuba': mi.__version__, 'drjit': dr.__version__}


def listed(versions):
    """``versions`` (:func:`software`) as text: ``drjit 1.5.0, mitsuba 3.9.1``."""
    return ', '.join(f"{name} {version}" for name, version in sorted(versions.items()))


def check_software(expected):
    """Refuse to render for a client whose :func:`software` was ``expected`` (None: no
    check) if this process's differs."""
    mine = software()
    if expected is not None and expected != mine:
        pins = ' '.join(f"{name}=={version}" for name, version in sorted(expected.items()))
        raise SoftwareDiffers(f"this worker has {listed(mine)}, the client {listed(expected)}: "
                              f"its images would differ from the others'; install the "
                              f"client's versions on every worker ('pip install {pins}') "
                              f"and restart it")


def scene_source(path, defines=()):
    """How a task names a scene: its file's absolute path (checked by
    :func:`~mi_heightfield.loading.readable_scene_file`: missing or not XML, it is refused
    here rather than on every worker) and its ``<default>`` values (a dict or pairs) as
    sorted pairs, without those equal to the file's own ``<default>``
    (:func:`~mi_heightfield.loading.explicit_variables`)."""
    path = readable_scene_file(path, defines).resolve()
    defines = explicit_variables(path, dict(defines))
    return str(path), tuple(sorted(_located(path, defines).items()))


def _located(path, defines):
    """``defines`` with each value that names a file only from this process's working
    directory made absolute.

    Mitsuba resolves a relative file name from the scene's folder, the folders of the
    files it includes, then the working directory its process started in. A worker started
    in another folder (``dask worker`` on another machine, in its user's home) had taken
    ``-D heights=maps/a.exr`` from its own: a file not found, or another one of that name.
    Values found from the scene's folders, and those that name no file here, are left as
    they are, resolved alike on every machine that has the scene at the same path."""
    folders = [file.parent for file in scene_files(path, defines)]
    resolver = mi.file_resolver()

    def located(value):
        relative = Path(value)
        if (relative.is_absolute() or any((folder / relative).exists() for folder in folders)
                or not Path(str(resolver.resolve(value))).is_file()):
            return value
        return str(Path(str(resolver.resolve(value))).resolve())

    return {name: located(value) for name, value in defines.items()}


def scene(path, defines, purpose='passes', digest=None):
    """The scene of file ``path`` with ``<default>`` values ``defines`` (a tuple of
    ``(name, value)`` pairs), loaded by this process on first use or when the file, or one
    it includes, has changed since. With ``digest`` (the render's), a description whose
    digest differs is refused (:class:`SceneChanged`)."""
    key = (str(path), tuple(defines), purpose)
    if key in _SCENES:  # the files it was loaded from, checked without parsing them again
        files, modified, loaded_digest, loaded = _SCENES[key]
        if _modification_times(files) == modified:
            _check_digest(path, digest, loaded_digest)
            return loaded
    files = scene_files(path, defines)  # an edit that adds an include changes the first
    modified = _modification_times(files)
    loaded_digest = files_digest(files)
    _check_digest(path, digest, loaded_digest)
    with switches_unlogged():  # logged by the client's scene_source
        loaded = load_file(path, **dict(defines))
    _SCENES[key] = (files, modified, loaded_digest, loaded)
    LOADS.append(key)
    return _SCENES[key][3]


def _check_digest(path, digest, found):
    if digest is not None and digest != found:
        raise SceneChanged(f"scene file {path}, or a file it includes, was edited after the "
                           f"render started, or differs from the client's on this worker's "
                           f"machine: its passes would mix two scenes; start the render "
                           f"again (with the same file on every machine)")


def _modification_times(files):
    """The files' modification times (None for one that is gone)."""
    return tuple(file.stat().st_mtime_ns if file.exists() else None for file in files)


def channel_names(loaded):
    """The AOV channel names of ``loaded``'s integrator (empty for plain RGB)."""
    return tuple(loaded.integrator().aov_names())


def variant():
    """The Mitsuba variant this process renders in (set when the package was imported)."""
    return mi.variant()


def render_pass(path, defines, digest, seed, spp, plan_counts=(), software=None):
    """One pass of the render of the scene whose description had ``digest``: ``spp``
    samples per pixel asked, with ``seed``, once the scene is known to render passes of
    each of the render's ``plan_counts`` of spp asked
    (:func:`~mi_heightfield.progress.rendered_counts`), so that a render's first task, not
    its last, refuses a pass the scene cannot render. Returns their mean, as a float32
    array; the samples per pixel the scene's sampler rendered
    (:func:`~mi_heightfield.progress.rendered_spp`: the pass's weight, which the client
    cannot learn without loading the scene); the scene's channel names, the Mitsuba
    variant it was rendered in and this process's id (which worker rendered it). A
    client's ``software`` (:func:`software`) other than this process's is refused."""
    check_software(software)
    with RENDERING:
        loaded = scene(path, defines, digest=digest)
        counts = tuple(plan_counts) if spp in plan_counts else (*plan_counts, spp)
        weight = dict(zip(counts, rendered_counts(loaded, counts)))[spp]
        image = mi.render(loaded, spp=spp, seed=seed)
        return np.array(image), weight, channel_names(loaded), variant(), os.getpid()


def animated_field(loaded, field):
    """The height field with id ``field`` (None: the scene's only height field), or
    ``ValueError`` listing the fields (and how many have no id, which cannot be chosen)."""
    fields = height_fields(loaded)
    if field is None and len(fields) == 1:
        return fields[0]
    chosen = [shape for shape in fields if field is not None and shape.id() == field]
    if chosen:
        return chosen[0]
    wanted = ('has several height fields' if field is None
              else f"has no height field with id '{field}'")
    ids = [f"'{shape.id()}'" for shape in fields if shape.id()]
    unnamed = len(fields) - len(ids)
    if unnamed:
        ids.append(f"{unnamed} without an id (give {'it' if unnamed == 1 else 'each'} an "
                   f"id=\"...\" to choose it)")
    raise ValueError(f"the scene {wanted}: choose one by its id (--field): "
                     f"{', '.join(ids) or 'none'}")


def heights_key(params, shape):
    """The key of ``shape``'s ``data`` in ``params`` (``mi.traverse`` of its scene): its
    id's, or for a field without an id the name Mitsuba's traversal gives it (a key made
    of the empty id had raised ``KeyError: '.data'``)."""
    return next(key for key, (_, _, node, _) in params.properties.items()
                if node is shape and key.rpartition('.')[2] == 'data')


def frame_source(heights, frame):
    """What the heights of ``frame`` are read from: ``heights`` is a height map file (its
    path is returned) or a callable from the frame number to an array (its array for
    ``frame`` is returned, called with
    :func:`~mi_heightfield.exr_threads.exr_safe_threads`: on a worker of one Dr.Jit thread
    (a local cluster's) a function that reads its frames with ``mi.Bitmap`` from EXR files
    hung for good)."""
    if callable(heights):
        with exr_safe_threads():
            return heights(frame)
    return Path(heights)


def source_digest(source):
    """SHA-256 of a :func:`frame_source`: of the file's bytes, or of the array's element
    type, shape and values, so that a frame file can tell whether it was rendered from
    the heights a sequence gives its frame now."""
    if isinstance(source, Path):
        return files_digest([source])
    array = np.ascontiguousarray(source)
    digest = hashlib.sha256(f"{array.dtype.str} {array.shape}".encode())
    digest.update(array.tobytes())
    return digest.hexdigest()


def source_heights(source, frame, reading):
    """The height grid of ``frame`` from its :func:`frame_source`, read as the field reads
    its own heights (``reading``, a :class:`~mi_heightfield.shape.HeightReading`: its
    channel and no-data handling)."""
    if isinstance(source, Path):
        return reading.load(source)
    return reading.grid(source, source=f'heights({frame})')


def frame_heights(heights, frame, reading):
    """The height grid of ``frame`` (:func:`frame_source`, :func:`source_heights`)."""
    return source_heights(frame_source(heights, frame), frame, reading)


def render_frame(path, defines, digest, field, frame, heights, spp, pass_spp, software=None):
    """Frame ``frame`` of a sequence of the scene whose description had ``digest``: the
    scene's field ``field`` given the heights of :func:`frame_heights` through
    ``mi.traverse`` (the mipmap rebuilt in place, no kernel compiled), rendered in passes
    as ``mi-heightfield render`` does. Returns the image, the channel names, the
    :func:`source_digest` of the heights it was rendered with and the Mitsuba variant it
    was rendered in (what the frame's file records of them). A client's ``software``
    other than this process's is refused (as by :func:`render_pass`)."""
    check_software(software)
    with RENDERING:
        loaded = scene(path, defines, purpose=('frames', field), digest=digest)
        params = mi.traverse(loaded)
        shape = animated_field(loaded, field)
        source = frame_source(heights, frame)
        params[heights_key(params, shape)] = tensor(source_heights(source, frame,
                                                                   shape.reading))
        params.update()
        image, _ = render_in_passes(loaded, spp, pass_spp, report=lambda *progress: None)
        return np.array(image), channel_names(loaded), source_digest(source), variant()
