"""Command line: ``mi-heightfield render`` (scene files), ``validate`` (a scene's height fields
against their meshes) and ``trace`` (a quick preview)."""

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def _georeferenced(path):
    """Whether the file ``path`` is a GeoTIFF that can be placed on its ground (else says
    why not on standard error)."""
    from .geotiff import georeference
    from .heightmap import HeightMapError
    if not path.lower().endswith(('.tif', '.tiff')):
        return False
    try:
        georeference(path)
    except HeightMapError as error:
        print(f"mi-heightfield: {error}; previewing it over [-1, 1]^2", file=sys.stderr)
        return False
    return True


def _field_dict(args):
    """The ``heightfield`` dict for ``--input`` (a file, or ``dem`` for the sample DEM)."""
    from . import tensor
    from .terrain import jacksboro_dem, jacksboro_extent
    import mitsuba as mi
    params = {'type': 'heightfield', 'leaf': args.leaf, 'nodata_fill': args.nodata_fill}
    if args.input == 'dem':
        # x spans 2 object units over the DEM's east-west extent; heights in metres.
        east_west, north_south = jacksboro_extent()
        params['data'] = tensor(jacksboro_dem())
        params['scale'] = 2.0 / east_west * args.exaggeration
        params['to_world'] = mi.ScalarTransform4f().scale([1, north_south / east_west, 1])
    else:
        params['filename'] = args.input
        params['scale'] = args.scale * args.exaggeration
        params['georeference'] = _georeferenced(args.input)
    return params


def trace_command(args):
    import mitsuba as mi
    from . import runtime
    from .preview import perspective_sensor, render_preview, write_png
    start = time.perf_counter()
    shape = mi.load_dict(_field_dict(args))
    loaded = time.perf_counter() - start
    box = shape.bbox()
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
    print(f"{rays} primary rays in {preview.trace_seconds * 1e3:.1f} ms "
          f"({rays / preview.trace_seconds / 1e6:.2f} Mrays/s), {hit.mean():.1%} hit; "
          f"iterations per ray mean {preview.iterations.mean():.1f}, max {preview.iterations.max()}")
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


def render_command(args):
    import drjit as dr
    import mitsuba as mi
    from .loading import load_file
    from .preview import write_png
    from .progress import render_in_passes
    start = time.perf_counter()
    scene = load_file(args.scene, **_variables(args.define))
    loaded = time.perf_counter() - start
    image, timings = render_in_passes(scene, args.spp, args.pass_spp)
    output = Path(args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    array = np.array(image)
    names = scene.integrator().aov_names()
    if output.suffix.lower() == '.png':
        write_png(output, array[..., :3])
    else:
        if names and array.shape[2] == len(names):
            bitmap = mi.Bitmap(array, mi.Bitmap.PixelFormat.MultiChannel, names)
        else:
            bitmap = mi.Bitmap(array)
        bitmap.write(str(output))
        if not names:
            write_png(output.with_suffix('.png'), array[..., :3])
    dr.sync_thread()
    total = time.perf_counter() - start
    print(f"{args.scene}: loaded (with every mipmap) in {loaded:.2f} s, rendered "
          f"{args.spp} spp in {timings.passes} passes in {timings.render:.2f} s "
          f"(first pass, with kernel compilation: {timings.first_pass:.2f} s), "
          f"total {total:.2f} s")
    print(f"wrote {output}" + ('' if names or output.suffix.lower() == '.png'
                               else f" and {output.with_suffix('.png')}"))


def validate_command(args):
    from .validate import validate
    report = validate(args.scene, _variables(args.define), width=args.width or None,
                      passes=args.passes, spp=args.spp, subdivision=args.subdivision,
                      perturb=args.perturb, log=lambda line: print(line, file=sys.stderr))
    text = report.markdown()
    print(text, end='')
    if args.report:
        Path(args.report).write_text(text)
        print(f"wrote {args.report}")
    return 0 if report.passed else 1


def _scene_arguments(parser):
    parser.add_argument('scene', help='scene XML file')
    parser.add_argument('-D', '--define', action='append', default=[], metavar='NAME=VALUE',
                        help="set a scene <default> value, e.g. -D resx=320")


def main(argv=None):
    parser = argparse.ArgumentParser(prog='mi-heightfield', description=__doc__)
    commands = parser.add_subparsers(dest='command', required=True)
    trace = commands.add_parser('trace', help='trace a height field from an oblique camera '
                                              'and write a shaded PNG')
    trace.add_argument('--input', default='dem',
                       help="height map file (EXR, PNG, PFM, NPY, GeoTIFF: placed on its "
                            "ground, true relief times the exaggeration) or 'dem' for "
                            "matplotlib's sample DEM (default)")
    trace.add_argument('--scale', type=float, default=1.0, help='height scale for a file')
    trace.add_argument('--nodata-fill', default='error',
                       choices=['error', 'min', 'nearest', 'keep'],
                       help="missing samples (NaN, a no-data tag or sentinel): refuse them "
                            "(default), fill them with the lowest or the nearest valid "
                            "height, or keep sentinels as real heights")
    trace.add_argument('--exaggeration', type=float, default=3.0,
                       help='vertical exaggeration (default 3)')
    trace.add_argument('--leaf', default='bilinear', choices=['bilinear', 'triangles', 'search'])
    trace.add_argument('--width', type=int, default=800, help='image width in pixels')
    trace.add_argument('-o', '--output', default='figures/dem_preview.png')
    render = commands.add_parser('render', help='render a Mitsuba scene file with height '
                                                'fields (built-in integrators are switched '
                                                'to hf_path / hf_volpath / hf_aov)')
    _scene_arguments(render)
    render.add_argument('-o', '--output', default='render.exr',
                        help='output image: .exr (also writes a .png beside it) or .png')
    render.add_argument('--spp', type=int, default=64, help='samples per pixel (default 64)')
    render.add_argument('--pass-spp', type=int, default=16,
                        help='samples per pixel in each pass (default 16)')
    validate = commands.add_parser(
        'validate', help="check a scene's height fields against their tessellated meshes "
                         "rendered by Mitsuba (exit code 0: PASS, 1: FAIL or an error)")
    _scene_arguments(validate)
    validate.add_argument('--width', type=int, default=160,
                          help="film width in pixels, the height following the scene's "
                               "aspect ratio (default 160; 0: the scene's own size)")
    validate.add_argument('--spp', type=int, default=8,
                          help='samples per pixel of each path-traced pass (default 8)')
    validate.add_argument('--passes', type=int, default=16,
                          help='independent path-traced passes per side (default 16)')
    validate.add_argument('--subdivision', type=int, default=8,
                          help='k of the k x k mesh the bilinear leaf is compared with '
                               '(default 8)')
    validate.add_argument('--perturb', type=float, default=0.0, metavar='E',
                          help="scale the fields' heights by 1 + E, the meshes keeping the "
                               "true ones, to see what the check detects (default 0)")
    validate.add_argument('--report', metavar='FILE.md', help='also write the report there')
    args = parser.parse_args(argv)
    commands = {'trace': trace_command, 'render': render_command, 'validate': validate_command}
    try:
        return commands[args.command](args) or 0
    except Exception as error:  # Mitsuba reports scene errors as plain Exceptions
        print(f"mi-heightfield: {_message(error)}", file=sys.stderr)
        return 1


def _message(error):
    """What went wrong: Mitsuba wraps a plugin's exception, traceback included, into its
    own; the plugin's message is the traceback's last line."""
    text = str(error)
    if 'Traceback (most recent call last)' in text:
        return text.strip().splitlines()[-1]
    return text


if __name__ == '__main__':
    sys.exit(main())
