"""Frame sequences of dynamic fields: one frame per task, in one process or on a cluster.

Frame ``i`` gives one height field of the scene the heights of frame ``i`` (a height map
file, or an array from a Python callable) through ``mi.traverse`` and renders the scene
(:func:`mi_heightfield.worker.render_frame`): each process loads the scene once, rebuilds
the mipmap in place for every frame and reuses its compiled kernels. Every frame is
rendered with the same seeds, so a static part of the scene has the same noise in every
frame and a frame does not depend on where it was rendered. Frames are written as they
finish, atomically, so a frame file that exists is complete. Each records in its metadata
what it was rendered from (:func:`frame_identity`: the scene file and its digest, ``-D``
values, field, spp, the frame's heights and their digest, the Mitsuba variant and
versions), and ``resume`` keeps a frame file only if that is what the sequence would
render it from now: any other is refused before a frame is rendered
(:func:`check_kept_frames`), as a checkpoint of another render is. Without a Dask client
nothing imports ``distributed``.
"""

import glob
import json
import os
import re
import time
from contextlib import closing
from pathlib import Path

from . import worker
from .checkpoint import scene_digest
from .files import unreadable
from .heightmap import check_height_file
from .images import read_metadata, write_image
from .progress import reporting

#: The metadata entry in which a frame file records what it was rendered from (an EXR
#: header attribute, a PNG text chunk): the JSON of its :func:`frame_identity`.
IDENTITY = 'mi_heightfield.frame'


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
    path = _formatted(output, frame)
    if path == _formatted(output, frame + 1):
        raise ValueError(f"-o {output}: every frame would be written to {path}; add a field "
                         f"for the frame number, e.g. frame_{{:04d}}.exr")
    return path


def _formatted(output, frame):
    """``output`` formatted with ``frame`` (a ``ValueError`` if it is not a pattern)."""
    try:
        return Path(output.format(frame))
    except (IndexError, KeyError, ValueError) as error:
        raise ValueError(f"-o {output}: not a frame pattern ({error}); use one field for "
                         f"the frame number, e.g. frame_{{:04d}}.exr") from None


def frame_paths(output, count):
    """The files of frames ``0 .. count - 1`` (:func:`frame_path`), or a ``ValueError``
    naming two frames that would be written to one file, checked before any frame is
    rendered: a field that truncates (``{!s:.1}``: frames 1 and 10) or a folder the path
    leaves again (``out/{}/../f.exr``) writes frames to one file, each over the other,
    where a frame and the next are told apart."""
    paths, first = [frame_path(output, 0)], {}
    paths += [_formatted(output, frame) for frame in range(1, count)]
    for frame, path in enumerate(paths):
        earlier = first.setdefault(os.path.normpath(os.path.abspath(path)), frame)
        if earlier != frame:
            raise ValueError(f"-o {output}: frames {earlier} and {frame} would both be written "
                             f"to {path}; give the frame number a field that tells all "
                             f"{count} frames apart, e.g. frame_{{:04d}}.exr")
    return paths


def frame_identity(job, frame, heights, heights_digest, variant):
    """What frame ``frame`` of a sequence is rendered from, as its file records it: the
    sequence's ``job`` (``scene``, ``defines``, ``scene_sha256``, ``field``, ``spp``,
    ``pass_spp``, ``software``: the same for every frame), the frame's ``heights`` (its
    height map file, or the name of the callable), the
    :func:`~mi_heightfield.worker.source_digest` of the heights it was given and the
    Mitsuba ``variant`` it was rendered in; as JSON reads it back (lists, not tuples)."""
    return json.loads(json.dumps({**job, 'frame': frame, 'heights': heights,
                                  'heights_sha256': heights_digest, 'variant': variant}))


#: What each entry of a :func:`frame_identity` is, in the messages that say it differs.
IDENTITY_ENTRIES = {'scene': 'the scene file', 'defines': 'the -D values',
                    'scene_sha256': "the SHA-256 of the scene file and its includes",
                    'field': 'the --field', 'spp': '--spp', 'pass_spp': '--pass-spp',
                    'frame': 'the frame number', 'heights': 'the heights',
                    'heights_sha256': "the SHA-256 of the frame's heights",
                    'software': 'the Mitsuba and Dr.Jit versions', 'variant': 'the variant'}


def _identity_differences(stored, expected):
    """What ``stored`` (a frame file's identity) has other than ``expected``, as words:
    ``--spp: 4 in the file, 16 now; ...``."""
    keys = [key for key in IDENTITY_ENTRIES if stored.get(key) != expected.get(key)]
    keys += sorted(key for key in {*stored, *expected} - set(IDENTITY_ENTRIES)
                   if stored.get(key) != expected.get(key))
    return '; '.join(f"{IDENTITY_ENTRIES.get(key, key)}: {_shown(stored.get(key))} in the "
                     f"file, {_shown(expected.get(key))} now" for key in keys)


def _shown(value):
    """An identity entry's value as a message shows it (the -D values as -D pairs, the
    versions as :func:`~mi_heightfield.worker.listed`)."""
    if isinstance(value, dict):
        return worker.listed(value)
    if isinstance(value, list):
        return ' '.join(f"-D {name}={text}" for name, text in value) or 'none'
    return 'none' if value is None else str(value)


def stored_identity(path):
    """The :func:`frame_identity` the frame file ``path`` records, or None if it records
    none (written by an earlier mi-heightfield, or another program); a ``ValueError``
    naming the file if it cannot be read."""
    try:
        text = read_metadata(path, IDENTITY)
        return None if text is None else json.loads(text)
    except (RuntimeError, ValueError) as error:
        raise ValueError(unreadable(path, error) + "; delete it to render it again") from None


def check_kept_frames(paths, expected):
    """Refuse to resume a sequence beside frame files of ``paths`` rendered from anything
    else than the :func:`frame_identity` ``expected[frame]`` of each: another scene,
    ``-D`` value, field, spp or heights, another variant or Mitsuba. Mixed in, they would
    make a sequence of two renders that no one asked for, silently. The message names
    the first such file, what differs, how many others do, and the fixes. A file that
    records nothing (an earlier version's) cannot be told to be this sequence's: it is
    refused too."""
    differing = []
    for frame, path in paths.items():
        stored = stored_identity(path)
        if stored != expected[frame]:
            differing.append((path, stored, expected[frame]))
    if not differing:
        return
    path, stored, wanted = differing[0]
    why = ("records no identity of the render that made it (a frame written by an earlier "
           "mi-heightfield, or by another program), so it cannot be told to be this "
           "sequence's" if stored is None
           else f"was rendered from other inputs than this sequence's "
                f"({_identity_differences(stored, wanted)})")
    others = (f" ({len(differing) - 1} more of the {len(paths)} frame files kept differ)"
              if len(differing) > 1 else '')
    raise ValueError(f"--resume: the frame file {path} {why}{others}; resume only with the "
                     f"options and heights the frames were rendered with, or delete the "
                     f"frame files that differ to render them again (without --resume, "
                     f"every frame is rendered again)")


def _callable_name(function):
    """The name a frame file records for a callable of heights: its module and name."""
    name = getattr(function, '__qualname__', type(function).__qualname__)
    return f"{getattr(function, '__module__', None) or '?'}.{name}()"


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
    this process. ``resume``: skip frames whose file exists, once every such file is
    known to have been rendered from what this sequence renders it from
    (:func:`check_kept_frames`; on a cluster, in the workers' variant; a callable of
    heights is called in this process for the frames kept, whose heights are compared by
    their digest). ``report(frames done,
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
    paths = frame_paths(output, len(sources))
    kept = [frame for frame, file in enumerate(paths) if resume and file.exists()]
    digest, software = scene_digest(path, defines), worker.software()
    job = {'scene': path, 'defines': defines, 'scene_sha256': digest, 'field': field,
           'spp': spp, 'pass_spp': pass_spp, 'software': software}
    named = [_callable_name(source) if callable(source) else source for source in sources]
    sequence_variant = None  # the variant of the frames kept, else of the first rendered
    if kept:
        variant = sequence_variant = (worker.variant() if client is None
                                      else _workers_variant(client))
        check_kept_frames({frame: paths[frame] for frame in kept}, {
            frame: frame_identity(job, frame, named[frame], worker.source_digest(
                worker.frame_source(sources[frame], frame)), variant)
            for frame in kept})
    todo = sorted(set(range(len(paths))) - set(kept))
    done, start = len(kept), time.perf_counter()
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
        for frame, (image, channels, heights_digest, variant) in finished:
            sequence_variant = _checked_variant(frame, variant, sequence_variant)
            identity = frame_identity(job, frame, named[frame], heights_digest, variant)
            write_image(paths[frame], image, channels, preview=False,
                        metadata={IDENTITY: json.dumps(identity)})
            done += 1
            report(done, len(paths), time.perf_counter() - start)
    return paths


def _checked_variant(frame, variant, sequence_variant):
    """The sequence's variant once frame ``frame`` came back rendered in ``variant``: a
    worker started with another ``MI_HEIGHTFIELD_VARIANT`` (one that joined the cluster
    during the sequence) would have written its frames beside the others', spectral
    frames among RGB ones, unseen."""
    if sequence_variant not in (None, variant):
        raise ValueError(f"frame {frame} was rendered in the variant {variant}, the frames "
                         f"before it in {sequence_variant}: give every Dask worker the "
                         f"same MI_HEIGHTFIELD_VARIANT, and render the sequence again "
                         f"with --resume")
    return variant


def _workers_variant(client):
    """The Mitsuba variant the workers of ``client`` render in, which frames kept from
    before must have been rendered in; a ``ValueError`` if they render in several."""
    from .distributed import workers_variants
    variants = workers_variants(client)
    if len(variants) > 1:
        raise ValueError(f"the Dask workers render in the variants {', '.join(variants)}: "
                         f"give every worker the same MI_HEIGHTFIELD_VARIANT")
    return variants[0] if variants else worker.variant()
