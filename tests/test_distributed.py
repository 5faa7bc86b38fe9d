"""Rendering on a Dask cluster: the same bits as one process, no lost or doubled passes,
resumable renders, frame sequences, and clear errors (one local cluster of 2 workers)."""

import asyncio
import contextlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

import mitsuba as mi
from mi_heightfield import cli, heightmap, worker
from mi_heightfield.checkpoint import (PassCollector, RenderArguments, checkpoint_path, load,
                                       lock_path, save, scene_digest)
from mi_heightfield.files import InUse, exclusive_lock
from mi_heightfield.frames import (frame_path, frame_paths, height_files, render_frames,
                                   stored_identity)
from mi_heightfield.heightmap import load_height_file
from mi_heightfield.images import write_image
from mi_heightfield.loading import load_file
from mi_heightfield.progress import render_in_passes
from mi_heightfield.scene import height_fields
from mi_heightfield.terrain import fbm

from conftest import interrupted_command, terrain_scene_xml

distributed = pytest.importorskip('mi_heightfield.distributed')
CommClosedError = pytest.importorskip('distributed.comm').CommClosedError
dask_distributed = pytest.importorskip('distributed')


def quiet(*progress):
    """A ``report`` that shows nothing."""


@pytest.fixture(scope='module')
def scenes(tmp_path_factory):
    """Scene files: ``box`` and ``gaussian`` films, ``broken`` (its heights missing) and
    ``orthogonal`` (a box film and an orthogonal sampler, which rounds sample counts)."""
    folder = tmp_path_factory.mktemp('scenes')
    mi.Bitmap(fbm(33, 41, seed=1)).write(str(folder / 'terrain.exr'))
    files = {}
    for name, rfilter, heights, sampler in [
            ('box', 'box', 'terrain.exr', 'independent'),
            ('gaussian', 'gaussian', 'terrain.exr', 'independent'),
            ('broken', 'box', 'missing_heights.exr', 'independent'),
            ('orthogonal', 'box', 'terrain.exr', 'orthogonal')]:
        files[name] = folder / f'{name}.xml'
        files[name].write_text(terrain_scene_xml(rfilter=rfilter, heights=heights,
                                                 sampler=sampler))
    return files


@pytest.fixture(scope='module')
def client():
    with distributed.connect(workers=2) as client:
        yield client


def one_process(scene, spp, pass_spp, **defines):
    image, _ = render_in_passes(load_file(scene, **defines), spp, pass_spp, report=quiet)
    return np.array(image)


def test_cluster_render_has_the_bits_of_one_process(client, scenes):
    result = distributed.render(client, scenes['box'], 30, 4, report=quiet)
    assert np.array_equal(np.array(result.image), one_process(scenes['box'], 30, 4))
    assert sorted(result.rendered) == list(range(8)) and result.resumed == []
    assert len(set(result.rendered.values())) == 2  # both workers rendered passes
    for loads in client.run(lambda: worker.LOADS).values():
        assert len(loads) == len(set(loads)) == 1  # each worker loaded the scene once


def test_gaussian_film_agrees_to_float_rounding(client, scenes):
    """The gaussian filter's scatter-adds make two processes differ by float rounding (here
    up to 2.5e-7 relative)."""
    result = distributed.render(client, scenes['gaussian'], 16, 4, {'resx': '32'}, report=quiet)
    reference = one_process(scenes['gaussian'], 16, 4, resx='32')
    assert reference.shape == (36, 32, 3) and reference.mean() > 0.05
    np.testing.assert_allclose(np.array(result.image), reference, rtol=1e-6, atol=1e-7)


def test_killed_worker_loses_no_pass_and_doubles_none(client, scenes):
    """A worker process killed while it renders: its passes are rerun elsewhere with their
    seeds, and the image keeps its bits."""
    pids = client.run(os.getpid)
    killed, lost = [], []

    def kill_a_busy_worker(done, total, elapsed):
        # The first time after a pass that a worker is busy (the client keeps only a few
        # passes on the cluster, which fast passes may all have finished).
        busy = [(address, keys) for address, keys in client.processing().items() if keys]
        if done and busy and not killed:
            address, keys = busy[0]
            os.kill(pids[address], signal.SIGKILL)
            killed.append(pids[address])
            lost.extend(int(key.split('-')[1]) for key in keys)

    result = distributed.render(client, scenes['box'], 96, 8, {'resx': '160'},
                                report=kill_a_busy_worker)
    assert np.array_equal(np.array(result.image), one_process(scenes['box'], 96, 8, resx='160'))
    assert sorted(result.rendered) == list(range(12))  # each seed once
    assert lost and all(result.rendered[seed] != killed[0] for seed in lost)
    assert killed[0] not in client.run(os.getpid).values()
    client.wait_for_workers(2, timeout=60)  # the nanny restarts the worker


class Interrupted(Exception):
    """Stands for whatever stops a render: a crash, Ctrl-C, the machine going down."""


def test_interrupted_render_resumes_to_the_same_bits(client, scenes, tmp_path):
    saved = checkpoint_path(tmp_path / 'out.exr')

    def interrupt_after_three(done, total, elapsed):
        if done >= 3:
            raise Interrupted

    with pytest.raises(Interrupted):
        distributed.render(client, scenes['box'], 40, 4, checkpoint_file=saved,
                           report=interrupt_after_three)
    arguments = RenderArguments.of(str(scenes['box'].resolve()), (), 40, 4)
    kept = load(saved, arguments).seeds
    assert len(kept) >= 3
    with pytest.raises(ValueError, match='is of another render'):
        distributed.render(client, scenes['box'], 48, 4, checkpoint_file=saved, resume=True)
    # -D resx=48, the scene's own <default>, is the same render told another way.
    result = distributed.render(client, scenes['box'], 40, 4, {'resx': '48'},
                                checkpoint_file=saved, resume=True, report=quiet)
    assert result.resumed == kept and sorted(result.rendered) == sorted(set(range(10)) - set(kept))
    assert np.array_equal(np.array(result.image), one_process(scenes['box'], 40, 4))


def test_a_checkpoint_that_kept_a_define_equal_to_its_default_resumes(scenes, tmp_path):
    # A checkpoint may hold -D resx=48, the scene's <default>, which renders now leave out.
    path, defines = worker.scene_source(scenes['box'], {'resx': '48'})
    assert defines == ()
    collector = PassCollector(RenderArguments.of(path, (('resx', '48'),), 10, 5))
    assert collector.add(0, np.zeros((2, 3, 3), np.float32), 5)
    save(collector, tmp_path / 'state.npz')
    assert load(tmp_path / 'state.npz', RenderArguments.of(path, defines, 10, 5)).seeds == [0]


def test_passes_of_another_variant_do_not_mix(client, scenes, tmp_path):
    # A spectral and an RGB pass have the same shape: workers started with different
    # MI_HEIGHTFIELD_VARIANTs, or a resume in another one, would have averaged them.
    arguments = RenderArguments(str(scenes['box']), (), 10, 3)
    image = np.zeros((2, 3, 3), np.float32)
    collector = PassCollector(arguments)
    assert collector.add(0, image, 3, variant='llvm_ad_spectral')
    save(collector, tmp_path / 'state.npz')
    restored = load(tmp_path / 'state.npz', arguments)
    for kept in (collector, restored):
        with pytest.raises(ValueError, match="pass 1 of .* was rendered in the variant "
                                             "llvm_ad_rgb, the passes before it in "
                                             "llvm_ad_spectral: give every worker .* the same "
                                             "MI_HEIGHTFIELD_VARIANT"):
            kept.add(1, image, 3, variant='llvm_ad_rgb')
    assert restored.add(1, image, 3, variant='llvm_ad_spectral')
    # The workers say which variant they render in (the cluster's: the client's here).
    path, defines = worker.scene_source(scenes['box'])
    _, _, _, variant, _ = client.submit(worker.render_pass, path, defines, None, 0, 1).result()
    assert variant == mi.variant()
    # A resume asks the workers before any pass: these render in the client's variant.
    saved = tmp_path / 'spectral.npz'
    spectral = PassCollector(RenderArguments.of(path, (), 10, 3))
    spectral.add(0, image, 3, variant='llvm_ad_spectral')
    save(spectral, saved)

    def no_pass(*_):
        raise AssertionError('a pass was rendered before the variants were compared')

    with pytest.raises(ValueError, match=f"the workers resuming .* render in the variant "
                                         f"{mi.variant()}, the passes before it in "
                                         f"llvm_ad_spectral"):
        distributed.render(client, scenes['box'], 10, 3, checkpoint_file=saved, resume=True,
                           report=no_pass)


def test_workers_of_other_mitsuba_or_drjit_versions_refuse_the_render(client, scenes,
                                                                      monkeypatch, tmp_path):
    # Passes rendered by another Dr.Jit's kernels or Mitsuba's plugins would have averaged
    # into the image unseen; such a worker refuses the task, for passes and frames alike.
    path, defines = worker.scene_source(scenes['box'])
    own = worker.software()
    assert own == {'mitsuba': mi.__version__, 'drjit': __import__('drjit').__version__}
    worker.render_pass(path, defines, None, 0, 1, software=own)  # the same versions render
    monkeypatch.setattr(worker, 'software', lambda: {'mitsuba': '3.8.0', 'drjit': own['drjit']})
    expected = (f"this worker has drjit {own['drjit']}, mitsuba {mi.__version__}, the client "
                f"drjit {own['drjit']}, mitsuba 3.8.0: its images would differ from the "
                f"others'; install the client's versions on every worker \\('pip install "
                f"drjit=={own['drjit']} mitsuba==3.8.0'\\)")

    def no_pass(done, *_):
        assert done == 0, 'a pass of other versions was added'

    with pytest.raises(worker.SoftwareDiffers, match=expected):
        distributed.render(client, scenes['box'], 4, 2, report=no_pass)
    heights = tmp_path / 'h.npy'
    np.save(heights, fbm(33, 41, seed=2))
    with pytest.raises(worker.SoftwareDiffers, match=expected):
        render_frames(scenes['box'], [heights], str(tmp_path / 'f{:02d}.exr'), spp=1,
                      client=client, report=quiet)
    assert not (tmp_path / 'f00.exr').exists()


def test_a_checkpoint_of_other_mitsuba_or_drjit_versions_is_not_resumed(client, scenes,
                                                                          tmp_path):
    # The workers are checked against the client, whose versions may have changed since
    # the checkpoint was saved (an upgrade on every machine): its passes had averaged with
    # the new ones unseen. A checkpoint keeps the versions of its passes.
    path, defines = worker.scene_source(scenes['box'])
    saved = tmp_path / 'older.npz'
    older = PassCollector(RenderArguments.of(path, (), 10, 3), variant=mi.variant(),
                          software={**worker.software(), 'mitsuba': '3.8.0'})
    older.add(0, np.zeros((2, 3, 3), np.float32), 3, variant=mi.variant())
    save(older, saved)

    def no_pass(*_):
        raise AssertionError('a pass was rendered beside those of other versions')

    with pytest.raises(worker.SoftwareDiffers, match=re.escape(
            f"the checkpoint {saved} holds passes of {path} --spp 10 --pass-spp 3 rendered "
            f"with drjit {worker.software()['drjit']}, mitsuba 3.8.0, this render has "
            f"{worker.listed(worker.software())}: its passes would average")):
        distributed.render(client, scenes['box'], 10, 3, checkpoint_file=saved, resume=True,
                           report=no_pass)
    # A render's checkpoint holds the versions it rendered with.
    def interrupt_after_one(done, *_):
        if done:
            raise Interrupted

    with pytest.raises(Interrupted):
        distributed.render(client, scenes['box'], 10, 3, checkpoint_file=saved,
                           report=interrupt_after_one)
    assert load(saved, RenderArguments.of(path, (), 10, 3)).software == worker.software()


def test_passes_add_in_seed_order_whatever_order_they_arrive_in(scenes, tmp_path):
    """Each pass weighs the spp it rendered, kept through a checkpoint: passes of 3, 3, 3
    and 1 spp asked, rendered as a stratified sampler rounds them, 4, 4, 4 and 1."""
    arguments = RenderArguments(str(scenes['box']), (), 10, 3)
    rendered = {0: 4, 1: 4, 2: 4, 3: 1}
    rng = np.random.default_rng(3)
    images = {seed: rng.random((2, 3, 3), dtype=np.float32) for seed in range(4)}
    in_order, shuffled = PassCollector(arguments), PassCollector(arguments)
    for seed in range(4):
        in_order.add(seed, images[seed], rendered[seed])
    assert shuffled.add(2, images[2], 4) and shuffled.add(3, images[3], 1)
    assert not shuffled.add(3, images[3], 1)  # a rerun's duplicate
    save(shuffled, tmp_path / 'new' / 'state.npz')  # its folder made
    restored = load(tmp_path / 'new' / 'state.npz', arguments)
    assert restored.seeds == [2, 3] and restored.spp == 5 and restored.missing() == [(0, 3), (1, 3)]
    for seed in (1, 0):
        restored.add(seed, images[seed], rendered[seed])
    assert restored.complete and not restored.add(0, images[0], 4)
    assert restored.spp == in_order.spp == in_order.sum.spp == 13
    assert np.array_equal(np.array(restored.mean()), np.array(in_order.mean()))
    expected = sum(images[seed] * spp for seed, spp in rendered.items()) / 13
    np.testing.assert_allclose(np.array(in_order.mean()), expected, rtol=1e-6)


def test_a_scene_that_fails_on_a_worker_stops_the_render_with_its_error(client, scenes):
    with pytest.raises(Exception, match='missing_heights.exr') as failure:
        distributed.render(client, scenes['broken'], 64, 4, report=quiet)
    assert failure.value.__notes__ == [distributed.WORKER_NOTE]  # says where it was raised


def test_a_pass_the_scene_cannot_render_stops_the_render_before_any_pass(client, scenes,
                                                                         tmp_path):
    """Passes of 16, 16 and 12 spp under samples_per_pass 8: every task checks the render's
    pass counts first, so the last pass's does not fail only once the others are done."""
    scene = tmp_path / 'per_pass.xml'
    scene.write_text(scenes['box'].read_text().replace(
        '<integer name="max_depth" value="3"/>',
        '<integer name="max_depth" value="3"/><integer name="samples_per_pass" value="8"/>'))
    (tmp_path / 'terrain.exr').write_bytes((scenes['box'].parent / 'terrain.exr').read_bytes())
    reports = []
    with pytest.raises(ValueError, match=r"a pass of 12 spp is no multiple of the "
                                         r"integrator's samples_per_pass \(8\)"):
        distributed.render(client, scene, 44, 16,
                           report=lambda done, total, _: reports.append(done))
    assert reports == [0]


def waves(frame):
    """The heights of an animation's frame (module level: Dask pickles it by reference)."""
    return fbm(33, 41, seed=10 + frame, amplitude=0.3)


def test_frames_on_the_cluster_are_the_frames_of_one_process(client, scenes, tmp_path):
    frames = {}
    for where, cluster in [('local', None), ('cluster', client)]:
        frames[where] = render_frames(scenes['box'], waves, str(tmp_path / where / 'f{:02d}.exr'),
                                      frames=4, spp=4, pass_spp=2, client=cluster, report=quiet)
        assert [path.name for path in frames[where]] == [f'f{i:02d}.exr' for i in range(4)]
    local, cluster = ([np.array(mi.Bitmap(str(path))) for path in frames[where]]
                      for where in ('local', 'cluster'))
    for one, other in zip(local, cluster):
        assert np.array_equal(one, other)
    assert np.abs(local[0] - local[1]).mean() > 1e-3  # the field moved


def test_a_stopped_sequence_leaves_no_frame_on_the_cluster(client, scenes, tmp_path):
    """Whatever stops the loop over the frames (Ctrl-C while a frame is written, a
    ``report`` that raises) cancels the frames still queued before the call returns. They
    had stayed on the cluster, rendering, for as long as the exception's traceback lived
    (a notebook keeps the last one), and a Ctrl-C of ``frames --workers`` printed
    "Exception ignored ... RuntimeError: IOLoop is closed" when they were cancelled after
    the client had closed. (``distributed.render`` loops over the results without naming
    them, so they end with the loop.)"""
    def interrupt_after_one(done, total, elapsed):
        if done >= 1:
            raise Interrupted

    def held(prefix):  # the tasks the client has on the cluster
        client.sync(asyncio.sleep, 0.05)
        return sum(str(name).startswith(prefix) for name in client.futures)

    with pytest.raises(Interrupted) as stopped:
        render_frames(scenes['box'], waves, str(tmp_path / 'f{:02d}.exr'), frames=8, spp=1,
                      pass_spp=1, client=client, report=interrupt_after_one)
    assert stopped.value.__traceback__ is not None and held('render_frame-') == 0
    with pytest.raises(Interrupted):
        distributed.render(client, scenes['box'], 8, 1, report=interrupt_after_one)
    assert held('render_pass-') == 0


def test_frames_command_renders_height_files_and_resumes(scenes, tmp_path, capsys):
    for frame in range(3):
        mi.Bitmap(waves(frame)).write(str(tmp_path / f'heights_{frame}.exr'))
    output = str(tmp_path / 'out' / 'frame_{:03d}.png')
    arguments = ['frames', str(scenes['box']), '--heights', str(tmp_path / 'heights_*.exr'),
                 '-o', output, '--spp', '2']
    assert cli.main(arguments) == 0
    assert 'frame_000.png .. ' in capsys.readouterr().out
    first = [frame_path(output, frame) for frame in range(3)]
    assert all(path.exists() for path in first)
    first[1].unlink()
    stamps = [first[0].stat().st_mtime_ns, first[2].stat().st_mtime_ns]
    assert cli.main(arguments + ['--resume']) == 0
    assert first[1].exists()
    # What was rendered (it had said "3 frames of 2 spp" for the one it rendered).
    assert '3 frames of 2 spp, 1 rendered in ' in (out := capsys.readouterr().out)
    assert ', 2 kept from before (--resume): ' in out
    assert [first[0].stat().st_mtime_ns, first[2].stat().st_mtime_ns] == stamps
    assert cli.main(arguments[:-2] + ['--heights', str(tmp_path / 'none_*.exr')]) == 1
    assert "--heights" in capsys.readouterr().err


def height_maps(folder, seeds):
    """Height map files ``heights_{frame}.exr`` of the frames' ``waves`` (``seeds``: frame
    -> the frame of ``waves`` it holds)."""
    for frame, seed in enumerate(seeds):
        mi.Bitmap(waves(seed)).write(str(folder / f'heights_{frame}.exr'))
    return str(folder / 'heights_*.exr')


@pytest.mark.parametrize('suffix', ['.exr', '.png'])
def test_resume_keeps_only_frames_rendered_from_the_same_inputs(scenes, tmp_path, suffix):
    """A frame file records what it was rendered from; --resume refuses, before rendering,
    frames of another spp, resolution, scene or heights (they had been kept beside the
    new ones, silently), and frames that record nothing (an earlier version's)."""
    heights = height_maps(tmp_path, [0, 1])
    output = str(tmp_path / 'out' / ('f{:02d}' + suffix))
    options = dict(spp=1, pass_spp=1)
    paths = render_frames(scenes['box'], heights, output, report=quiet, **options)
    stored = stored_identity(paths[1])
    assert (stored['spp'], stored['frame'], stored['heights']) == (1, 1, str(
        (tmp_path / 'heights_1.exr').resolve()))
    assert stored['variant'] == mi.variant() and stored['software'] == worker.software()
    stamps = [path.stat().st_mtime_ns for path in paths]
    render_frames(scenes['box'], heights, output, resume=True, report=quiet, **options)
    assert [path.stat().st_mtime_ns for path in paths] == stamps  # kept: the same inputs

    def refused(message, **changes):
        before = [path.stat().st_mtime_ns for path in paths]
        with pytest.raises(ValueError, match=message):
            render_frames(changes.pop('scene', scenes['box']), heights, output, resume=True,
                          report=quiet, **{**options, **changes})
        assert [path.stat().st_mtime_ns for path in paths] == before  # nothing rendered

    fixes = ("resume only with the options and heights the frames were rendered with, or "
             "delete the frame files that differ to render them again")
    refused(re.escape(f"--resume: the frame file {paths[0]} was rendered from other inputs "
                      f"than this sequence's (--spp: 1 in the file, 2 now) (1 more of the 2 "
                      f"frame files kept differ); {fixes}"), spp=2)
    refused(r"\(the -D values: none in the file, -D resx=40 now\)", defines={'resx': '40'})
    refused(r"\(the scene file: .*box.xml in the file, .*gaussian.xml now; the SHA-256",
            scene=scenes['gaussian'])
    height_maps(tmp_path, [0, 5])  # frame 1's heights made again, others
    refused(re.escape(f"the frame file {paths[1]} was rendered from other inputs than this "
                      f"sequence's (the SHA-256 of the frame's heights: "
                      f"{stored['heights_sha256']} in the file, "))
    height_maps(tmp_path, [0, 1])  # the same heights again: the frames are kept
    render_frames(scenes['box'], heights, output, resume=True, report=quiet, **options)
    write_image(paths[0], np.zeros((36, 48, 3), np.float32), preview=False)  # no identity
    refused(re.escape(f"the frame file {paths[0]} records no identity of the render that "
                      f"made it (a frame written by an earlier mi-heightfield, or by another "
                      f"program), so it cannot be told to be this sequence's; {fixes}"))
    assert [path.stat().st_mtime_ns for path in paths][1:] == stamps[1:]


def test_resume_compares_the_heights_a_function_gives_its_frames(scenes, tmp_path):
    output = str(tmp_path / 'f{:02d}.exr')
    render_frames(scenes['box'], waves, output, frames=2, spp=1, pass_spp=1, report=quiet)
    stamp = Path(output.format(0)).stat().st_mtime_ns
    render_frames(scenes['box'], waves, output, frames=2, spp=1, pass_spp=1, resume=True,
                  report=quiet)
    assert Path(output.format(0)).stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match=r"f00.exr was rendered from other inputs .*the "
                                         r"heights: .*\.waves\(\) in the file, "
                                         r".*\.<lambda>\(\) now; the SHA-256"):
        render_frames(scenes['box'], lambda frame: waves(frame + 1), output, frames=2, spp=1,
                      pass_spp=1, resume=True, report=quiet)


def test_frames_rendered_in_another_variant_stop_the_sequence(scenes, tmp_path, monkeypatch):
    # A worker of another MI_HEIGHTFIELD_VARIANT (one joining a cluster mid-sequence) had
    # written its frames among the others'; here the second frame comes back spectral.
    rendered = worker.render_frame

    def from_a_spectral_worker(*args):
        image, channels, digest, variant = rendered(*args)
        return image, channels, digest, 'llvm_ad_spectral' if args[4] == 1 else variant

    monkeypatch.setattr(worker, 'render_frame', from_a_spectral_worker)
    output = str(tmp_path / 'f{:02d}.exr')
    with pytest.raises(ValueError, match="frame 1 was rendered in the variant "
                                         "llvm_ad_spectral, the frames before it in "
                                         "llvm_ad_rgb: give every Dask worker the same"):
        render_frames(scenes['box'], waves, output, frames=3, spp=1, pass_spp=1,
                      report=quiet)
    assert Path(output.format(0)).exists() and not Path(output.format(1)).exists()


def test_frames_rendered_on_the_cluster_resume_by_the_same_checks(client, scenes, tmp_path):
    # The cluster's frames record what one process's record (their variant the workers').
    heights = height_maps(tmp_path, [0, 1])
    output = str(tmp_path / 'f{:02d}.exr')
    paths = render_frames(scenes['box'], heights, output, spp=1, pass_spp=1, client=client,
                          report=quiet)
    local = render_frames(scenes['box'], heights, str(tmp_path / 'local' / 'f{:02d}.exr'),
                          spp=1, pass_spp=1, report=quiet)
    assert [stored_identity(path) for path in paths] == \
        [stored_identity(path) for path in local]
    paths[1].unlink()
    with pytest.raises(ValueError, match=r"f00.exr was rendered from other inputs .*"
                                         r"\(--spp: 1 in the file, 2 now; --pass-spp: 1 in the file, 2 now\)"):
        render_frames(scenes['box'], heights, output, spp=2, pass_spp=2, client=client,
                      resume=True, report=quiet)
    assert not paths[1].exists()
    render_frames(scenes['box'], heights, output, spp=1, pass_spp=1, client=client,
                  resume=True, report=quiet)
    assert stored_identity(paths[1]) == stored_identity(local[1])


def test_height_files_given_in_python_as_a_list_or_a_pattern(scenes, tmp_path):
    # A str or path is a pattern, as --heights (its characters had been taken for the
    # files: "/ is a directory, not a file").
    files = []
    for frame in range(2):
        files.append(tmp_path / f'heights_{frame}.exr')
        mi.Bitmap(waves(frame)).write(str(files[-1]))
    rendered = {}
    for name, heights in [('list', files), ('str', str(tmp_path / 'heights_*.exr')),
                          ('path', tmp_path / 'heights_*.exr')]:
        rendered[name] = [np.array(mi.Bitmap(str(path))) for path in render_frames(
            scenes['box'], heights, str(tmp_path / name / 'f{:02d}.exr'), spp=1, pass_spp=1,
            report=quiet)]
    assert len(rendered['list']) == 2
    for name in ('str', 'path'):
        assert all(map(np.array_equal, rendered[name], rendered['list']))
    # A count of frames other than the files' (it had been ignored, every file rendered).
    with pytest.raises(ValueError, match=r'frames=1 with 2 height map files'):
        render_frames(scenes['box'], files, str(tmp_path / 'one' / 'f{:02d}.exr'), frames=1,
                      report=quiet)
    assert not (tmp_path / 'one').exists()


def test_a_frame_file_that_is_no_height_map_is_refused_before_the_first_frame(
        scenes, tmp_path, capsys, monkeypatch):
    """A pattern that also matches a text file, or a height map declaring too many samples:
    refused before any frame is rendered (the frames before it had been)."""
    for frame in range(2):
        mi.Bitmap(waves(frame)).write(str(tmp_path / f'heights_{frame}.exr'))
    (tmp_path / 'heights_notes.txt').write_text('frames 0 and 1: waves')
    output = tmp_path / 'out' / 'frame_{:03d}.exr'
    assert cli.main(['frames', str(scenes['box']), '--heights', str(tmp_path / 'heights_*'),
                     '-o', str(output), '--spp', '1']) == 1
    assert "heights_notes.txt: unsupported file extension '.txt'" in capsys.readouterr().err
    assert not output.parent.exists()
    with open(tmp_path / 'heights_huge.npy', 'wb') as file:
        np.lib.format.write_array_header_1_0(
            file, {'descr': '<f4', 'fortran_order': False, 'shape': (2000, 3000)})
    files = [tmp_path / 'heights_0.exr', tmp_path / 'heights_huge.npy']
    monkeypatch.setattr(heightmap.os, 'sysconf', lambda name: 1024)  # 1 MiB "machine"
    with pytest.raises(ValueError, match=r'heights_huge\.npy: 2000 x 3000 .* too large'):
        render_frames(scenes['box'], files, str(output), spp=1, report=quiet)
    assert not output.parent.exists()


def test_frames_are_read_as_the_field_reads_its_heights(tmp_path, capsys):
    # Its channel and no-data settings (frames had been read with none: "pass channel=").
    def frame_file(frame):
        heights = waves(frame)
        heights[5, 7] = -5  # a void
        channels = np.stack([np.zeros_like(heights), heights], axis=-1)
        path = tmp_path / f'heights_{frame}.exr'
        mi.Bitmap(channels, mi.Bitmap.PixelFormat.MultiChannel, ['B', 'G']).write(str(path))
        return path
    files = [frame_file(frame) for frame in range(2)]
    scene = tmp_path / 'scene.xml'
    scene.write_text(terrain_scene_xml(heights=files[0].name).replace(
        f'<string name="filename" value="{files[0].name}"/>',
        f'<string name="filename" value="{files[0].name}"/><string name="channel" value="G"/>'
        f'<float name="nodata" value="-5"/><string name="nodata_fill" value="nearest"/>'))
    (shape,) = height_fields(load_file(scene))
    expected = load_height_file(files[1], channel='G', nodata=-5, nodata_fill='nearest')
    assert np.array_equal(worker.frame_heights(str(files[1]), 1, shape.reading), expected)
    assert expected.min() > -1  # the void filled
    output = str(tmp_path / 'out' / 'frame_{:03d}.png')
    assert cli.main(['frames', str(scene), '--heights', str(tmp_path / 'heights_*.exr'),
                     '-o', output, '--spp', '1']) == 0, capsys.readouterr().err


def test_frame_field_is_chosen_by_id(scenes):
    two_fields = load_file(scenes['box'])
    assert worker.animated_field(two_fields, None).id() == 'terrain'
    with pytest.raises(ValueError, match="no height field with id 'sea'.*terrain"):
        worker.animated_field(two_fields, 'sea')
    with pytest.raises(ValueError, match='-o out.exr: every frame'):
        frame_path('out.exr', 0)


@pytest.mark.parametrize('pattern, count, frames', [
    ('f_{!s:.1}.exr', 11, (1, 10)),  # had been named a pattern without a frame's field
    ('out/{}/../f.exr', 2, (0, 1)),  # had been written to one file, each over the other
])
def test_frames_that_share_a_file_are_refused_before_rendering(scenes, tmp_path, pattern,
                                                               count, frames):
    pattern = str(tmp_path / pattern)
    assert len(set(map(str, frame_paths(pattern, count - 1)))) == count - 1
    with pytest.raises(ValueError, match=re.escape(
            f"-o {pattern}: frames {frames[0]} and {frames[1]} would both be written to "
            f"{pattern.format(frames[1])}; give the frame number a field that tells all "
            f"{count} frames apart")):
        render_frames(scenes['box'], waves, pattern, frames=count, report=quiet)
    assert not any(tmp_path.iterdir())


@pytest.mark.parametrize('scene, rendered', [
    ('box', '12 spp'),
    # Passes of 5, 5 and 2 spp asked, of 9, 9 and 4 rendered (squares of primes).
    ('orthogonal', r"22 spp \(12 asked, each pass's count rounded by the scene's sampler\)")])
def test_render_command_on_local_workers_writes_the_one_process_image(scenes, tmp_path, capsys,
                                                                      scene, rendered):
    arguments = ['render', str(scenes[scene]), '--spp', '12', '--pass-spp', '5']
    assert cli.main(arguments + ['-o', str(tmp_path / 'one.exr')]) == 0
    assert cli.main(arguments + ['-o', str(tmp_path / 'two.exr'), '--workers', '2']) == 0
    printed = capsys.readouterr().out
    assert re.search(rf'rendered {rendered} in 3 passes in', printed)
    # The workers counted are those that rendered a pass (Dask may give one worker all three).
    assert re.search(rf'rendered {rendered} in 3 passes on (1 Dask worker|2 Dask workers) in',
                     printed)
    one, two = (np.array(mi.Bitmap(str(tmp_path / name))) for name in ('one.exr', 'two.exr'))
    assert np.array_equal(one, two)
    assert not checkpoint_path(tmp_path / 'two.exr').exists()  # removed once written


@pytest.mark.parametrize('options, message', [
    (['--workers', '0'], 'argument --workers: must be at least 1, got 0'),
    (['--workers', '2', '--scheduler', 'tcp://127.0.0.1:1'], 'not allowed with argument'),
])
def test_bad_cluster_options_are_refused_by_name(scenes, options, message, capsys):
    with pytest.raises(SystemExit):
        cli.main(['render', str(scenes['box'])] + options)
    assert message in capsys.readouterr().err


@pytest.mark.parametrize('scene, options, message', [
    ('box', ['--scheduler', 'tcp://127.0.0.1:1', '--connect-timeout', '0.5'],
     '--scheduler tcp://127.0.0.1:1: no Dask scheduler answered within 0.5 s'),
    ('absent', ['--workers', '2'], 'absent.xml does not exist'),
    ('box', ['--resume'], '--resume continues a render on a Dask cluster'),
    ('broken', ['--workers', '1'], "'filename' missing_heights.exr is in none of the folders "
     "of Mitsuba's file resolver"),
    ('broken', ['--workers', '1'], '(raised on a Dask worker, which reads the scene file'),
])
def test_cluster_render_errors_name_their_cause(scenes, tmp_path, scene, options, message,
                                                capsys):
    path = scenes.get(scene, tmp_path / f'{scene}.xml')
    assert cli.main(['render', str(path), '-o', str(tmp_path / 'out.exr')] + options) == 1
    assert message in capsys.readouterr().err


def test_a_checkpoint_is_never_overwritten_without_resume(scenes, tmp_path, capsys):
    checkpoint_path(tmp_path / 'out.exr').write_bytes(b'')
    assert cli.main(['render', str(scenes['box']), '-o', str(tmp_path / 'out.exr'),
                     '--workers', '1']) == 1
    assert 'add --resume to continue it' in capsys.readouterr().err


def test_a_malformed_scene_file_is_refused_before_a_cluster_starts(tmp_path, monkeypatch,
                                                                  capsys):
    path = tmp_path / 'malformed.xml'
    path.write_text('<scene version="3.0.0"><shape type="heightfield">')
    monkeypatch.setattr(distributed, 'connect', lambda *_, **__: pytest.fail('cluster started'))
    heights = tmp_path / 'heights_0.exr'
    mi.Bitmap(waves(0)).write(str(heights))
    for command in (['render', str(path), '-o', str(tmp_path / 'out.exr')],
                    ['frames', str(path), '--heights', str(heights),
                     '-o', str(tmp_path / 'frame_{:03d}.png')]):
        assert cli.main(command + ['--workers', '1']) == 1
        assert (f"scene file {path} is not a Mitsuba scene XML file: not well-formed XML"
                in capsys.readouterr().err)
    with pytest.raises(Exception, match='not well-formed XML'):  # the library's way too
        distributed.render(None, path, 4, 4)


def test_a_second_render_into_the_same_output_is_refused(scenes, tmp_path, capsys):
    # It would share the first one's checkpoint: each saving its own passes over the other's.
    output = tmp_path / 'out.exr'
    with exclusive_lock(lock_path(output), busy='held'):
        assert cli.main(['render', str(scenes['box']), '-o', str(output), '--workers', '1']) == 1
    assert (f"another render is writing {output} (it holds {lock_path(output)}); wait for it "
            f"to end, or give another -o") in capsys.readouterr().err
    assert not output.exists() and not checkpoint_path(output).exists()


def test_ctrl_c_stops_a_cluster_render_quietly_and_keeps_its_passes(scenes, tmp_path):
    # The terminal sends SIGINT to the whole foreground group, workers included: they
    # ignore it (each printed a traceback), the client keeps the checkpoint and says so.
    output = tmp_path / 'out.exr'
    code, errors = interrupted_command(
        ['render', str(scenes['box']), '--workers', '2', '--spp', '2000', '--pass-spp', '1',
         '-o', str(output)], lambda *_: checkpoint_path(output).exists(), tmp_path)
    assert code == 130 and 'Traceback' not in errors
    assert errors.rstrip().endswith(f"mi-heightfield: interrupted; the passes done are kept in "
                                    f"{checkpoint_path(output)}: add --resume to continue")
    arguments = RenderArguments.of(*worker.scene_source(scenes['box']), 2000, 1)
    assert load(checkpoint_path(output), arguments).spp >= 1  # its passes, to resume from
    assert not lock_path(output).exists()


def test_ctrl_c_while_the_cluster_starts_stops_it_quietly(scenes, tmp_path):
    # Held back until the cluster is up (SIGINT had been ignored by the client while it
    # started, and the interrupt lost; let through, the half-started cluster's teardown
    # printed a page of tracebacks). The first children are Python's fork server and its
    # resource tracker, the next ones the workers it forks.
    output = tmp_path / 'out.exr'
    code, errors = interrupted_command(
        ['render', str(scenes['box']), '--workers', '2', '-o', str(output)],
        lambda _, pid: len(psutil.Process(pid).children(recursive=True)) >= 3, tmp_path)
    assert code == 130 and 'Traceback' not in errors
    assert errors.rstrip().endswith("mi-heightfield: interrupted; no pass was done")
    assert not checkpoint_path(output).exists() and not lock_path(output).exists()


def test_a_restarted_worker_ignores_ctrl_c_too():
    # Forked by the fork server, which started with SIGINT ignored, as every worker is; the
    # client keeps its own handling (a test run in the background has SIGINT ignored too).
    def ignores_sigint(pid):  # the process's mask of ignored signals, in hexadecimal
        ignored = Path(f'/proc/{pid}/status').read_text().split('SigIgn:')[1].split()[0]
        return bool(int(ignored, 16) & (1 << (signal.SIGINT - 1)))
    handling = signal.getsignal(signal.SIGINT)
    with distributed.connect(workers=1) as client:  # its own: one worker is killed
        assert signal.getsignal(signal.SIGINT) is handling
        (first,) = client.run(os.getpid).values()
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 60
        now = {}
        while time.monotonic() < deadline and set(now.values()) in (set(), {first}):
            now = client.run(os.getpid, on_error='ignore')  # without the one just killed
            time.sleep(0.2)
        assert now and first not in now.values()
        assert all(ignores_sigint(pid) for pid in now.values())


def test_a_lock_ends_with_its_holder_however_it_ends(tmp_path):
    lock = tmp_path / 'out.exr.lock'
    holder = subprocess.Popen(
        [sys.executable, '-c', f"from mi_heightfield.files import exclusive_lock\n"
                               f"with exclusive_lock({str(lock)!r}, busy=''):\n"
                               f"    print('held', flush=True); input()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline() == 'held\n'
    with pytest.raises(InUse, match='busy'):
        with exclusive_lock(lock, busy='busy'):
            pass
    holder.kill()  # no clean-up: the file stays, its lock goes with the process
    holder.wait()
    assert lock.exists()
    with exclusive_lock(lock, busy='busy'):
        with pytest.raises(InUse):  # one holder at a time, also within a process
            with exclusive_lock(lock, busy='busy'):
                pass
    assert not lock.exists()


def test_an_edited_scene_file_is_loaded_again(scenes, tmp_path):
    path = tmp_path / 'scene.xml'
    heights = str(scenes['box'].parent / 'terrain.exr')
    path.write_text(scenes['box'].read_text().replace('terrain.exr', heights))
    first = worker.scene(str(path), ())
    assert worker.scene(str(path), ()) is first
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))
    assert worker.scene(str(path), ()) is not first


def test_rendering_in_one_process_imports_no_dask(scenes, tmp_path):
    script = ("import sys; from mi_heightfield import cli; "
              f"code = cli.main(['render', {str(scenes['box'])!r}, '--spp', '2', "
              f"'-o', {str(tmp_path / 'out.png')!r}]); "
              "print(code, 'distributed' in sys.modules, 'dask' in sys.modules)")
    printed = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True,
                             check=True).stdout
    assert printed.split()[-3:] == ['0', 'False', 'False']


def test_benchmark_harness_measures_each_worker(client, scenes):
    """The distributed benchmark's per-worker costs are well-formed (not their values)."""
    from mi_heightfield.bench import distributed as bench
    path, defines = worker.scene_source(scenes['box'], {'resx': '24'})
    costs = bench.on_every_worker(client, bench.worker_costs, path, defines, 2)
    assert len(costs) == 2
    assert all(cost['load'] > 0 and cost['first'] > 0 and cost['steady'] > 0 for cost in costs)


def test_water_waves_start_from_the_scene_and_move():
    from mi_heightfield.bench import SCENES
    from mi_heightfield.bench.distributed import WaterWaves
    from mi_heightfield.heightmap import load_height_file
    waves, still = WaterWaves(), load_height_file(SCENES / 'waves.exr')
    np.testing.assert_allclose(waves(0), still, atol=1e-5)
    later = waves(24)  # one second on
    assert later.shape == still.shape and later.dtype == np.float32
    assert np.abs(later - still).mean() > 0.2 * np.abs(still - still.mean()).mean()


def test_results_are_released_as_they_are_fetched_and_few_tasks_queued(client):
    """A fetched result holds no memory on the cluster (a worker dying later would make
    Dask compute it again), and the cluster holds at most QUEUED_PER_THREAD tasks per
    worker thread: the others wait in the client (thousands of passes made every wait
    scan them all: 2000 passes of 1 spp took 56 s on 2 workers, now 16-18 s)."""
    def held():  # the tasks the client has on the cluster (released asynchronously)
        client.sync(asyncio.sleep, 0.05)
        return sum(str(name).startswith('abs-') for name in client.futures)

    most = distributed.QUEUED_PER_THREAD * sum(client.nthreads().values())
    fetched = []
    for key, value in distributed.map_unordered(client, abs, [(i, (-i,)) for i in range(24)]):
        fetched.append((key, value))
        assert held() <= min(most, 24 - len(fetched))  # this one released, one more sent
    assert sorted(fetched) == [(i, i) for i in range(24)] and held() == 0


class _FinishedFuture:
    """A finished task whose result cannot be fetched: ``error`` is what fetching raises."""
    status, key = 'finished', 'render_pass-0'

    def __init__(self, error):
        self.error = error

    def result(self, timeout):
        raise self.error


def test_a_lost_result_is_waited_for_and_a_lost_scheduler_named():
    assert distributed._result(_FinishedFuture(TimeoutError()), 1.0) is distributed._LOST
    with pytest.raises(distributed.SchedulerLost, match='the Dask scheduler was lost'):
        distributed._result(_FinishedFuture(CommClosedError('Stream is closed')), 1.0)


class SlowToSend:
    """A result whose worker takes 0.3 s to serialize it each time it is fetched, as a large
    image over a slow network does."""

    def __reduce__(self):
        time.sleep(0.3)
        return str, ('sent',)


def slow_to_send():
    return SlowToSend()


def test_a_result_slower_to_fetch_than_a_poll_is_fetched(client, monkeypatch):
    # Each fetch was given POLL_SECONDS and started again after it: a result that takes
    # longer to fetch (an image of 200 MB over gigabit Ethernet in 1 s) was never fetched,
    # and the render waited for it for ever.
    monkeypatch.setattr(distributed, 'POLL_SECONDS', 0.05)
    fetches = []
    result = distributed._result

    def counted(future, *timeout):
        fetches.append(timeout[0] if timeout else distributed.POLL_SECONDS)
        assert len(fetches) < 20, f"{len(fetches)} fetches of one result"
        return result(future, *timeout)

    monkeypatch.setattr(distributed, '_result', counted)
    assert list(distributed.map_unordered(client, slow_to_send, [(0, ())])) == [(0, 'sent')]
    assert fetches[0] == 0.05 and fetches[-1] > 0.3


def interrupted_render(client, scene, saved, spp=40, pass_spp=4):
    def interrupt_after_two(done, total, elapsed):
        if done >= 2:
            raise Interrupted
    with pytest.raises(Interrupted):
        distributed.render(client, scene, spp, pass_spp, checkpoint_file=saved,
                           report=interrupt_after_two)


def test_passes_weigh_the_spp_their_sampler_renders_resumed_too(client, scenes, tmp_path):
    """An orthogonal sampler renders 20 spp asked in passes of 6 as 9, 9, 9 and 4 (each
    count rounded up to the square of a prime). The workers say so with each pass, and the
    client, which never loads the scene, weighs it so, in the checkpoint and the resumed
    render too: the one-process image, of 31 spp. The passes had been weighed 6, 6, 6 and
    2, and the render counted as 20 spp."""
    saved = checkpoint_path(tmp_path / 'out.exr')
    interrupted_render(client, scenes['orthogonal'], saved, 20, 6)
    rendered = {0: 9, 1: 9, 2: 9, 3: 4}
    kept = load(saved, RenderArguments.of(str(scenes['orthogonal'].resolve()), (), 20, 6))
    assert kept.spp == sum(rendered[seed] for seed in kept.seeds)
    result = distributed.render(client, scenes['orthogonal'], 20, 6, checkpoint_file=saved,
                                resume=True, report=quiet)
    assert result.resumed == kept.seeds and result.spp == 31
    assert np.array_equal(np.array(result.image), one_process(scenes['orthogonal'], 20, 6))


def test_an_edited_scene_file_is_not_resumed(client, scenes, tmp_path):
    scene = tmp_path / 'scene.xml'
    scene.write_text(scenes['box'].read_text())
    (tmp_path / 'terrain.exr').write_bytes((scenes['box'].parent / 'terrain.exr').read_bytes())
    saved = tmp_path / 'out.exr.checkpoint.npz'
    interrupted_render(client, scene, saved)
    scene.write_text(scene.read_text().replace('value="0.5"', 'value="0.7"'))
    with pytest.raises(ValueError, match='as it was: the file has changed since'):
        distributed.render(client, scene, 40, 4, checkpoint_file=saved, resume=True)
    # A file the scene includes is part of it too.
    (tmp_path / 'light.xml').write_text('<scene version="3.0.0"><emitter type="constant">'
                                        '<rgb name="radiance" value="0.5"/></emitter></scene>')
    scene.write_text(scenes['box'].read_text().replace(
        '</scene>', '<include filename="light.xml"/></scene>'))
    saved.unlink()
    interrupted_render(client, scene, saved)
    (tmp_path / 'light.xml').write_text((tmp_path / 'light.xml').read_text().replace(
        'value="0.5"', 'value="2"'))
    with pytest.raises(ValueError, match='as it was: the file has changed since'):
        distributed.render(client, scene, 40, 4, checkpoint_file=saved, resume=True)


@pytest.mark.parametrize('damage', ['truncated', 'text', 'empty', 'no sum'])
def test_a_damaged_checkpoint_is_named(client, scenes, tmp_path, damage):
    saved = tmp_path / 'out.exr.checkpoint.npz'
    collector = PassCollector(RenderArguments.of(str(scenes['box'].resolve()), (), 40, 4))
    for seed in (0, 1):  # two passes in the sum
        collector.add(seed, np.full((36, 48, 3), seed, np.float32), 4)
    save(collector, saved)
    whole = saved.read_bytes()
    if damage == 'no sum':
        with np.load(saved) as arrays:
            kept = {name: arrays[name] for name in arrays.files if name != 'total'}
        np.savez(saved, **kept)
    else:
        saved.write_bytes({'truncated': whole[:len(whole) // 2], 'text': b'hello',
                           'empty': b''}[damage])
    with pytest.raises(ValueError, match=rf'cannot read {saved}: .*; remove it to start again'):
        distributed.render(client, scenes['box'], 40, 4, checkpoint_file=saved, resume=True)


def test_a_checkpoint_of_passes_weighed_by_the_spp_asked_is_refused(scenes, tmp_path):
    """An earlier version's checkpoint summed its passes weighed by the spp asked of them
    (``summed_spp``) and kept no count of what each rendered: resumed, its passes would be
    weighed otherwise than the new ones."""
    arguments = RenderArguments.of(str(scenes['box'].resolve()), (), 40, 4)
    collector = PassCollector(arguments)
    collector.add(0, np.zeros((36, 48, 3), np.float32), 4)
    saved = tmp_path / 'out.exr.checkpoint.npz'
    save(collector, saved)
    with np.load(saved) as arrays:
        kept = {name: arrays[name] for name in arrays.files}
    header = json.loads(str(kept.pop('header')))
    del header['rendered_spp']
    np.savez(saved, header=np.array(json.dumps({**header, 'summed_spp': 4})), **kept)
    with pytest.raises(ValueError, match=rf'the checkpoint {saved} was written by an earlier '
                                         rf'mi-heightfield, which weighted each pass by the '
                                         rf'samples asked .*; remove it'):
        load(saved, arguments)


def test_a_worker_of_several_threads_renders_the_one_process_image(scenes):
    # Plain 'dask worker' starts a thread per core; two passes at once in one scene had
    # given another image in every run.
    with dask_distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=True,
                                       dashboard_address=':0') as cluster, \
            dask_distributed.Client(cluster) as threads:
        assert list(threads.nthreads().values()) == [2]
        result = distributed.render(threads, scenes['box'], 16, 2, report=quiet)
    assert np.array_equal(np.array(result.image), np.array(one_process(scenes['box'], 16, 2)))


def test_a_scene_edited_after_its_render_started_is_refused(scenes, tmp_path):
    path = tmp_path / 'scene.xml'
    path.write_text(scenes['box'].read_text().replace(
        'terrain.exr', str(scenes['box'].parent / 'terrain.exr')))
    source = worker.scene_source(path)
    digest = scene_digest(*source)
    worker.render_pass(*source, digest, 0, 1)
    path.write_text(path.read_text().replace('<scene version="3.0.0">',
                                             '<scene version="3.0.0"><!-- edited -->'))
    with pytest.raises(worker.SceneChanged, match=f'scene file {path}, or a file it includes, '
                                                  f'was edited after the render started'):
        worker.render_pass(*source, digest, 1, 1)
    worker.render_pass(*source, scene_digest(*source), 1, 1)  # a render started now


def test_a_cluster_render_makes_its_output_folder(scenes, tmp_path):
    output = tmp_path / 'new' / 'sub' / 'out.exr'
    assert cli.main(['render', str(scenes['box']), '--spp', '2', '--pass-spp', '1',
                     '-o', str(output), '--workers', '1']) == 0
    assert output.exists()


def test_a_cluster_render_that_fails_leaves_no_folder_it_made(scenes, tmp_path):
    # The folder made for the output's lock had stayed behind, empty.
    (tmp_path / 'kept').mkdir()
    output = tmp_path / 'kept' / 'new' / 'sub' / 'out.exr'
    assert cli.main(['render', str(scenes['box']), '-o', str(output), '--scheduler',
                     'tcp://127.0.0.1:1', '--connect-timeout', '1']) == 1
    assert not (tmp_path / 'kept' / 'new').exists() and (tmp_path / 'kept').is_dir()


def test_an_address_that_answers_another_protocol_times_out(tmp_path):
    # A scheduler's HTTP dashboard, say: Dask's timeout covers the connection, not the
    # handshake, and the command had waited without end.
    import http.server
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(('127.0.0.1', 0), Quiet)
    server.daemon_threads = True  # its handler waits for a request line Dask never sends
    serving = threading.Thread(target=server.serve_forever, daemon=True)
    serving.start()
    address = f'tcp://127.0.0.1:{server.server_address[1]}'
    start = time.monotonic()
    try:
        with pytest.raises(ConnectionError, match=f'--scheduler {address}: no Dask scheduler '
                                                  f'answered within 1 s.*not as a Dask'):
            with distributed.connect(scheduler=address, connect_timeout=1.0):
                pass
    finally:
        server.shutdown()
    assert time.monotonic() - start < 10
    for malformed in ('http://127.0.0.1:8787', 'foo', 'tcp://127.0.0.1'):  # no port: not slow
        with pytest.raises(ConnectionError, match=f'--scheduler {malformed}: not a Dask '
                                                  f'scheduler.s address.*give tcp://'):
            with distributed.connect(scheduler=malformed, connect_timeout=5.0):
                pass


def test_errors_unrelated_to_files_get_no_note_about_them(client, scenes, tmp_path):
    with pytest.raises(ValueError, match="has no height field with id 'sea'") as failure:
        render_frames(scenes['box'], waves, str(tmp_path / 'f{:02d}.exr'), frames=1, spp=1,
                      pass_spp=1, field='sea', client=client, report=quiet)
    assert not getattr(failure.value, '__notes__', [])


def test_a_cluster_render_logs_the_integrator_switch_once(scenes, tmp_path):
    # The client's check, its render and every worker's load had each logged it.
    path = tmp_path / 'path.xml'
    path.write_text(scenes['box'].read_text().replace('type="hf_path"', 'type="path"').replace(
        'terrain.exr', str(scenes['box'].parent / 'terrain.exr')))
    result = subprocess.run([sys.executable, '-m', 'mi_heightfield.cli', 'render', str(path),
                             '--workers', '2', '--spp', '2', '--pass-spp', '1',
                             '-o', str(tmp_path / 'out.exr')], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert (result.stdout + result.stderr).count("which Mitsuba's 'path' integrator cannot "
                                                 "see") == 1


def started(arguments, pattern):
    """The process of ``arguments`` (in a session of its own) and the match of ``pattern``
    in the first line of its standard error that has one."""
    process = subprocess.Popen(arguments, stderr=subprocess.PIPE, text=True,
                               start_new_session=True)
    for line in process.stderr:
        match = re.search(pattern, line)
        if match:
            return process, match
    raise AssertionError(f"{arguments[0]} ended: {process.wait()}")


def dask_processes():
    """A ``dask scheduler`` process, a ``dask worker`` process of one thread registered
    with it, and the scheduler's address."""
    dask = str(Path(sys.executable).with_name('dask'))
    scheduler, match = started([dask, 'scheduler', '--host', '127.0.0.1', '--port', '0',
                                '--dashboard-address', ':0'], r'Scheduler at:\s+(tcp://\S+)')
    address = match.group(1)
    worker_process, _ = started([dask, 'worker', address, '--nthreads', '1'],
                                r'Registered to|Starting established connection')
    return scheduler, worker_process, address


def end_dask_processes(scheduler, worker_process):
    for process in (scheduler, worker_process):
        if process.poll() is None:
            process.kill()
    with contextlib.suppress(ProcessLookupError):  # the nanny's worker process too
        os.killpg(worker_process.pid, signal.SIGKILL)


def test_a_scheduler_killed_mid_render_is_named_with_the_work_left(scenes, tmp_path):
    # The scheduler's calls (the threads counted) had failed with the socket's own error,
    # "Connection reset by peer", saying nothing of the checkpoint.
    scheduler, worker_process, address = dask_processes()
    output = tmp_path / 'out.exr'
    render = subprocess.Popen([sys.executable, '-m', 'mi_heightfield.cli', 'render',
                               str(scenes['box']), '--scheduler', address, '--spp', '4000',
                               '--pass-spp', '1', '-o', str(output)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not checkpoint_path(output).exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        scheduler.kill()
        errors = render.communicate(timeout=120)[1]
    finally:
        if render.poll() is None:
            render.kill()
        end_dask_processes(scheduler, worker_process)
    assert render.returncode == 1
    assert re.search(r"mi-heightfield: the Dask scheduler was lost \(.*\); \d+ of 4000 tasks "
                     r"not done; the passes done are kept in .*out\.exr\.checkpoint\.npz: add "
                     r"--resume to continue once the cluster is back", errors), errors


@contextlib.contextmanager
def scheduler_to_stop(monkeypatch):
    """``(client, scheduler process)`` of a real scheduler and worker, whose scheduler the
    block may stop (SIGSTOP); calls to it are given 2 s, and a watchdog kills it after 60."""
    monkeypatch.setattr(distributed, 'SCHEDULER_SECONDS', 2)
    scheduler, worker_process, address = dask_processes()
    watchdog = threading.Timer(60, scheduler.kill)
    try:
        with distributed.connect(scheduler=address, connect_timeout=30) as client:
            watchdog.start()
            yield client, scheduler
    finally:
        watchdog.cancel()
        end_dask_processes(scheduler, worker_process)


def test_a_scheduler_that_stops_answering_is_named_lost(monkeypatch):
    # A stopped scheduler (Ctrl-Z in its terminal) keeps its connections open: the count of
    # the workers' threads after each result had waited for its answer for ever. (Killed
    # after 60 s, it would be named lost in other words.)
    with scheduler_to_stop(monkeypatch) as (client, scheduler):
        with pytest.raises(distributed.SchedulerLost, match=r"the Dask scheduler has not "
                                                             r"answered for 2 s; \d+ of 50 "
                                                             r"tasks not done"):
            tasks = [(index, (0.05,)) for index in range(50)]
            for done, _ in enumerate(distributed.map_unordered(client, time.sleep, tasks)):
                if done == 1:
                    scheduler.send_signal(signal.SIGSTOP)


def test_a_resumed_renders_variant_check_names_a_stopped_scheduler_lost(monkeypatch):
    # A resumed render asks its workers their variant first; with the scheduler stopped
    # that call had waited for ever.
    with scheduler_to_stop(monkeypatch) as (client, scheduler):
        assert set(distributed._answer(client.run, worker.variant).values()) == {mi.variant()}
        scheduler.send_signal(signal.SIGSTOP)
        start = time.perf_counter()
        with pytest.raises(distributed.SchedulerLost, match="has not answered for 2 s"):
            distributed._answer(client.run, worker.variant)
        assert time.perf_counter() - start < 30


def test_height_files_are_frames_in_natural_order(tmp_path):
    # Frame numbers without leading zeros: plain sorting had made f_10 the second frame.
    for name in ('f_10.exr', 'f_2.exr', 'f_1.exr', 'f_0.exr', 'f_11.exr'):
        (tmp_path / name).write_bytes(b'')
    assert [Path(file).name for file in height_files(tmp_path / 'f_*.exr')] == [
        'f_0.exr', 'f_1.exr', 'f_2.exr', 'f_10.exr', 'f_11.exr']
    with pytest.raises(FileNotFoundError, match=r"--heights .*g_\*\.exr: no file matches"):
        height_files(tmp_path / 'g_*.exr')


def test_a_define_naming_a_file_from_the_clients_folder_reaches_every_worker(client,
                                                                             tmp_path):
    # -D heights=maps/terrain.exr, found from the folder the client runs in: the workers,
    # started elsewhere, had looked for it in theirs (the file is not beside the scene).
    scene = tmp_path / 'scenes' / 'relative.xml'
    scene.parent.mkdir()
    scene.write_text(terrain_scene_xml(rfilter='box', heights='$heights'))
    maps = tmp_path / 'work' / 'maps'
    maps.mkdir(parents=True)
    mi.Bitmap(fbm(33, 41, seed=1)).write(str(maps / 'terrain.exr'))
    saved = mi.FileResolver(mi.file_resolver())
    mi.file_resolver().prepend(str(maps.parent))  # this process's folder, not the workers'
    try:
        path, defines = worker.scene_source(scene, {'heights': 'maps/terrain.exr',
                                                    'resx': '32'})
        assert dict(defines) == {'heights': str(maps / 'terrain.exr'), 'resx': '32'}
        result = distributed.render(client, scene, 8, 4, {'heights': 'maps/terrain.exr'},
                                    report=quiet)
        expected = one_process(scene, 8, 4, heights='maps/terrain.exr')
    finally:
        mi.set_file_resolver(saved)
    assert np.array_equal(np.array(result.image), expected)
