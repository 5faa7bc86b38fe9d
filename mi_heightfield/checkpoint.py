"""The state of a render in passes that arrive in any order, saved so it can be resumed.

A cluster finishes passes out of order, and may finish one twice (Dask reruns the tasks of
a worker that died, and a rerun can race its original). :class:`PassCollector` adds each
seed once, in seed order, through :class:`~mi_heightfield.progress.PassSum`, so the sum
has the bits of the one-process render; passes that arrive before their turn wait in
memory. Each pass comes with the samples per pixel its worker's sampler rendered
(:func:`~mi_heightfield.progress.rendered_spp`), its weight in the sum: the client need
not load the scene to know how its sampler rounds a count. :func:`save` writes all of it
(the ordered sum, the waiting passes, each pass's samples, the channel names, the Mitsuba
variant and the Mitsuba and Dr.Jit versions they were rendered with) atomically
to one ``.npz`` file, so an interrupted render loses only the passes in flight;
:func:`load` restores it, refusing a checkpoint of another render, and one of an earlier
version, which had weighted each pass by the samples asked of it
(:data:`UNWEIGHTED_CHECKPOINT`).
"""

import hashlib
import json
import zipfile
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import mitsuba as mi

from .files import atomic_path, unreadable
from .loading import explicit_variables, scene_files
from .progress import PassSum, pass_plan


@dataclass(frozen=True)
class RenderArguments:
    """What a render's passes depend on: a checkpoint resumes only the same render (the
    same scene file, by its path and the digest of its and its includes' content,
    :func:`scene_digest`)."""
    scene: str
    defines: tuple
    spp: int
    pass_spp: int
    digest: str = ''

    @staticmethod
    def of(scene, defines, spp, pass_spp):
        """The arguments of a render of the scene file ``scene`` as it is now."""
        return RenderArguments(scene, defines, spp, pass_spp, scene_digest(scene, defines))

    def plan(self):
        """The ``(seed, spp asked)`` passes (:func:`~mi_heightfield.progress.pass_plan`)."""
        return pass_plan(self.spp, self.pass_spp)

    def describe(self):
        defines = ''.join(f' -D {name}={value}' for name, value in self.defines)
        return f"{self.scene}{defines} --spp {self.spp} --pass-spp {self.pass_spp}"


def scene_digest(scene, defines=()):
    """SHA-256 of the bytes of the scene file ``scene`` and of the files it includes
    (``defines`` may name them): a description edited between an interrupted render and
    its resumption is another scene (the height maps and other files it names are not
    read)."""
    return files_digest(scene_files(scene, defines))


def files_digest(files):
    """SHA-256 of the bytes of ``files``, in order (:func:`scene_digest` of the files a
    scene description was read from)."""
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.read_bytes())
    return digest.hexdigest()


class PassCollector:
    """The finished passes of the render ``arguments`` (see the module docstring)."""

    def __init__(self, arguments, channels=(), variant=None, software=None):
        self.arguments, self.channels = arguments, tuple(channels)
        self.variant = variant  # the Mitsuba variant of the passes (None: none yet)
        # The Mitsuba and Dr.Jit versions of the passes (worker.software(); None: unknown).
        self.software = software
        self.asked = dict(arguments.plan())  # seed -> the spp asked of its pass
        self.spp_of = {}   # seed -> the spp its pass rendered, for each seed added
        self.sum = PassSum()
        self.summed = 0    # seeds 0 .. summed - 1 are in the sum
        self.waiting = {}  # seed -> its image (NumPy), arrived before its turn

    def add(self, seed, image, spp, channels=(), variant=None):
        """Add the pass ``seed``: its mean image of ``spp`` samples per pixel (the count its
        sampler rendered, its weight), rendered in the Mitsuba ``variant``; False if it was
        already added. Passes of different variants (workers started with different
        ``MI_HEIGHTFIELD_VARIANT``s, a resume in another one) do not mix: a spectral and an
        RGB image have the same shape, and would average silently."""
        if seed < self.summed or seed in self.waiting:
            return False
        if seed not in self.asked:
            raise ValueError(f"seed {seed} is not a pass of {self.arguments.describe()}")
        self.check_variant(variant, f"pass {seed} of {self.arguments.describe()} was "
                                    f"rendered in")
        self.variant = variant or self.variant
        self.channels = tuple(channels) or self.channels
        self.waiting[seed] = np.asarray(image, dtype=np.float32)
        self.spp_of[seed] = spp
        while self.summed in self.waiting:
            self.sum.add(mi.TensorXf(self.waiting.pop(self.summed)), self.spp_of[self.summed])
            self.summed += 1
        return True

    def check_variant(self, variant, rendered_in):
        """Refuse passes of the Mitsuba ``variant`` (None: unknown) if those added so far
        are of another; ``rendered_in`` says whose passes (what was "rendered in" it)."""
        if variant is not None and self.variant not in (None, variant):
            raise ValueError(f"{rendered_in} the variant {variant}, the passes before it in "
                             f"{self.variant}: give every worker (and a resumed render) the "
                             f"same MI_HEIGHTFIELD_VARIANT")

    @property
    def seeds(self):
        """The seeds added, in order."""
        return list(range(self.summed)) + sorted(self.waiting)

    @property
    def spp(self):
        """Samples per pixel added (as rendered)."""
        return sum(self.spp_of.values())

    def missing(self):
        """The ``(seed, spp asked)`` passes still to render."""
        done = set(self.seeds)
        return [(seed, spp) for seed, spp in self.arguments.plan() if seed not in done]

    @property
    def complete(self):
        return self.summed == len(self.asked)

    def mean(self):
        """The image: the spp-weighted mean of every pass (once :attr:`complete`)."""
        return self.sum.mean()


def checkpoint_path(output):
    """Where the checkpoint of a render into ``output`` is kept: beside it."""
    output = Path(output)
    return output.with_name(output.name + '.checkpoint.npz')


def lock_path(output):
    """The lock a cluster render into ``output`` holds while it runs (beside it), so that a
    second render into the same file cannot share, and spoil, its checkpoint."""
    output = Path(output)
    return output.with_name(output.name + '.lock')


def save(collector, path):
    """Write ``collector``'s state to ``path`` atomically."""
    arrays = {'waiting_seeds': np.array(sorted(collector.waiting), dtype=np.int64)}
    if collector.sum.total is not None:
        arrays['total'] = np.array(collector.sum.total)
    for seed, image in collector.waiting.items():
        arrays[f'waiting_{seed}'] = image
    header = {'arguments': asdict(collector.arguments), 'summed': collector.summed,
              'rendered_spp': sorted(collector.spp_of.items()),
              'channels': list(collector.channels), 'variant': collector.variant,
              'software': collector.software}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as temporary:
        np.savez(temporary, header=np.array(json.dumps(header)), **arrays)


def load(path, arguments):
    """The :class:`PassCollector` saved at ``path``, which must be of the render
    ``arguments`` (else ``ValueError`` saying whose it is) and whole (else ``ValueError``
    naming the file). Its ``-D`` values equal to the scene's ``<default>`` values are
    left out, as the render's are (:func:`~mi_heightfield.worker.scene_source`): a
    checkpoint that kept them is of the same render."""
    stored, header, arrays = _read(path)
    if stored.scene == arguments.scene:  # its -D values told as the render's are
        stored = replace(stored, defines=tuple(sorted(explicit_variables(
            stored.scene, dict(stored.defines)).items())))
    if stored != arguments:
        raise ValueError(f"the checkpoint {path} is of another render "
                         f"({_differences(stored, arguments)}); remove it or render with "
                         f"its arguments")
    collector = PassCollector(arguments, header['channels'], header.get('variant'),
                              header.get('software'))
    collector.summed = header['summed']
    collector.spp_of = {seed: spp for seed, spp in header['rendered_spp']}
    if 'total' in arrays:
        collector.sum = PassSum(mi.TensorXf(arrays['total']),
                                sum(collector.spp_of[seed] for seed in range(collector.summed)))
    collector.waiting = {int(seed): arrays[f'waiting_{seed}']
                         for seed in arrays['waiting_seeds']}
    return collector


#: Why a checkpoint of an earlier version (a ``summed_spp``, no ``rendered_spp``) is not
#: resumed: its sum weighted each pass by the spp asked of it, and it does not say how many
#: the sampler rendered, so its passes cannot be weighted as a resumed render's are.
UNWEIGHTED_CHECKPOINT = ("the checkpoint {path} was written by an earlier mi-heightfield, "
                         "which weighted each pass by the samples asked of it, not by those "
                         "the scene's sampler rendered (more, for samplers that round a "
                         "count: orthogonal, stratified, multijitter, ldsampler); remove it "
                         "to start the render again")


def _read(path):
    """``(its RenderArguments, header, {name: array})`` of the checkpoint file ``path``,
    holding every entry a checkpoint needs (:func:`_missing`); a ``ValueError`` naming the
    file if it cannot be read so, or saying it is of an earlier version
    (:data:`UNWEIGHTED_CHECKPOINT`)."""
    try:
        with np.load(path) as saved:
            arrays = {name: saved[name] for name in saved.files}
        header = json.loads(str(arrays.pop('header')))
        stored = RenderArguments(**{**header['arguments'], 'defines': tuple(
            map(tuple, header['arguments']['defines']))})
        earlier = 'summed_spp' in header and 'rendered_spp' not in header
        missing = [] if earlier else _missing(header, arrays)
        if missing:
            raise KeyError(', '.join(missing))
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as error:
        raise ValueError(unreadable(path, error) + "; remove it to start again") from None
    if earlier:
        raise ValueError(UNWEIGHTED_CHECKPOINT.format(path=path))
    return stored, header, arrays


def _missing(header, arrays):
    """The entries of a checkpoint's ``header`` and ``arrays`` that it lacks: the sum
    whenever passes were summed, each waiting pass, the spp of each pass added."""
    waiting = arrays['waiting_seeds'].tolist()
    needed = [f'waiting_{seed}' for seed in waiting] + (['total'] if header.get('summed')
                                                        else [])
    missing = [key for key in ('channels', 'summed', 'rendered_spp') if key not in header]
    missing += [name for name in needed if name not in arrays]
    if not missing and {seed for seed, _ in header['rendered_spp']} != \
            {*range(header['summed']), *waiting}:
        missing.append('rendered_spp of each pass')
    return missing


def _differences(stored, arguments):
    """What the render ``arguments`` change from the checkpoint's ``stored`` ones."""
    if (stored.scene, stored.defines, stored.spp, stored.pass_spp) == \
            (arguments.scene, arguments.defines, arguments.spp, arguments.pass_spp):
        return f"{stored.scene} as it was: the file has changed since"
    return f"{stored.describe()}, not {arguments.describe()}"
