"""Mitsuba variant selection and the LLVM check, done before any kernel runs.

Importing this module (``import mi_heightfield`` does it first):

* selects ``llvm_ad_rgb`` when no Mitsuba variant has been set yet;
* accepts any JIT variant (``llvm_*`` or ``cuda_*``), because the traversal is a
  Dr.Jit kernel; scalar variants are refused, since they would trace one ray at a
  time in Python;
* checks, for LLVM variants, the version of the ``libLLVM`` that Dr.Jit loaded.
  Releases before 17 cannot compile the ``llvm.maximum`` intrinsic that Mitsuba's
  kernels use and abort the whole process ("LLVM ERROR: Cannot select ...
  fmaximum"); we measured this with Debian's LLVM 14, 15 and 16, and LLVM 19
  works. Asking for the version does not compile anything, so the check turns
  that abort into a readable error.
"""

import drjit as dr
import mitsuba as mi

DEFAULT_VARIANT = 'llvm_ad_rgb'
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
    """Select the default variant if none is set, validate it, and return its name."""
    variant = mi.variant()
    if variant is None:
        if DEFAULT_VARIANT not in mi.variants():
            raise RuntimeSetupError(
                f"This Mitsuba build has no '{DEFAULT_VARIANT}' variant (available: "
                f"{', '.join(mi.variants())}); select an llvm_* or cuda_* variant first.")
        check_llvm(loaded_llvm_version())
        mi.set_variant(DEFAULT_VARIANT)
        return DEFAULT_VARIANT
    check_variant(variant)
    if variant.startswith('llvm_'):
        check_llvm(loaded_llvm_version())
    return variant


VARIANT = select_variant()
