"""Variant selection and the LLVM check, each in a fresh Python process."""

import glob
import os
import subprocess
import sys

import pytest


def run_python(code, **env):
    return subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=300, env={**os.environ, **env})


def test_default_variant_is_llvm_ad_rgb():
    result = run_python("import mi_heightfield, mitsuba as mi; print(mi.variant())")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == 'llvm_ad_rgb'


def test_an_existing_jit_variant_is_kept():
    result = run_python("import mitsuba as mi; mi.set_variant('llvm_ad_spectral'); "
                        "import mi_heightfield; print(mi.variant())")
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == 'llvm_ad_spectral'


def test_scalar_variant_is_refused_with_a_remedy():
    result = run_python("import mitsuba as mi; mi.set_variant('scalar_rgb'); import mi_heightfield")
    assert result.returncode == 1
    assert "needs a JIT variant" in result.stderr
    assert "mi.set_variant('llvm_ad_rgb')" in result.stderr


OLD_LLVMS = sorted(path for pattern in ('/usr/lib/*/libLLVM-1[456].so*', '/usr/lib/llvm-1[456]/lib/libLLVM*.so*')
                   for path in glob.glob(pattern))


@pytest.mark.skipif(not OLD_LLVMS, reason="no LLVM older than 17 on this machine to try")
def test_old_llvm_gives_an_error_instead_of_an_abort():
    result = run_python("import mi_heightfield", DRJIT_LIBLLVM_PATH=OLD_LLVMS[0])
    assert result.returncode == 1, (result.returncode, result.stderr[-2000:])
    assert 'RuntimeSetupError' in result.stderr
    assert 'apt-get install -y libllvm19' in result.stderr
    assert 'LLVM ERROR' not in result.stderr


@pytest.mark.parametrize('choice', ['hardware', 'emulated'])
def test_hardware_gathers_are_chosen_on_avx2_without_avx512(choice):
    """The target change happens exactly where LLVM would otherwise emulate gathers, and
    ``MI_HEIGHTFIELD_GATHERS=emulated`` turns it off."""
    result = run_python(
        "import mi_heightfield\n"
        "from mi_heightfield import runtime\n"
        "print(runtime.HARDWARE_GATHERS, runtime.llvm_target()[1])",
        MI_HEIGHTFIELD_GATHERS=choice)
    assert result.returncode == 0, result.stderr
    changed, features = result.stdout.split()
    enabled = set(features.split(','))
    if choice == 'emulated':
        assert changed == 'False'
    else:  # every AVX2 target without AVX-512 ends up with gather instructions
        avx2_only = '+avx2' in enabled and '+avx512f' not in enabled
        assert '+fast-gather' in enabled or not avx2_only
        assert changed == 'False' or '+fast-gather' in enabled
