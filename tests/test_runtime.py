"""Variant selection and the LLVM check, each in a fresh Python process."""

import glob
import os
import subprocess
import sys
from pathlib import Path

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


def test_the_environment_names_the_variant_and_a_wrong_one_is_refused():
    # The command line and a local Dask cluster's workers (which inherit it) render with it.
    result = run_python("import mi_heightfield, mitsuba as mi; print(mi.variant())",
                        MI_HEIGHTFIELD_VARIANT='llvm_ad_spectral')
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == 'llvm_ad_spectral'
    for wrong in ('scalar_rgb', 'llvm_ad_rbg'):
        result = run_python("import mi_heightfield", MI_HEIGHTFIELD_VARIANT=wrong)
        assert result.returncode == 1
        assert (f"MI_HEIGHTFIELD_VARIANT={wrong} is not a JIT variant of this Mitsuba build; "
                f"choose one of llvm_ad_rgb") in result.stderr


def test_the_command_line_says_a_wrong_variant_in_one_line():
    # A program that imports the package gets the exception (above), with its traceback.
    script = str(Path(sys.executable).with_name('mi-heightfield'))  # pip's console script
    for command in ([script], [sys.executable, '-m', 'mi_heightfield.cli'],
                    [sys.executable, '-m', 'mi_heightfield']):
        result = subprocess.run([*command, 'trace', '--width', '8'], capture_output=True,
                                text=True, timeout=300,
                                env={**os.environ, 'MI_HEIGHTFIELD_VARIANT': 'llvm_ad_rbg'})
        assert result.returncode == 1 and 'Traceback' not in result.stderr
        assert result.stderr.startswith("mi-heightfield: MI_HEIGHTFIELD_VARIANT=llvm_ad_rbg is "
                                        "not a JIT variant")


def test_another_module_run_with_dash_m_gets_the_exception(tmp_path):
    # Its argv[0] is '-m' while it imports the package, as the command line's is: it had
    # exited with the command line's one-line message instead of raising.
    (tmp_path / 'their_tool').mkdir()
    (tmp_path / 'their_tool' / '__init__.py').write_text('import mi_heightfield\n')
    (tmp_path / 'their_tool' / '__main__.py').write_text('print("ran")\n')
    result = subprocess.run([sys.executable, '-m', 'their_tool'], capture_output=True,
                            text=True, timeout=300, cwd=tmp_path,
                            env={**os.environ, 'MI_HEIGHTFIELD_VARIANT': 'llvm_ad_rbg'})
    assert result.returncode == 1 and 'Traceback' in result.stderr
    assert "RuntimeSetupError: MI_HEIGHTFIELD_VARIANT=llvm_ad_rbg is not a JIT" in result.stderr
    assert not result.stderr.startswith('mi-heightfield:')


def test_scalar_variant_is_refused_with_a_remedy():
    result = run_python("import mitsuba as mi; mi.set_variant('scalar_rgb'); import mi_heightfield")
    assert result.returncode == 1
    assert "needs a JIT variant" in result.stderr
    assert "mi.set_variant('llvm_ad_rgb')" in result.stderr


SWITCHED_VARIANT = """
import mitsuba as mi, mi_heightfield as mhf
scene = {'type': 'scene', 'integrator': {'type': 'hf_path'},
         'field': {'type': 'heightfield', 'data': mhf.tensor([[0, 1], [1, 0]])}}
for variant in ('llvm_ad_mono', 'scalar_rgb', 'llvm_ad_rgb'):
    mi.set_variant(variant)
    try:
        print(variant, type(mhf.load_dict(scene).integrator()).__name__)
    except Exception as error:
        print(variant, type(error).__name__, error)
"""


def test_a_variant_set_after_the_import_is_named_with_the_remedy():
    """The plugins are registered for the variant of the import alone: in another,
    load_dict had failed with Mitsuba's 'Plugin "heightfield" not found!' alone."""
    result = run_python(SWITCHED_VARIANT)
    assert result.returncode == 0, result.stderr
    mono, scalar, back = (next(line for line in result.stdout.splitlines()
                               if line.startswith(variant + ' '))
                          for variant in ('llvm_ad_mono', 'scalar_rgb', 'llvm_ad_rgb'))
    assert mono.startswith("llvm_ad_mono VariantChangedError the active Mitsuba variant is "
                           "'llvm_ad_mono', but mi_heightfield was imported in 'llvm_ad_rgb'")
    assert "mi.set_variant('llvm_ad_mono') first, or MI_HEIGHTFIELD_VARIANT=llvm_ad_mono" in mono
    assert scalar.startswith("scalar_rgb VariantChangedError") and "needs a JIT variant" in scalar
    assert back == "llvm_ad_rgb HeightFieldPathIntegrator"


OLD_LLVMS = sorted(path for pattern in ('/usr/lib/*/libLLVM-1[456].so*',
                                         '/usr/lib/llvm-1[456]/lib/libLLVM*.so*')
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


def test_an_avx2_target_can_be_emulated_and_traces_the_same():
    """``MI_HEIGHTFIELD_TARGET=avx2`` compiles 8 lanes wide without AVX-512 (with hardware
    gathers), and the traversal finds the same hits as on the native target."""
    code = ("import mi_heightfield, numpy as np, mitsuba as mi\n"
            "from mi_heightfield import runtime, tensor\n"
            "from mi_heightfield.terrain import fbm\n"
            "field = mi.load_dict({'type': 'heightfield', 'data': tensor(fbm(65, seed=3))})\n"
            "rng = np.random.default_rng(0)\n"
            "o = np.stack([rng.uniform(-1, 1, 4096), rng.uniform(-1, 1, 4096), np.full(4096, 1.0)])\n"
            "d = np.stack([rng.normal(size=4096) * 0.3, rng.normal(size=4096) * 0.3, -np.ones(4096)])\n"
            "t = field.trace(mi.Ray3f(mi.Point3f(o.astype(np.float32)),"
            " mi.Vector3f((d / np.linalg.norm(d, axis=0)).astype(np.float32)))).t.numpy()\n"
            "cpu, features, width = runtime.llvm_target()\n"
            "print(runtime.EMULATED_AVX2, width, '+avx512f' in features.split(','),"
            " '+fast-gather' in features.split(','), repr(t.tobytes().hex()))")
    native, emulated = run_python(code), run_python(code, MI_HEIGHTFIELD_TARGET='avx2')
    assert native.returncode == 0 and emulated.returncode == 0, native.stderr + emulated.stderr
    changed, width, avx512, gathers, hits = emulated.stdout.split()
    assert (changed, width, avx512, gathers) == ('True', '8', 'False', 'True')
    assert hits == native.stdout.split()[-1]


EXR_WITH_ONE_THREAD = """
import sys
import drjit as dr, numpy as np
import mi_heightfield as mhf
from mi_heightfield.images import write_image
dr.set_thread_count(1)  # as each worker of a local cluster of as many workers as cores
scene = mhf.load_file(sys.argv[1], resx='16', resy='12', spp='1')
write_image(sys.argv[2], np.ones((4, 4, 3)))
assert dr.thread_count() == 1
print('done')
"""


def test_exr_files_are_read_and_written_with_one_dr_jit_thread(tmp_path):
    # Mitsuba's OpenEXR tasks never ran on a pool of one thread: loading lava.xml (an EXR
    # radiance texture) and writing an EXR hung for good.
    scene = Path(__file__).resolve().parents[1] / 'scenes' / 'lava.xml'
    result = subprocess.run([sys.executable, '-c', EXR_WITH_ONE_THREAD, str(scene),
                             str(tmp_path / 'out.exr')], capture_output=True, text=True,
                            timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == 'done', result.stderr
    assert (tmp_path / 'out.exr').stat().st_size > 0


FRAMES_WITH_ONE_THREAD = """
import sys
from pathlib import Path
import drjit as dr, mitsuba as mi, numpy as np
from mi_heightfield.frames import render_frames
from mi_heightfield.images import write_image
from mi_heightfield.terrain import fbm
folder, heights = Path(sys.argv[1]), sys.argv[2]
for frame in range(2):
    write_image(folder / f'h{frame}.exr', fbm(33, 41, seed=frame)[..., None], preview=False)
    (folder / f'h{frame}.exr').rename(folder / f'h{frame}.pfm')  # Mitsuba reads by content
(folder / 'scene.xml').write_text(sys.argv[3])


def read_by_mitsuba(frame):  # a user's function reading its frames' EXR files
    return np.array(mi.Bitmap(str(folder / f'h{frame}.pfm')))


dr.set_thread_count(1)  # as each worker of a local cluster of as many workers as cores
sources = [folder / 'h0.pfm', folder / 'h1.pfm'] if heights == 'files' else read_by_mitsuba
render_frames(folder / 'scene.xml', sources, str(folder / 'f{:02d}.exr'), frames=2, spp=1,
              pass_spp=1, report=lambda *progress: None)
assert dr.thread_count() == 1
print('done')
"""


@pytest.mark.parametrize('heights', ['files', 'function'])
def test_frames_of_exr_heights_render_with_one_dr_jit_thread(tmp_path, heights):
    # A frame's heights read by mi.Bitmap from OpenEXR (a .pfm holding one, or a function
    # of the frame number that reads EXR files) hung for good on such a worker.
    from conftest import terrain_scene_xml
    scene = terrain_scene_xml(rfilter='box', heights='h0.pfm')
    result = subprocess.run([sys.executable, '-c', FRAMES_WITH_ONE_THREAD, str(tmp_path),
                             heights, scene], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == 'done', result.stderr
    assert (tmp_path / 'f01.exr').stat().st_size > 0
