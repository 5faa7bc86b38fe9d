"""Full path-traced terrain frames: the height field against its tessellated mesh.

For fields of N x N cells, fBm (the benchmarks' shared ``workload('fbm', N)``) and the
real DEM (:func:`terrain.jacksboro_terrain`, in kilometres at its real aspect), one frame
under Mitsuba's ``sunsky`` emitter is rendered twice in one process: with the
``heightfield`` shape and ``hf_path``, and with the field tessellated into a mesh
(:func:`tessellate.tessellate`, the same BSDF) and Mitsuba's ``path`` on Embree. The
shape uses the ``triangles`` leaf with flat normals, which is the mesh's surface exactly,
so the two images differ only where paths do. Measured per frame:
load + build (mipmap build, against tessellation and Embree BVH build), the first render
pass (which includes compiling the kernels), the whole render, the geometry's bytes, the
growth of the peak resident memory, and the relative RMSE between the two images. The
paired passes also render the mesh with ``hf_path``, whose render loop is the package's
(:mod:`mi_heightfield.integrators.render`): the height field's gain over the mesh alone.
Low-sun frames of the DEM (:data:`LOW_SUN`: a sun 24 and 17 degrees up, where shadow rays
creep along the ground) are timed in paired passes only. Writes ``frames.md``
(``frames_avx2.md`` for AVX2 kernels, see :func:`target_stem`) and
``frames_{fbm,dem}_N.png`` (the height field's images; not for the AVX2 target emulated on
an AVX-512 CPU, whose images are the same) into ``output``.
"""

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import drjit as dr
import mitsuba as mi

from . import FIGURES, MemoryGrowth, markdown_table, prose, target_stem, workload
from .. import runtime
from ..preview import write_png
from .secondary import (SEED, GroupedQueries, cosine_directions, cpu_description,
                        ratio_cells, throughput_row)
from .viewed import ViewedQueries, table_build
from ..horizon import PinholeView
from ..progress import render_in_passes
from ..shape import HeightField, tensor
from ..terrain import jacksboro_terrain, jacksboro_terrain_extent, jacksboro_tiles
from ..tessellate import tessellate

MAX_DEPTH = 6
# Passes per side of the paired measurement (paired_pass_seconds), and their first seed
# (other than the frames').
PAIRED_PASSES = 5
PAIRED_SEED = 1000
MATERIAL = {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.32, 0.33, 0.22]}}
# Afternoon sun from the south-west, 30 degrees up, as in scenes/terrain.xml.
SUN_ELEVATION = 30.0
# The low-sun frames (low_sun_table): the DEM at N cells under a sun this many degrees up,
# smaller and one vertex shorter than the main frames; a low sun makes the shadow rays creep.
LOW_SUN = ((1024, 24.0), (2048, 17.0))
LOW_SUN_QUICK = ((256, 24.0), (512, 17.0))
LOW_SUN_RESOLUTION, LOW_SUN_DEPTH = (480, 270), 5
# Camera above the south-east corner looking north-west across the field, whose far edge
# is at the top of the frame; in units of the field's half width. Horizontal field of view
# in degrees.
VIEW = ([1.2, -1.4, 0.6], [0.0, 0.1, -0.15])
FOV = 40
DEM_EXAGGERATION = 3.0

NOTE = """
{width}x{height} pixels, {spp} spp in passes of {pass_spp}, path tracing (max depth {depth})
under Mitsuba's `sunsky`, one diffuse BSDF. MMM: the `heightfield` shape (`triangles` leaf,
flat normals) with `hf_path`; mesh: the same triangles from `tessellate` with Mitsuba's
`path` on Embree. fBm: heights up to 0.3 over [-1, 1]^2; DEM: `terrain.jacksboro_terrain`
(mirrored tiles: {dem_tiles}) in km at its real aspect, 3x vertical exaggeration. Load +
build: making the shape (mipmap build; tessellation) and loading the scene (Embree's BVH
build). The first pass includes compiling the kernels, or loading them from Dr.Jit's kernel
cache; compile est.: the first pass's time beyond the mean of the others; render includes
the first pass; total = load + build + render. Paired pass: the median of {passes} more
passes per side after the frames, the two sides taking turns pass by pass (the ratio least
affected by the machine's load); the mesh with `hf_path` takes its turns too (the package's
render loop on the same mesh: what the height field gains beyond it). Geometry: the
mipmap's bytes against the mesh's vertex (position, uv) and index buffers, without the BVH.
Peak RSS growth: the frame's peak resident memory over the process's before it (the
render's wavefront included). Rel. RMSE: the pixel difference of the two images, RMS over
the mesh image's mean; both render with the same seeds, so their noise is correlated. All
in one process. CPU: {cpu}.
"""
FRAME_RAYS_NOTE = """
The frame's first-vertex rays traced alone (full packets): its camera rays, the spp of a
pixel side by side (Embree told they are coherent), and from their hits on the mesh a cosine
bounce and a shadow ray towards a `sunsky` sample where it lies above the surface's tangent
plane (the shadow rays `hf_path` traces). Horizon table: the camera rays started where the
camera's horizon table says they may first meet the field (`horizon.py`), as `hf_path` traces
them; the table's making (the median of 5 after a first) is not in the ray rate. Grouped: the same rays, which the field traces in
an order grouped by direction, as `hf_path` traces them (the ordering and the scatter back
timed with them; Embree in their own order, as Mitsuba's `path`). Later vertices trace
packets in which only the paths still alive are active (see `secondary.md`, sparse packets).
"""

LOW_SUN_NOTE = """
Low sun: the DEM (as above) under the sun from the south-west at the given elevation, where
shadow rays creep along the ground; {width}x{height} pixels, path tracing with max depth
{depth}; the median of {passes} passes of {spp} spp per side, the three taking turns pass by
pass after one untimed pass each.
"""


def sun_sky(elevation=SUN_ELEVATION):
    """Mitsuba's ``sunsky`` with the sun in the south-west, ``elevation`` degrees up."""
    azimuth, elevation = np.radians(225.0), np.radians(elevation)
    direction = [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth),
                 np.sin(elevation)]
    return {'type': 'sunsky', 'sun_direction': [float(c) for c in direction],
            'turbidity': 3.0, 'albedo': {'type': 'rgb', 'value': 0.2}, 'sun_scale': 2.5,
            'sky_scale': 2.5}


@dataclass
class Field:
    """A workload: heights and how they are placed in the world."""
    heights: np.ndarray      # (N + 1, N + 1) float32
    scale: float             # object-space z = scale * height
    to_world: mi.ScalarTransform4f
    half_width: float        # world units: the larger half-extent, which frames the camera


def fbm_field(n):
    """fBm heights up to 0.3 over ``[-1, 1]^2``, as in the other benchmarks."""
    return Field(workload('fbm', n), 1.0, mi.ScalarTransform4f(), 1.0)


def dem_field(n):
    """The real DEM at N x N cells in kilometres, true aspect, 3x vertical exaggeration.

    The rows are reversed so that the DEM's northern edge (its row 0) lies at +y.
    """
    east_west, north_south = (metres / 2000 for metres in jacksboro_terrain_extent(n + 1))
    heights = np.ascontiguousarray(jacksboro_terrain(n + 1)[::-1])
    return Field(heights, DEM_EXAGGERATION / 1000,
                 mi.ScalarTransform4f().scale([east_west, north_south, 1]),
                 max(east_west, north_south))


WORKLOADS = {'fbm': fbm_field, 'dem': dem_field}


def heightfield_shape(field):
    return mi.load_dict({'type': 'heightfield', 'data': tensor(field.heights),
                         'scale': field.scale, 'to_world': field.to_world,
                         'leaf': 'triangles', 'normals': 'flat', 'bsdf': MATERIAL})


def mesh_shape(field):
    return tessellate(field.heights, field.scale, field.to_world, bsdf=mi.load_dict(MATERIAL))


def geometry_bytes(shape):
    """Bytes of ``shape``'s geometry: the mipmap, or the mesh's vertex and index buffers
    (Embree's BVH is not counted)."""
    if isinstance(shape, HeightField):
        return shape.mipmap.nbytes
    params = mi.traverse(shape)
    return 4 * sum(dr.width(params[key])
                   for key in ('vertex_positions', 'vertex_texcoords', 'faces'))


# Each way of rendering the field: the shape it builds and the integrator that sees it.
RENDERERS = {'heightfield': (heightfield_shape, 'hf_path'), 'mesh': (mesh_shape, 'path')}


def scene_dict(shape, integrator, field, resolution, spp, elevation=SUN_ELEVATION,
               max_depth=MAX_DEPTH):
    origin, target = (field.half_width * np.array(point) for point in VIEW)
    return {
        'type': 'scene',
        'integrator': {'type': integrator, 'max_depth': max_depth},
        'sensor': {'type': 'perspective', 'fov': FOV, 'fov_axis': 'x',
                   'near_clip': 1e-3 * field.half_width, 'far_clip': 100 * field.half_width,
                   'to_world': mi.ScalarTransform4f().look_at(origin=origin, target=target,
                                                              up=[0, 0, 1]),
                   'film': {'type': 'hdrfilm', 'width': resolution[0], 'height': resolution[1]},
                   'sampler': {'type': 'independent', 'sample_count': spp}},
        'sun_sky': sun_sky(elevation),
        'terrain': shape,
    }


def render_frame(renderer, field, resolution, spp, pass_spp):
    """Build and render one frame with ``renderer`` (a key of :data:`RENDERERS`).

    Returns the image (linear RGB, height x width x 3), the measurements in seconds
    and bytes, and the scene (for :func:`paired_pass_seconds`).
    """
    make_shape, integrator = RENDERERS[renderer]
    memory = MemoryGrowth()
    start = time.perf_counter()
    shape = make_shape(field)
    scene = mi.load_dict(scene_dict(shape, integrator, field, resolution, spp))
    dr.sync_thread()
    built = time.perf_counter() - start
    image, timings = render_in_passes(scene, spp, pass_spp)
    image = np.array(image)[..., :3]
    return image, {'build': built, 'first_pass': timings.first_pass, 'render': timings.render,
                   'compile': compile_estimate(timings), 'total': time.perf_counter() - start,
                   'bytes': geometry_bytes(shape), 'peak_growth': memory.peak()}, scene


def paired_pass_seconds(scenes, pass_spp, passes=PAIRED_PASSES, integrators=None):
    """Median seconds of one ``pass_spp`` pass of each of ``scenes`` (kernels compiled),
    the scenes taking turns pass by pass, so that a change in the machine's load affects
    them alike; a frame rendered one after the other varies by 10-15% in its ratio.
    ``integrators`` (one per scene) replace the scenes' own."""
    scenes = list(scenes)
    integrators = integrators or [None] * len(scenes)
    spent = [[] for _ in scenes]
    for round_ in range(passes):
        for scene, integrator, seconds in zip(scenes, integrators, spent):
            start = time.perf_counter()
            dr.eval(mi.render(scene, integrator=integrator, spp=pass_spp,
                              seed=PAIRED_SEED + round_))
            dr.sync_thread()
            seconds.append(time.perf_counter() - start)
    return [float(np.median(seconds)) for seconds in spent]


def compile_estimate(timings):
    """Seconds the first pass took beyond the mean of the others (at least 0): compiling
    the kernels (or loading them from Dr.Jit's cache) and other first-use costs. NaN for
    a single pass."""
    if timings.passes < 2:
        return float('nan')
    later = (timings.render - timings.first_pass) / (timings.passes - 1)
    return max(0.0, timings.first_pass - later)


def relative_rmse(image, reference):
    """Root-mean-square difference of two images over the mean of ``reference``."""
    return float(np.sqrt(np.mean(np.square(image - reference))) / np.mean(reference))


def measure(name, n, resolution, spp, pass_spp, output):
    """Render the field ``name`` (a key of :data:`WORKLOADS`) of ``n`` cells both ways;
    write the height field's image to ``output/frames_<name>_<n>.png`` and return the
    table row's values."""
    field = WORKLOADS[name](n)
    images, scenes, row = {}, {}, {'workload': name, 'N': n, 'samples': field.heights.size}
    for renderer in RENDERERS:
        images[renderer], row[renderer], scenes[renderer] = render_frame(
            renderer, field, resolution, spp, pass_spp)
    # The mesh rendered by hf_path as well: what the render loop gains on any geometry,
    # apart from what the height field gains over the mesh.
    mesh = scenes['mesh'].shapes()[0]
    scenes['mesh_hf_path'] = mi.load_dict(scene_dict(mesh, 'hf_path', field, resolution, spp))
    seconds = paired_pass_seconds(scenes.values(), pass_spp)
    for renderer, pass_seconds in zip(RENDERERS, seconds):
        row[renderer]['paired_pass'] = pass_seconds
    row['mesh_hf_path'] = {'paired_pass': seconds[-1]}
    if not runtime.EMULATED_AVX2:  # the same image as the native target's
        write_png(Path(output) / f'frames_{name}_{n}.png', images['heightfield'])
    row['rmse'] = relative_rmse(images['heightfield'], images['mesh'])
    return row


def first_vertex_rays(scene, spp, seed=SEED):
    """The rays of a frame's first path vertex, for ``scene`` (the mesh's):
    ``{kind: (ray, any_hit, coherent)}``.

    Camera rays, ``spp`` per pixel in Mitsuba's order (a pixel's samples side by side), and
    from their hits on the mesh a cosine-distributed bounce ray and a shadow ray towards a
    point sampled on the ``sunsky`` emitter (sun or sky), where that point lies above the
    surface's tangent plane: ``hf_path`` traces no other (the diffuse BSDF is zero there).
    """
    sensor = scene.sensors()[0]
    width, height = sensor.film().size()
    rng = np.random.default_rng(seed)
    pixel = np.repeat(np.arange(width * height), spp)
    jitter = rng.random((2, pixel.size), dtype=np.float32)
    position = mi.Point2f((pixel % width + jitter[0]) / width,
                          (pixel // width + jitter[1]) / height)
    camera, _ = sensor.sample_ray(0, 0.5, position, mi.Point2f(0.5))
    si = scene.ray_intersect(camera, mi.RayFlags.All, True)
    index = mi.UInt32(np.flatnonzero(si.is_valid().numpy()).astype(np.uint32))
    si = dr.gather(mi.SurfaceInteraction3f, si, index)
    sample = mi.Point2f(*rng.random((2, dr.width(si.t)), dtype=np.float32))
    ds, _ = scene.emitters()[0].sample_direction(si, sample)
    lit = mi.UInt32(np.flatnonzero(dr.dot(si.sh_frame.n, ds.d).numpy() > 0).astype(np.uint32))
    shadow = dr.gather(mi.SurfaceInteraction3f, si, lit).spawn_ray_to(
        dr.gather(mi.Point3f, ds.p, lit))
    sets = {'camera': (camera, False, True),
            'bounce': (si.spawn_ray(cosine_directions(si, seed)), False, False),
            'shadow (sunsky sample)': (shadow, True, False)}
    for ray, _, _ in sets.values():
        dr.make_opaque(ray)
    return sets


def measure_frame_rays(name, n, resolution, spp, repeats=5):
    """The frame's first-vertex rays (:func:`first_vertex_rays`) traced alone, by the field
    and by Embree on the mesh, in one process: rows of Mrays/s and packet iterations. The
    camera rays are traced from the box's entry and from the camera's horizon table, whose
    making the second row times."""
    field = WORKLOADS[name](n)
    shape = heightfield_shape(field)
    scene = mi.load_dict(scene_dict(mesh_shape(field), 'path', field, resolution, spp))
    grouped = GroupedQueries(shape)
    rows = []
    for kind, (ray, any_hit, coherent) in first_vertex_rays(scene, spp).items():
        rows.append(throughput_row(shape, scene, ray, any_hit, repeats, coherent,
                                   workload=name, N=n, kind=kind, rays=dr.width(ray.o)))
        if coherent:  # camera rays, as hf_path traces them: from the horizon table
            view = PinholeView.of(scene.sensors()[0])
            milliseconds, nbytes = table_build(shape, view)
            rows.append(throughput_row(ViewedQueries(shape, view), scene, ray, any_hit,
                                       repeats, coherent, workload=name, N=n,
                                       kind=f'{kind}, horizon table', rays=dr.width(ray.o),
                                       table_ms=milliseconds, table_bytes=nbytes))
        else:  # as hf_path traces them: grouped by direction
            rows.append(throughput_row(grouped, scene, ray, any_hit, repeats, workload=name,
                                       N=n, kind=f'{kind}, grouped', rays=dr.width(ray.o)))
    return rows


def frame_rays_table(rows):
    body = [[r['workload'], r['N'], r['kind'], f"{r['rays']:,}", *ratio_cells(r),
             f"{r['table_ms']:.0f} ms, {r['table_bytes'] / 1e6:.1f} MB" if 'table_ms' in r
             else ''] for r in rows]
    return markdown_table(['field', 'N', 'rays', 'count', 'Mrays/s MMM / Embree', 'ratio',
                           'packet iterations', 'horizon table: making, size'],
                          body) + '\n' + prose(FRAME_RAYS_NOTE)


def measure_low_sun(n, elevation, resolution=LOW_SUN_RESOLUTION, pass_spp=16):
    """Paired-pass seconds of the DEM at ``n`` cells under a sun ``elevation`` degrees up:
    the height field with ``hf_path``, the mesh with ``path`` and the mesh with ``hf_path``
    (the frames' cameras and material, :data:`LOW_SUN_DEPTH` vertices)."""
    field = dem_field(n)
    mesh = mesh_shape(field)
    scenes = [mi.load_dict(scene_dict(shape, integrator, field, resolution, pass_spp,
                                      elevation, LOW_SUN_DEPTH))
              for shape, integrator in ((heightfield_shape(field), 'hf_path'), (mesh, 'path'),
                                        (mesh, 'hf_path'))]
    for scene in scenes:  # compile (or load) the kernels before the timed passes
        dr.eval(mi.render(scene, spp=pass_spp, seed=PAIRED_SEED))
    seconds = paired_pass_seconds(scenes, pass_spp)
    return {'N': n, 'elevation': elevation,
            **{renderer: {'paired_pass': pass_seconds} for renderer, pass_seconds
               in zip(('heightfield', 'mesh', 'mesh_hf_path'), seconds)}}


def low_sun_table(rows, resolution, pass_spp):
    body = [[r['N'], f"{r['elevation']:.0f}°", *_paired_columns(r)] for r in rows]
    header = ['DEM N', 'sun', 'paired pass (s) MMM / mesh', 'ratio',
              'mesh with hf_path (s)', 'MMM / mesh with hf_path']
    return markdown_table(header, body) + '\n' + prose(
        LOW_SUN_NOTE, width=resolution[0], height=resolution[1], spp=pass_spp,
        depth=LOW_SUN_DEPTH, passes=PAIRED_PASSES)


def _pair(row, key, unit=1.0, digits=2):
    return f"{row['heightfield'][key] / unit:.{digits}f} / {row['mesh'][key] / unit:.{digits}f}"


def _ratio(row, key):
    return f"{row['heightfield'][key] / row['mesh'][key]:.2f}x"


def _paired_columns(row):
    """The paired-pass cells of a row: seconds and ratio against the mesh with ``path``,
    then against the mesh with ``hf_path``."""
    mesh_hf_path = row['mesh_hf_path']['paired_pass']
    return [_pair(row, 'paired_pass'), _ratio(row, 'paired_pass'), f"{mesh_hf_path:.2f}",
            f"{row['heightfield']['paired_pass'] / mesh_hf_path:.2f}x"]


def table(rows):
    return markdown_table(
        ['field', 'N', 'height samples', 'load + build (s) MMM / mesh',
         'first pass incl. compile (s) MMM / mesh', 'compile est. (s) MMM / mesh',
         'render (s) MMM / mesh', 'total (s) MMM / mesh', 'total ratio', 'render ratio',
         'paired pass (s) MMM / mesh', 'paired pass ratio',
         'mesh with hf_path: paired pass (s)', 'MMM / mesh with hf_path',
         'geometry (MB) mipmap / mesh', 'peak RSS growth (MB) MMM / mesh', 'image rel. RMSE'],
        [[r['workload'], r['N'], f"{r['samples']:,}", _pair(r, 'build'),
          _pair(r, 'first_pass'), _pair(r, 'compile'), _pair(r, 'render'), _pair(r, 'total'),
          _ratio(r, 'total'), _ratio(r, 'render'), *_paired_columns(r),
          _pair(r, 'bytes', 1e6, 1),
          _pair(r, 'peak_growth', 1e6, 0), f"{r['rmse']:.4f}"] for r in rows])


def note(sizes, resolution, spp, pass_spp):
    dem_tiles = ', '.join(f"{jacksboro_tiles(n + 1)}x{jacksboro_tiles(n + 1)} at N={n}"
                          for n in sizes)
    return '\n' + prose(NOTE, width=resolution[0], height=resolution[1], spp=spp,
                        pass_spp=pass_spp, depth=MAX_DEPTH, dem_tiles=dem_tiles,
                        passes=PAIRED_PASSES, cpu=cpu_description())


def main(sizes=(1024, 4096), spp=64, resolution=(640, 360), quick=False, output=FIGURES):
    """Run the benchmark and write ``frames.md`` and the images into ``output``.

    ``sizes`` are N (cells per side) for both workloads, ``resolution`` is
    ``(width, height)`` in pixels. ``quick=True`` replaces them and ``spp`` by a small run
    (N = 256 and 512, 8 spp in passes of 4, 160 x 90 pixels; the low-sun frames at the
    same N and resolution). ``output`` is the folder
    written to. Returns the rows: per workload and N the measurements of both renderers
    (seconds, bytes) and ``rmse``.
    """
    if quick:
        sizes, spp, resolution = (256, 512), 8, (160, 90)
    pass_spp = min(4 if quick else 16, spp)
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)
    rows = []
    for n in sizes:
        for name in WORKLOADS:
            rows.append(measure(name, n, resolution, spp, pass_spp, output))
            print(f"{name} N={n}: total {_pair(rows[-1], 'total')} s (MMM / mesh)",
                  flush=True)
    ray_rows = [row for name in WORKLOADS
                for row in measure_frame_rays(name, sizes[0], resolution, pass_spp)]
    low_resolution = resolution if quick else LOW_SUN_RESOLUTION
    low_sun_rows = [measure_low_sun(n, elevation, low_resolution, pass_spp)
                    for n, elevation in (LOW_SUN_QUICK if quick else LOW_SUN)]
    text = (table(rows) + note(sizes, resolution, spp, pass_spp) + '\n'
            + frame_rays_table(ray_rows) + '\n'
            + low_sun_table(low_sun_rows, low_resolution, pass_spp))
    (output / f"{target_stem('frames')}.md").write_text(text)
    print(text)
    return rows
