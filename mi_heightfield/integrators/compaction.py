"""Packing the paths still alive into a dense wavefront, sampler included.

After a path tracer's first bounce most paths of a terrain frame have ended (their bounce
ray escaped to the sky), and the SIMD packets of one symbolic loop then trace the rest
with most lanes idle: a packet's traversal takes as long as its slowest active lane,
whatever the number of them (measured on bounce rays from the 1024² DEM, packets with
38%, 15% and 6% of their lanes active take 0.69, 0.44 and 0.28 of a full packet's time).
Gathered into a dense wavefront, the same rays trace 1.6, 2.3 and 2.9x as fast.

Packing the paths is a gather of their state (:func:`pack`). Packing the *sampler* keeps
the image what it would be without packing: each surviving lane takes its own random
stream along, and the streams the lanes end with are put back where the lanes came from
(:class:`PackedSampler`), so the next pass continues them. This holds for Mitsuba's
``independent`` sampler (the default), whose state is one random stream per lane. The
others (``stratified``, ``multijitter``, ``orthogonal``, ``ldsampler``) derive a lane's
samples from its position in the wavefront as well, which packing would change; their
paths are not packed. The sampler's state is reached through Dr.Jit's own traversal of the
C++ object (the one its symbolic loops use: ``drjit.detail.collect_indices`` /
``update_indices``), each variable's type read from Dr.Jit's core.
"""

import ctypes
from functools import lru_cache
from pathlib import Path

import drjit as dr
import mitsuba as mi

_VAR_TYPE = '_Z12jit_var_typej'  # jit_var_type(uint32 index): a variable's VarType


@lru_cache(maxsize=None)
def _array_types():
    """``{VarType code: array type}`` of Dr.Jit's core, found by probing one array of
    each type a sampler's state may hold."""
    query = getattr(ctypes.CDLL(str(Path(dr.__file__).parent / 'libdrjit-core.so')),
                    _VAR_TYPE)
    query.restype, query.argtypes = ctypes.c_uint32, [ctypes.c_uint32]
    types = {}
    for array_type in (mi.Bool, mi.Int32, mi.UInt32, mi.Int64, mi.UInt64, mi.Float,
                       mi.Float64):
        probe = dr.zeros(array_type, 2)
        dr.eval(probe)
        types[query(dr.detail.collect_indices(probe)[0] & 0xffffffff)] = array_type
    return query, types


def _state_arrays(sampler):
    """The sampler's state variables as arrays of their own types (``None`` where a type
    is not one :func:`_array_types` knows)."""
    query, types = _array_types()
    indices = dr.detail.collect_indices(sampler)
    templates = [types.get(query(index & 0xffffffff)) for index in indices]
    if None in templates:
        return None
    return dr.detail.update_indices([t() for t in templates], indices)


def _assign(sampler, arrays):
    dr.detail.update_indices(sampler, dr.detail.collect_indices(arrays))


def alive_lanes(alive):
    """The lanes where the evaluated mask ``alive`` is set, ``None`` where it is nowhere.

    Dr.Jit compiles a one-lane wavefront as scalars, a kernel of its own; one lane is
    therefore kept twice (the same state and stream, the same result written twice).
    """
    lanes = dr.compress(alive)
    if dr.width(lanes) == 0:
        return None
    if dr.width(lanes) == 1:
        lanes = dr.gather(mi.UInt32, lanes, dr.zeros(mi.UInt32, 2))
        dr.eval(lanes)
    return lanes


def pack(values, index):
    """``values`` (a PyTree of arrays or Mitsuba structs) at the lanes ``index``."""
    return dr.gather(type(values), values, index)


def unpack(packed, index, full):
    """``full`` (a PyTree of arrays of the whole wavefront) with the lanes ``index``
    replaced by ``packed`` (their values, in the packed order): the inverse of
    :func:`pack`.

    A scatter into a copy of ``full``, unless derivatives are tracked: then a gather from
    the packed lanes, since Dr.Jit 1.5.0's forward-mode derivative of such a scatter aborts
    the process ("jit_assemble(): dirty variable encountered"), which made ``dr.forward``
    through a render whose paths were packed fail; a gather's derivatives are gathers
    (forward) and scatter-adds (backward). The gather, with the two scatters that give each
    lane its slot, made a primal terrain frame 1.04x slower (fBm 1024^2, 16 spp)."""
    if not (dr.grad_enabled(packed) or dr.grad_enabled(full)):
        unpacked = dr.copy(full)
        dr.scatter(unpacked, packed, index)
        return unpacked
    width = dr.width(full)
    inside = dr.zeros(mi.Bool, width)
    dr.scatter(inside, True, index)
    slot = dr.zeros(mi.UInt32, width)
    dr.scatter(slot, dr.arange(mi.UInt32, dr.width(index)), index)
    return dr.select(inside, dr.gather(type(packed), packed, slot, inside), full)


class PackedSampler:
    """A sampler narrowed to some lanes of its wavefront, and widened back.

    ``pack(index)`` makes ``sampler`` draw only for the lanes ``index`` of its wavefront
    (each lane's own stream, in the new lane order); ``unpack()`` puts the streams those
    lanes ended with back into the full wavefront's state.
    """

    #: Samplers whose state is all there is to a lane's stream (see the module docstring).
    PACKABLE = ('IndependentSampler',)

    def __init__(self, sampler, width):
        self.sampler, self.width = sampler, width
        self.full = None
        self.index = None

    @classmethod
    def packs_kind(cls, sampler):
        """Whether ``sampler`` is of a kind whose streams can be packed (its state decides
        the rest: :meth:`packable`)."""
        return sampler.class_name() in cls.PACKABLE

    def packable(self):
        """Whether the sampler's streams can be packed (see the module docstring)."""
        if not self.packs_kind(self.sampler):
            return False
        state = _state_arrays(self.sampler)
        return state is not None and all(dr.width(a) == self.width for a in state)

    def pack(self, index):
        """Narrow the sampler to the lanes ``index`` (it must be :meth:`packable`)."""
        self.full, self.index = _state_arrays(self.sampler), index
        _assign(self.sampler, [pack(a, index) for a in self.full])

    def unpack(self):
        """Widen the sampler back to the full wavefront, with the packed lanes' streams."""
        merged = [dr.copy(full) for full in self.full]
        for full, packed in zip(merged, _state_arrays(self.sampler)):
            dr.scatter(full, packed, self.index)
        _assign(self.sampler, merged)
