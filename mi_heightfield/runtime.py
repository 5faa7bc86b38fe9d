"""Mitsuba variant selection and the LLVM check, done before any kernel runs.

Importing this module (``import mi_heightfield`` does it first):

* selects ``llvm_ad_rgb`` when no Mitsuba variant has been set yet, or the variant that
  ``MI_HEIGHTFIELD_VARIANT`` names (so that the command line and the processes of a local
  Dask cluster, which inherit the environment, render e.g. spectrally);
* accepts any JIT variant (``llvm_*`` or ``cuda_*``), because the traversal is a
  Dr.Jit kernel; scalar variants are refused, since they would trace one ray at a
  time in Python;
* checks, for LLVM variants, the version of the ``libLLVM`` that Dr.Jit loaded.
  Releases before 17 cannot compile the ``llvm.maximum`` intrinsic that Mitsuba's
  kernels use and abort the whole process ("LLVM ERROR: Cannot select ...
  fmaximum"); we measured this with Debian's LLVM 14, 15 and 16, and LLVM 19
  works. Asking for the version does not compile anything, so the check turns
  that abort into a readable error;
* makes LLVM emit the CPU's gather instructions on AVX2 machines whose tuning model says
  gathers are slow (every AMD Zen, Intel before Skylake): LLVM then replaces each
  ``llvm.masked.gather`` by eight scalar loads behind eight data-dependent branches,
  and the traversal, which gathers six times per step, spends most of its time
  mispredicting them (see :func:`use_hardware_gathers`).
"""

import ctypes
import os
from pathlib import Path

import drjit as dr
import mitsuba as mi

DEFAULT_VARIANT = 'llvm_ad_rgb'
VARIANT_ENV = 'MI_HEIGHTFIELD_VARIANT'
MIN_LLVM_VERSION = (17, 0, 0)
LLVM_REMEDY = ("Install a newer LLVM (Debian 12: 'apt-get install -y libllvm19') or point "
               "DRJIT_LIBLLVM_PATH to a libLLVM.so of version 17 or newer, then restart Python.")


class RuntimeSetupError(ImportError):
    """The Python process cannot run mi_heightfield's kernels (variant or LLVM)."""


def check_variant(variant):
    """Raise :class:`RuntimeSetupError` unless ``variant`` is a JIT variant."""
    if not (variant.startswith('llvm_') or variant.startswith('cuda_')):
        raise RuntimeSetupError(
            f"mi_heightfield needs a JIT variant of Mitsuba (llvm_* or cuda_*), but the active "
            f"variant is '{variant}'. Call mi.set_variant('{DEFAULT_VARIANT}') before importing "
            f"mi_heightfield.")


class VariantChangedError(RuntimeError):
    """Mitsuba's active variant is not the one the package was imported in."""


def check_active_variant():
    """Raise :class:`VariantChangedError` unless Mitsuba's active variant is :data:`VARIANT`,
    the one the package was imported in: Mitsuba registers a plugin for the active variant
    alone, and the package's classes derive from that variant's, so after
    ``mi.set_variant`` to another, ``heightfield`` and the integrators are unknown plugins
    there (Mitsuba's error had said only 'Plugin "heightfield" not found!')."""
    active = mi.variant()
    if active == VARIANT:
        return
    if active.startswith(('llvm_', 'cuda_')):
        remedy = (f"select the variant before importing mi_heightfield (mi.set_variant("
                  f"'{active}') first, or {VARIANT_ENV}={active}), one variant per process, "
                  f"or go back with mi.set_variant('{VARIANT}')")
    else:  # a scalar variant, which the import refuses too (check_variant)
        remedy = (f"it needs a JIT variant (llvm_* or cuda_*): go back with "
                  f"mi.set_variant('{VARIANT}')")
    raise VariantChangedError(
        f"the active Mitsuba variant is '{active}', but mi_heightfield was imported in "
        f"'{VARIANT}', the only variant its plugins (heightfield, hf_path, hf_volpath, hf_aov) "
        f"are registered for; {remedy}")


def check_llvm(version):
    """Raise :class:`RuntimeSetupError` if the loaded libLLVM ``version`` is too old."""
    if version is None:
        raise RuntimeSetupError(
            "Dr.Jit could not load any libLLVM shared library, so the llvm variants cannot run. "
            + LLVM_REMEDY)
    if tuple(version) < MIN_LLVM_VERSION:
        found = '.'.join(str(v) for v in version)
        raise RuntimeSetupError(
            f"Dr.Jit loaded libLLVM {found}, which aborts the process when compiling Mitsuba's "
            f"kernels (LLVM < {MIN_LLVM_VERSION[0]} cannot select 'fmaximum'). " + LLVM_REMEDY)


def loaded_llvm_version():
    """Version of the libLLVM Dr.Jit loaded, or None if it found none (compiles nothing)."""
    return dr.detail.llvm_version() if dr.has_backend(dr.JitBackend.LLVM) else None


def select_variant():
    """Select the variant if none is set (``MI_HEIGHTFIELD_VARIANT``, else the default),
    validate it, and return its name."""
    variant = mi.variant()
    chosen = variant is None
    if chosen and VARIANT_ENV in os.environ:
        variant = os.environ[VARIANT_ENV]
        jit_variants = [name for name in mi.variants() if name.startswith(('llvm_', 'cuda_'))]
        if variant not in jit_variants:
            raise RuntimeSetupError(f"{VARIANT_ENV}={variant} is not a JIT variant of this "
                                    f"Mitsuba build; choose one of {', '.join(jit_variants)}")
    elif chosen:
        variant = DEFAULT_VARIANT
        if variant not in mi.variants():
            raise RuntimeSetupError(
                f"This Mitsuba build has no '{DEFAULT_VARIANT}' variant (available: "
                f"{', '.join(mi.variants())}); select an llvm_* or cuda_* variant first.")
    check_variant(variant)
    if variant.startswith('llvm_'):
        check_llvm(loaded_llvm_version())
    if chosen:
        mi.set_variant(variant)
    return variant


GATHERS_ENV = 'MI_HEIGHTFIELD_GATHERS'
_SET_TARGET = '_Z19jit_llvm_set_targetPKcS0_j'  # jit_llvm_set_target(cpu, features, width)
_TARGET_CPU = '_Z19jit_llvm_target_cpuv'
_TARGET_FEATURES = '_Z24jit_llvm_target_featuresv'
_VECTOR_WIDTH = '_Z21jit_llvm_vector_widthv'


def _drjit_core():
    return ctypes.CDLL(str(Path(dr.__file__).parent / 'libdrjit-core.so'))


def llvm_target():
    """``(cpu, features, vector width)`` Dr.Jit compiles its LLVM kernels for."""
    core = _drjit_core()
    cpu, features, width = (getattr(core, name) for name in
                            (_TARGET_CPU, _TARGET_FEATURES, _VECTOR_WIDTH))
    cpu.restype = features.restype = ctypes.c_char_p
    width.restype = ctypes.c_uint32
    return cpu().decode(), features().decode(), width()


TARGET_ENV = 'MI_HEIGHTFIELD_TARGET'
AVX2_CPU = 'znver3'  # the AVX2 machine the benchmarks name: AMD Zen, 8 lanes, 16 registers


def _set_target(cpu, features, width):
    getattr(_drjit_core(), _SET_TARGET)(cpu.encode(), features.encode(), ctypes.c_uint32(width))


def emulate_avx2():
    """Compile for an AVX2 CPU without AVX-512 on a machine that has it
    (``MI_HEIGHTFIELD_TARGET=avx2``).

    The kernels then run 8 lanes wide with 16 vector registers and AMD Zen's tuning
    model, as on the AVX2 machines the package must be fast on, so that register
    pressure and instruction selection can be measured on an AVX-512 machine. (Gathers
    and the memory system remain the host's.) Returns whether the target was changed.
    """
    if os.environ.get(TARGET_ENV, 'native') != 'avx2':
        return False
    _, features, _ = llvm_target()
    narrowed = [('-' + f[1:]) if f[1:].startswith(('avx512', 'evex512', 'avx10', 'amx'))
                else f for f in features.split(',')]
    _set_target(AVX2_CPU, ','.join(narrowed), 8)
    return True


def use_hardware_gathers():
    """Add LLVM's ``fast-gather`` tuning to Dr.Jit's target on AVX2 CPUs without AVX-512.

    Measured on an AMD EPYC (Zen), 1024^2 primary rays over 1024^2 cells, A/B in one
    process: the traversal runs 13% (oblique view) and 9% (grazing) faster. It only
    changes instruction selection, never results; AVX-512 machines use gathers already.
    ``MI_HEIGHTFIELD_GATHERS=emulated`` keeps LLVM's choice. Returns whether the target was
    changed. Uses Dr.Jit's C API (``jit_llvm_set_target``), which its Python bindings do not
    expose.
    """
    if os.environ.get(GATHERS_ENV, 'hardware') == 'emulated':
        return False
    cpu, features, width = llvm_target()
    enabled = set(features.split(','))
    if '+avx2' not in enabled or '+avx512f' in enabled or '+fast-gather' in enabled:
        return False
    _set_target(cpu, features + ',+fast-gather', width)
    return True


VARIANT = select_variant()
EMULATED_AVX2 = VARIANT.startswith('llvm_') and emulate_avx2()
HARDWARE_GATHERS = VARIANT.startswith('llvm_') and use_hardware_gathers()
