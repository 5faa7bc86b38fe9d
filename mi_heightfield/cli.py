"""Command line: ``mi-heightfield render`` (scene files, in this process or on a Dask
cluster), ``frames`` (frame sequences of a dynamic field), ``validate`` (a scene's height
fields against their meshes) and ``trace`` (a quick preview)."""

import argparse
import math
import os
import re
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

#: Samples per pixel of a cluster render without ``--spp`` (the client does not load the
#: scene, so it cannot read the scene's own sample count).
CLUSTER_SPP = 64


def _ground(path):
    """The :class:`~mi_heightfield.geotiff.GeoReference` of the file ``path``, a GeoTIFF or
    an SRTM tile, or of the tiles a pattern ``path`` names; None for another file, or one
    that cannot be placed on its ground (which says why on standard error)."""
    from .geotiff import GEOREFERENCED_SUFFIXES, GeoReferenceError
    from .mosaic import ground_of, is_pattern
    if is_pattern(path):
        return ground_of(path)
    if not path.lower().endswith(GEOREFERENCED_SUFFIXES):
        return None
    try:
        return ground_of(path)
    except GeoReferenceError as error:  # readable, but not placed on a ground
        print(f"mi-heightfield: {error}; previewing it over [-1, 1]^2", file=sys.stderr)
        return None


def _field_dict(args):
    """The ``heightfield`` dict for ``--input`` (a file, or ``dem`` for the sample DEM)."""
    from . import tensor
    from .files import file_problem
    from .mosaic import is_pattern
    from .terrain import jacksboro_dem, jacksboro_extent
    import mitsuba as mi
    params = {'type': 'heightfield', 'leaf': args.leaf, 'nodata_fill': args.nodata_fill}
    if args.nodata is not None:
        params['nodata'] = args.nodata
    if args.channel is not None:
        params['channel'] = args.channel
    if args.input == 'dem':
        _refuse_file_options(args)
        # x spans 2 object units over the DEM's east-west extent; heights in metres.
        east_west, north_south = jacksboro_extent()
        params['data'] = tensor(jacksboro_dem())
        params['scale'] = 2.0 / east_west * args.exaggeration
        params['to_world'] = mi.ScalarTransform4f().scale([1, north_south / east_west, 1])
    else:
        problem = None if is_pattern(args.input) else file_problem(args.input)
        if problem:  # the shape's words would speak of a scene file
            raise ValueError(f"--input {problem}")
        ground = _ground(args.input)  # tiles of a pattern: one field on their ground
        params['filename'] = args.input
        params['georeference'] = ground is not None
        # A georeferenced file's true relief: its heights' unit over its ground's
        true_relief = (ground and ground.true_relief_scale) or 1.0
        params['scale'] = (true_relief if args.scale is None else args.scale) * \
            args.exaggeration
    return params


def _refuse_file_options(args):
    """Refuse the options of a height map file given for the sample DEM, whose heights are
    metres of one grid (``--scale`` had been ignored, ``--channel`` refused in the shape's
    words)."""
    for option, value in (('--scale', args.scale), ('--channel', args.channel)):
        if value is not None:
            raise ValueError(f"{option} is for a height map file (--input FILE), not the "
                             f"sample DEM, whose heights are metres (change its relief with "
                             f"--exaggeration)")


#: The relief, times the exaggeration, that ``trace`` gives a height map of no known units
#: (an image's 0..255 or 0..65535) without ``--scale``: a tenth of the field's half-width.
AUTO_RELIEF = 0.1


def _auto_scale(shape, args, georeferenced):
    """Give ``shape`` (of a height map without units: not georeferenced, no ``--scale``)
    a relief of ``AUTO_RELIEF`` times the exaggeration, so that its preview shows it rather
    than a field of needles; returns the scale chosen, or ``None`` where none is."""
    import mitsuba as mi
    lo, hi = shape.mipmap.height_range
    if args.input == 'dem' or args.scale is not None or georeferenced or hi <= lo:
        return None
    scale = AUTO_RELIEF / (hi - lo) * args.exaggeration
    params = mi.traverse(shape)
    params['scale'] = mi.Float(scale)
    params.update()
    return scale


def trace_command(args):
    import mitsuba as mi
    from . import runtime
    from .preview import perspective_sensor, render_preview, write_png
    _check_output(args.output, f'-o {args.output}', ('.png',))  # an 8-bit sRGB preview
    start = time.perf_counter()
    params = _field_dict(args)
    try:
        shape = mi.load_dict(params)
    except Exception as error:  # the shape's advice names its parameters: say the options
        if re.search(r"\bnodata|\bchannel=", str(error)):
            error.add_note("on this command line: --nodata VALUE, --nodata-fill "
                           "min|nearest|keep, --channel NAME")
        raise
    scale = _auto_scale(shape, args, params.get('georeference', False))
    loaded = time.perf_counter() - start
    box = shape.exact_bbox()
    centre, extent = box.center(), max(box.extents())
    sensor = perspective_sensor(centre + mi.ScalarVector3f(0.75, -0.95, 0.55) * extent, centre,
                                args.width, args.width * 3 // 4, fov=40)
    preview = render_preview(shape, sensor)
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    write_png(output, preview.image)
    rays = preview.depth.size
    hit = np.isfinite(preview.depth)
    print(f"{shape}\nvariant {runtime.VARIANT}; loaded and built in {loaded * 1e3:.1f} ms")
    if scale is not None:
        print(f"heights of no known unit scaled by {scale:.4g} (a relief of "
              f"{AUTO_RELIEF * args.exaggeration:g} of the half-width); give --scale for another")
    if shape.ground is not None:  # where the preview lies, and in which units
        (east, north), ground = shape.ground.size, shape.ground
        heights = ground.height_units or "a unit the file does not name"
        print(f"on its ground: {east:.6g} x {north:.6g} {ground.units} in {ground.crs}, "
              f"heights in {heights}")
    print(f"{rays} primary rays in {preview.trace_seconds * 1e3:.1f} ms "
          f"({rays / preview.trace_seconds / 1e6:.2f} Mrays/s), {hit.mean():.1%} hit; "
          f"iterations per ray mean {preview.iterations.mean():.1f}, "
          f"max {preview.iterations.max()}")
    print(f"wrote {output}")


def _variables(pairs):
    """``-D name=value`` pairs as keyword arguments for the scene's ``<default>`` values."""
    result = {}
    for pair in pairs:
        name, sep, value = pair.partition('=')
        if not sep or not name:
            raise ValueError(f"-D expects name=value, got '{pair}'")
        result[name] = value
    return result


def _check_output(path, option, suffixes=()):
    """Refuse the output file ``path`` (given as ``option``) before the work that ends by
    writing it: a suffix not among ``suffixes`` (any if empty), or a folder that cannot be
    made or written in (missing folders are made when the file is written)."""
    path = Path(path).absolute()
    if suffixes and path.suffix.lower() not in suffixes:
        kind = f"a '{path.suffix}' file" if path.suffix else 'a file without a suffix'
        raise ValueError(f"{option}: cannot write {kind}; name it "
                         f"{' or '.join(f'*{suffix}' for suffix in suffixes)}")
    if path.is_dir():
        raise ValueError(f"{option}: {path} is a folder; name a file in it")
    folder = next(folder for folder in path.parents if folder.exists())
    if not folder.is_dir():
        raise ValueError(f"{option}: {folder} is a file, not a folder; choose another path")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise ValueError(f"{option}: the folder {folder} is not writable; choose another")


def _check_colour_output(output, scene, variables):
    """Refuse a PNG ``output`` (``-o``) of the scene file ``scene`` whose integrator
    renders AOV channels alone (:func:`~mi_heightfield.loading.renders_colours`): an
    8-bit sRGB picture of a depth or a normal would be clipped to [0, 1], before the
    render rather than after it."""
    from .loading import renders_colours
    if Path(output).suffix.lower() == '.png' and not renders_colours(scene, variables):
        raise ValueError(f"-o {output}: the scene's integrator renders AOV channels (depths, "
                         f"normals, ...), not colours for an 8-bit sRGB PNG; name an .exr, "
                         f"which keeps every channel by name")


def _sample_count(scene, path, spp):
    """``spp``, or if it is None the sample count of the sampler of ``scene``'s first
    sensor, the one rendered; refuses a scene that cannot render, naming the fix (Mitsuba's
    and Dr.Jit's messages name neither the file nor the option)."""
    if scene.integrator() is None:  # a scene without height fields, loaded as it is
        raise ValueError(f"{path} has no <integrator>; add one, e.g. "
                         f"<integrator type=\"path\"/>")
    sensors = scene.sensors()
    if not sensors:
        raise ValueError(f"{path} has no <sensor> to render from; add one")
    width, height = sensors[0].film().crop_size()
    if width < 1 or height < 1:
        raise ValueError(f"{path}: its film renders {width} x {height} pixels; give it a "
                         f"width and a height of at least 1 (-D for a <default>)")
    if spp is not None:
        return spp
    count = sensors[0].sampler().sample_count()
    if count < 1:
        raise ValueError(f"{path}: its sampler's sample_count is {count}; give --spp or a "
                         f"sample_count of at least 1")
    return count


def render_command(args):
    from .images import IMAGE_SUFFIXES, write_image
    _check_output(args.output, f'-o {args.output}', IMAGE_SUFFIXES)
    preview = Path(args.output).with_suffix('.png')  # written beside an RGB .exr
    if preview != Path(args.output) and preview.is_dir():
        raise ValueError(f"-o {args.output}: {preview} (its PNG preview) is a folder; "
                         f"choose another name")
    _check_colour_output(args.output, args.scene, _variables(args.define))
    if args.workers is not None or args.scheduler is not None:
        return cluster_render_command(args)
    if args.resume:
        raise ValueError("--resume continues a render on a Dask cluster (--workers or "
                         "--scheduler), the only renders that keep a checkpoint")
    import drjit as dr
    from .loading import load_file
    from .progress import render_in_passes
    start = time.perf_counter()
    scene = load_file(args.scene, **_variables(args.define))
    loaded = time.perf_counter() - start
    spp = _sample_count(scene, args.scene, args.spp)
    image, timings = render_in_passes(scene, spp, args.pass_spp)
    written = write_image(args.output, np.array(image), scene.integrator().aov_names())
    dr.sync_thread()
    total = time.perf_counter() - start
    print(f"{args.scene}: loaded (with every mipmap) in {loaded:.2f} s, rendered "
          f"{_spp_rendered(timings.spp, spp)} in {_count_of(timings.passes, 'pass')} in "
          f"{timings.render:.2f} s (first pass, with kernel compilation: "
          f"{timings.first_pass:.2f} s), total {total:.2f} s")
    print(f"wrote {' and '.join(map(str, written))}")


@contextmanager
def _cluster(args):
    """The Dask client of ``--workers`` or ``--scheduler`` (None without either: this
    process renders, and ``distributed`` is not imported)."""
    if args.workers is None and args.scheduler is None:
        yield None
        return
    from .distributed import connect
    with connect(args.workers, args.scheduler, args.connect_timeout) as client:
        yield client


def cluster_render_command(args):
    """``render`` with ``--workers`` or ``--scheduler``: the passes on a Dask cluster, a
    checkpoint beside the output until the image is written."""
    from .checkpoint import lock_path
    from .files import exclusive_lock, folder_for
    from .loading import readable_scene_file, switches_unlogged
    with switches_unlogged():  # the render logs it, once
        readable_scene_file(args.scene, _variables(args.define))
    lock = lock_path(args.output)
    # The output's folder, made for the lock, is removed again if the render leaves it empty.
    with folder_for(lock), exclusive_lock(lock, busy=f"another render is writing "
                                                     f"{args.output} (it holds {lock}); wait "
                                                     f"for it to end, or give another -o"):
        return _cluster_render(args)


def _cluster_render(args):
    """:func:`cluster_render_command` once it holds the output's lock."""
    from .checkpoint import checkpoint_path
    from .distributed import ClusterLost, render
    from .images import write_image
    spp = CLUSTER_SPP if args.spp is None else args.spp
    saved = checkpoint_path(args.output)
    if saved.exists() and not args.resume:
        raise FileExistsError(f"{saved} holds the passes of an interrupted render: add "
                              f"--resume to continue it, or remove it to start again")
    start = time.perf_counter()
    try:
        with _cluster(args) as client:
            result = render(client, args.scene, spp, args.pass_spp,
                            _variables(args.define), saved, args.resume)
    except KeyboardInterrupt:
        print(f"mi-heightfield: interrupted; {_kept(saved)}", file=sys.stderr)
        return 130
    except ClusterLost as error:
        print(f"mi-heightfield: {error}; {_kept(saved, ' once the cluster is back')}",
              file=sys.stderr)
        return 1
    written = write_image(args.output, np.array(result.image), result.channels)
    saved.unlink(missing_ok=True)
    resumed = f", {len(result.resumed)} resumed from {saved}" if result.resumed else ''
    # The workers that rendered, counted by process: a cluster's workers may come and go.
    workers = len(set(result.rendered.values()))
    print(f"{args.scene}: rendered {_spp_rendered(result.spp, spp)} in "
          f"{_count_of(len(result.rendered), 'pass')} on {_count_of(workers, 'Dask worker')} "
          f"in {result.seconds:.2f} s{resumed}, total {time.perf_counter() - start:.2f} s "
          f"(with {_cluster_setup(args)})")
    print(f"wrote {' and '.join(map(str, written))}")


def _cluster_setup(args):
    """What a cluster render's total time includes besides its passes: starting a local
    cluster (``--workers``), or connecting to a running one (``--scheduler``)."""
    return "the cluster's start-up" if args.scheduler is None else "connecting to the cluster"


def _spp_rendered(rendered, asked):
    """The samples per pixel ``rendered`` of the ``asked`` ones, which a sampler that
    rounds each pass's count up (orthogonal, stratified, ...) makes more."""
    if rendered == asked:
        return f"{rendered} spp"
    return f"{rendered} spp ({asked} asked, each pass's count rounded by the scene's sampler)"


def _count_of(count, thing):
    """``count`` things, in the singular for one (``pass`` takes ``es``)."""
    plural = thing + ('es' if thing.endswith('s') else 's')
    return f"{count} {thing if count == 1 else plural}"


def _kept(saved, when=''):
    """What an interrupted cluster render kept: the checkpoint ``saved``, if a pass was done."""
    if saved.exists():
        return f"the passes done are kept in {saved}: add --resume to continue{when}"
    return "no pass was done"


def _is_cluster_lost(error):
    """Whether ``error`` is a lost Dask cluster's (:class:`~mi_heightfield.distributed.
    ClusterLost`), told without importing Dask where no cluster was used."""
    distributed = sys.modules.get('mi_heightfield.distributed')
    return distributed is not None and isinstance(error, distributed.ClusterLost)


def frames_command(args):
    from .checkpoint import lock_path
    from .files import exclusive_lock, folder_for
    from .frames import frame_path, frame_paths, height_files, render_frames
    from .images import IMAGE_SUFFIXES
    from .loading import readable_scene_file, switches_unlogged
    with switches_unlogged():  # the render logs it, once
        readable_scene_file(args.scene, _variables(args.define))
    _check_output(frame_path(args.output, 0), f'-o {args.output}', IMAGE_SUFFIXES)
    _check_colour_output(args.output, args.scene, _variables(args.define))
    heights = height_files(args.heights)
    paths = frame_paths(args.output, len(heights))
    kept = sum(path.exists() for path in paths) if args.resume else 0
    start = time.perf_counter()
    lock = lock_path(paths[0])
    try:
        # One sequence into a pattern at a time: two would render the same frames twice and
        # write each file twice, as the render into one file's lock prevents.
        with folder_for(lock), exclusive_lock(lock, busy=f"another frames command is writing "
                                                         f"{args.output} (it holds {lock}); "
                                                         f"wait for it to end, or give "
                                                         f"another -o"), \
                _cluster(args) as client:
            paths = render_frames(args.scene, heights, args.output, spp=args.spp,
                                  pass_spp=args.pass_spp, field=args.field,
                                  defines=_variables(args.define), client=client,
                                  resume=args.resume)
    except (KeyboardInterrupt, RuntimeError) as error:  # a frame's mi.render: a RuntimeError
        if not _interrupted(error):
            raise
        print("mi-heightfield: interrupted; the frame files written are complete: add "
              "--resume to render only the others", file=sys.stderr)
        return 130
    except ConnectionError as error:
        if not _is_cluster_lost(error):
            raise
        print(f"mi-heightfield: {error}; the frame files written are complete: add --resume "
              f"to render only the others once the cluster is back", file=sys.stderr)
        return 1
    rendered = f", {len(paths) - kept} rendered" if kept else ''
    resumed = f", {kept} kept from before (--resume)" if kept else ''
    print(f"{args.scene}: {_count_of(len(paths), 'frame')} of {args.spp} spp{rendered} in "
          f"{time.perf_counter() - start:.2f} s{resumed}: {paths[0]} .. {paths[-1]}")


def validate_command(args):
    from .validate import validate
    if args.report:
        _check_output(args.report, f'--report {args.report}')
    report = validate(args.scene, _variables(args.define), width=args.width or None,
                      passes=args.passes, spp=args.spp, subdivision=args.subdivision,
                      perturb=args.perturb, log=lambda line: print(line, file=sys.stderr))
    text = report.markdown()
    print(text, end='')
    if args.report:
        Path(args.report).parent.mkdir(parents=True, exist_ok=True)
        Path(args.report).write_text(text)
        print(f"wrote {args.report}")
    return 0 if report.passed else 1


def _scene_arguments(parser):
    parser.add_argument('scene', help='scene XML file')
    parser.add_argument('-D', '--define', action='append', default=[], metavar='NAME=VALUE',
                        help="set a scene <default> value, e.g. -D resx=320")


def _checked(convert, accept, requirement):
    """An argparse type: ``convert(text)``, refused with a message saying it must be
    ``requirement`` unless ``accept`` takes it."""
    def checked(text):
        value = convert(text)
        if not accept(value):
            raise argparse.ArgumentTypeError(f"must be {requirement}, got {text}")
        return value
    checked.__name__ = convert.__name__  # argparse: "invalid int value: 'x'"
    return checked


_count = _checked(int, lambda count: count >= 1, 'at least 1')
_passes = _checked(int, lambda count: count >= 2, "at least 2 (their spread is the noise)")
_seconds = _checked(float, lambda seconds: math.isfinite(seconds) and seconds > 0,
                    'a finite number of seconds above 0')
_factor = _checked(float, lambda factor: math.isfinite(factor) and factor != 0,
                   'finite and non-zero (0 would flatten the relief)')
_image_width = _checked(int, lambda width: width >= 2, 'at least 2')  # a 2 x 1 film or more
_film_width = _checked(int, lambda width: width >= 0, "0 (the scene's own size) or more")
_perturbation = _checked(float, lambda e: math.isfinite(e) and e != -1,
                         'finite and not -1 (a factor 1 + E of 0 would flatten the fields)')


def _sample_arguments(parser, spp, default):
    parser.add_argument('--spp', type=_count, default=spp,
                        help=f'samples per pixel (default: {default})')
    parser.add_argument('--pass-spp', type=_count, default=16,
                        help='samples per pixel in each pass (default 16)')


def _cluster_arguments(parser, resume):
    where = parser.add_mutually_exclusive_group()
    where.add_argument('--workers', type=_count, metavar='N',
                       help='render on a new local Dask cluster of N worker processes')
    where.add_argument('--scheduler', metavar='ADDRESS',
                       help='render on the running Dask cluster of this scheduler, e.g. '
                            'tcp://10.0.0.1:8786 (every worker must see the scene files at '
                            'the same paths)')
    parser.add_argument('--connect-timeout', type=_seconds, default=10.0, metavar='SECONDS',
                        help='how long to wait for the scheduler and a first worker '
                             '(default 10)')
    parser.add_argument('--resume', action='store_true', help=resume)


def main(argv=None):
    # No abbreviations: --nodata must not be taken for --nodata-fill.
    parser = argparse.ArgumentParser(prog='mi-heightfield', description=__doc__,
                                     allow_abbrev=False)
    commands = parser.add_subparsers(dest='command', required=True)
    trace = commands.add_parser('trace', allow_abbrev=False,
                                help='trace a height field from an oblique camera and write '
                                     'a shaded PNG')
    trace.add_argument('--input', default='dem',
                       help="height map file (EXR, PNG, PFM, NPY, GeoTIFF or SRTM .hgt: "
                            "placed on its ground, true relief times the exaggeration), a "
                            "quoted glob pattern of tiles of one DEM ('tiles/*.tif', "
                            "'srtm/*.hgt': one field), "
                            "or 'dem' for matplotlib's sample DEM (default)")
    trace.add_argument('--scale', type=_factor,
                       help="height scale for a file (default: a georeferenced file's true "
                            "relief, by its heights' unit and its ground's; "
                            "other files a relief of a tenth of the field's half-width, "
                            "times the exaggeration)")
    trace.add_argument('--channel', help="the channel of a file of several (e.g. G, or a "
                                         "GeoTIFF's band number)")
    trace.add_argument('--nodata', type=float, metavar='VALUE',
                       help="the samples that are missing (beside the file's own no-data "
                            "tag, NaN and Inf)")
    trace.add_argument('--nodata-fill', default='error',
                       choices=['error', 'min', 'nearest', 'keep'],
                       help="missing samples (NaN, a no-data tag or sentinel): refuse them "
                            "(default), fill them with the lowest or the nearest valid "
                            "height, or keep sentinels as real heights")
    trace.add_argument('--exaggeration', type=_factor, default=3.0,
                       help='vertical exaggeration (default 3)')
    trace.add_argument('--leaf', default='bilinear', choices=['bilinear', 'triangles', 'search'])
    trace.add_argument('--width', type=_image_width, default=800,
                       help='image width in pixels (the height is 3/4 of it; at least 2)')
    trace.add_argument('-o', '--output', default='figures/dem_preview.png')
    render = commands.add_parser('render', allow_abbrev=False,
                                 help='render a Mitsuba scene file with height fields '
                                      '(built-in integrators are switched to hf_path / '
                                      'hf_volpath / hf_aov)')
    _scene_arguments(render)
    render.add_argument('-o', '--output', default='render.exr',
                        help='output image: .exr (also writes a .png beside it) or .png')
    _sample_arguments(render, None, f"the scene's sampler's sample_count; {CLUSTER_SPP} with "
                                    f"--workers or --scheduler, whose client does not load "
                                    f"the scene")
    _cluster_arguments(render, resume='continue from the checkpoint that a cluster render '
                                      'keeps beside the output (OUTPUT.checkpoint.npz)')
    frames = commands.add_parser('frames', allow_abbrev=False,
                                 help='render a frame sequence of a dynamic field: one height '
                                      'map file per frame')
    _scene_arguments(frames)
    frames.add_argument('--heights', required=True, metavar='PATTERN',
                        help="height map files, one per frame in natural order (f_2 before "
                             "f_10), e.g. "
                             "'maps/*.exr' (quoted: the pattern is expanded here)")
    frames.add_argument('--field', metavar='ID',
                        help="id of the height field to animate (not needed if the scene "
                             "has only one)")
    frames.add_argument('-o', '--output', default='frames/frame_{:04d}.exr',
                        help="output files, a pattern with a field for the frame number "
                             "(default frames/frame_{:04d}.exr; .png for PNG)")
    _sample_arguments(frames, 16, '16')
    _cluster_arguments(frames, resume='skip the frames whose file exists, if each was '
                                      'rendered from this scene, options and heights (any '
                                      'other is refused)')
    validate = commands.add_parser(
        'validate', allow_abbrev=False,
        help="check a scene's height fields against their tessellated meshes rendered by "
             "Mitsuba (exit code 0: PASS, 1: FAIL or an error)")
    _scene_arguments(validate)
    validate.add_argument('--width', type=_film_width, default=160,
                          help="film width in pixels, the height following the scene's "
                               "aspect ratio (default 160; 0: the scene's own size)")
    validate.add_argument('--spp', type=_count, default=8,
                          help='samples per pixel of each path-traced pass (default 8)')
    validate.add_argument('--passes', type=_passes, default=16,
                          help='independent path-traced passes per side (default 16; at '
                               'least 2, whose spread is the noise)')
    validate.add_argument('--subdivision', type=_count, default=8,
                          help='k of the k x k mesh the bilinear leaf is compared with '
                               '(default 8)')
    validate.add_argument('--perturb', type=_perturbation, default=0.0, metavar='E',
                          help="scale the fields' heights by 1 + E, the meshes keeping the "
                               "true ones, to see what the check detects (default 0)")
    validate.add_argument('--report', metavar='FILE.md', help='also write the report there')
    args = parser.parse_args(argv)
    commands = {'trace': trace_command, 'render': render_command, 'frames': frames_command,
                'validate': validate_command}
    try:
        return commands[args.command](args) or 0
    except (KeyboardInterrupt, Exception) as error:  # Mitsuba's scene errors are Exceptions
        if _interrupted(error):  # Ctrl-C: no traceback (cluster renders say what they kept)
            print("mi-heightfield: interrupted", file=sys.stderr)
            return 130
        print(f"mi-heightfield: {_message(error)}", file=sys.stderr)
        return 1


def _interrupted(error):
    """Whether ``error`` stands for a Ctrl-C: Dr.Jit re-raises a ``KeyboardInterrupt`` in a
    kernel's Python callback (``mi.render``'s) as a ``RuntimeError`` caused by it."""
    while error is not None:
        if isinstance(error, KeyboardInterrupt):
            return True
        error = error.__cause__ or error.__context__
    return False


def _message(error):
    """What went wrong: Mitsuba wraps a plugin's exception, traceback included, into its
    own; the plugin's message is the traceback's last line, without its exception's class
    name (the message names what is wrong itself). Dr.Jit's error in a custom
    operation (``mi.render``'s) says only "(see above)": its cause is the message. Notes
    added to the exception (where it was raised) follow in parentheses."""
    while error.__cause__ is not None and str(error).rstrip().endswith('(see above).'):
        error = error.__cause__
    text = str(error)
    if 'Traceback (most recent call last)' in text:  # its last line: "HeightFieldError: ..."
        text = re.sub(r'^(\w+\.)*\w*(Error|Exception): ', '', text.strip().splitlines()[-1])
    return ''.join([text] + [f" ({note})" for note in getattr(error, '__notes__', ())])


if __name__ == '__main__':
    sys.exit(main())
