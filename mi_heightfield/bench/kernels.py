"""Where one pass of a frame goes, kernel by kernel: Dr.Jit's kernel history.

A pass of ``hf_path`` launches the same kernels in the same order whatever the geometry (the
same render loop: the first kernel, then per evaluated wavefront the grouping of its rays,
their shadow and bounce traversals and the shading, the packing, the last vertices' loop,
the splat), so the kernels of the height field's pass and of the mesh's, both rendered by
``hf_path``, pair one to one. Each pair is put in a part of the pass by the field's kernel:
its position and the traversal loops it holds (their Dr.Jit labels, ``heightfield_any_hit``
and ``heightfield_traversal``, which the mesh's kernels replace by calls to Embree). The
times are Dr.Jit's own of each kernel (``execution_time``, wall-clock ms on the thread pool).
"""

import re

import drjit as dr
import mitsuba as mi

from .frames import PAIRED_SEED

#: The parts of a pass, in the order the tables give them.
FIRST_KERNEL = "the first kernel (camera rays, their hits, the first vertex's samples)"
FIRST_SHADOW, FIRST_BOUNCE = "the first vertex's shadow rays", "the first vertex's bounce rays"
PACKED_SHADOW = "the packed vertices' shadow rays"
PACKED_BOUNCE = "the packed vertices' bounce rays"
LAST_LOOP = "the last vertices' loop"
THE_REST = 'shading, grouping, packing and the splat'
PARTS = (FIRST_KERNEL, FIRST_SHADOW, FIRST_BOUNCE, PACKED_SHADOW, PACKED_BOUNCE, LAST_LOOP,
         THE_REST)


def pass_kernels(scene, integrator, pass_spp):
    """``[(ms, lanes, loop labels)]`` of the kernels one ``pass_spp`` pass of ``scene`` by
    ``integrator`` launches, after an untimed pass that compiles them (or finds them in
    Dr.Jit's cache)."""
    def render():
        image = mi.render(scene, integrator=integrator, spp=pass_spp, seed=PAIRED_SEED)
        dr.eval(image)
        dr.sync_thread()

    render()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history()  # empties it
        render()
        history = dr.kernel_history()
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    kernels = []
    for kernel in history:
        if kernel.get('type') != dr.KernelType.JIT:
            continue
        ir = kernel.get('ir')
        ir = ir.getvalue() if hasattr(ir, 'getvalue') else str(ir or '')
        kernels.append((float(kernel['execution_time']), int(kernel['size']),
                        frozenset(re.findall(r'heightfield_any_hit|heightfield_traversal|hf_path',
                                             ir))))
    return kernels


def part_of(index, kernel, full_width):
    """The :data:`PARTS` entry of the field's ``index``-th kernel of a pass (``kernel`` as
    :func:`pass_kernels` gives it; ``full_width``: the lanes of the pass's first kernel)."""
    _, lanes, labels = kernel
    if index == 0:
        return FIRST_KERNEL
    if 'hf_path' in labels:
        return LAST_LOOP
    first = lanes == full_width
    if 'heightfield_any_hit' in labels:
        return FIRST_SHADOW if first else PACKED_SHADOW
    if 'heightfield_traversal' in labels:
        return FIRST_BOUNCE if first else PACKED_BOUNCE
    return THE_REST


def parts(field_kernels, mesh_kernels):
    """``{part: (field ms, mesh ms)}`` of two passes' kernels, paired one to one (None if
    the passes launched different numbers of kernels, which cannot be paired)."""
    if len(field_kernels) != len(mesh_kernels) or not field_kernels:
        return None
    totals = {part: [0.0, 0.0] for part in PARTS}
    width = field_kernels[0][1]
    for index, (field, mesh) in enumerate(zip(field_kernels, mesh_kernels)):
        part = totals[part_of(index, field, width)]
        part[0] += field[0]
        part[1] += mesh[0]
    return {part: tuple(times) for part, times in totals.items()}
