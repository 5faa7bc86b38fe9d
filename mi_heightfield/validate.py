"""Validation of a scene's height fields against their tessellated meshes (``validate``).

Every ``heightfield`` of the scene is checked against the same field tessellated into a
Mitsuba mesh (:func:`mi_heightfield.tessellate.tessellate`, carrying the field's own BSDF
object and media, and a copy of its area light, if any) and rendered by Mitsuba's own
``aov`` and ``path`` integrators on Embree (``volpath`` where the scene has participating
media: on its fields, other shapes or sensors; our side then renders with ``hf_volpath``),
in two comparisons:

* ``triangles``: the fields with the ``triangles`` leaf and flat normals against meshes of
  the same two triangles per cell (k = 1, shaded by their faces' normals). Both are the
  same surface, so they agree to float precision.
* ``bilinear``: the fields with the ``bilinear`` leaf and their own ``normals`` against
  meshes of the bilinear surface subdivided k x k per cell (k = 8 by default), carrying the
  shading normals the fields use as vertex normals: the smooth normals, or for
  ``normals='flat'`` the patches' own normals (exact, see
  :mod:`mi_heightfield.tessellate`). They agree to the mesh's interpolation error, which
  falls like 1/k^2 (about 1e-5 relative in depth at k = 8).

Both comparisons trace the fields exactly (``lod_angle = 0``): the ``search`` leaf and level
of detail are approximations by design, whose errors the benchmarks measure
(:mod:`mi_heightfield.bench`); every other parameter of a field (``normals``,
``flip_normals``, ``scale`` of either sign, ``to_world`` including mirrors) is kept, and its
mesh is made with the same.

Everything else is the scene as its file describes it (sensors, emitters, other shapes,
the BSDFs, the path tracer's parameters; :mod:`mi_heightfield.variants`), except that the
films are resized (160 pixels wide by default) and filtered with a box, so a 1-spp pixel is
one camera ray. Each side of a comparison renders:

* one AOV frame at 1 spp, the same camera rays on both sides: which field (or its mesh)
  each ray hits first, its depth (distance along the ray, world units), geometric and
  shading normal (world space), compared by :func:`mi_heightfield.agreement.surface_agreement`;
* ``passes`` path-traced frames of ``spp`` samples per pixel with distinct seeds (the two
  sides never share one), compared by :func:`mi_heightfield.agreement.noise_agreement`
  as z-scores of 8 x 8-pixel tiles.

A comparison passes if all of these hold (:class:`Limits`; "pixels" are those where either
side sees a field, depths are compared where both see the same one, normals there too except
on creases, where either side may take either face):

========================================  ==================  ====================
limit                                     triangles, k = 1    bilinear, k = 8
========================================  ==================  ====================
hit agreement                             >= 99.9 %           >= 99.5 %
relative depth difference, p99            < 1e-5              < 1e-4
geometric and shading normal within       >= 99.9 % of        (not checked: mesh
1e-3 rad                                  pixels              facets are first order)
median shading-normal angle               (covered above)     < 1e-3 rad
path traced, 8 x 8-pixel tiles            max |z| < 5, mean |z| < 1, overall |z| < 4
========================================  ==================  ====================

and the verdict is PASS if both comparisons pass. The bilinear limits sit a factor of 4 to
10 above what the example scenes measure at k = 8 (depth p99 1e-5 to 2e-5, median shading
angle 1e-4 to 2e-4 rad), errors that fall 4x per halving of the mesh. The noise is
estimated from the passes' spread, so a tile's difference over it is Student's t with few
degrees of freedom (about 30 with the default 16 passes, 6 with 4); it is reported as the
normal z that is as unlikely (:func:`mi_heightfield.agreement.normal_equivalent`), so a
correct field exceeds max |z| = 5 somewhere among the ~1,000 tile channels of a 160 x 120
frame in about 1 validation in 1,700, whatever ``passes`` (as raw t it had been 1 to 4 in
100 with 16 passes, and every other one with 4: ``--passes 4`` failed the example room).
The seeds are fixed, so a run repeats exactly.

Costs are reported per side: load and build time (parsing and instantiating the scene,
which builds every mipmap, or tessellating and Embree's BVH build), render time (the AOV
frame and every pass, kernel compilation included), the bytes of the fields' mipmaps
against the meshes' vertex and index buffers, and the process's peak resident memory after
the side was rendered (``getrusage``: a running peak, so its growth is what a side added).

``perturb`` scales the fields' heights by ``1 + perturb`` after their meshes' geometry was
taken, so the meshes keep the true heights: a way to see what the check detects.
"""

import os
import resource
import time
from dataclasses import dataclass
from typing import Optional

import numpy as np
import drjit as dr
import mitsuba as mi

from .agreement import (NORMAL_TOLERANCE, NoiseAgreement, SurfaceAgreement, noise_agreement,
                        surface_agreement)
from .bench import markdown_table
from .lights import copied_area_light
from .loading import EQUIVALENT_INTEGRATORS
from .scene import check_no_instanced_fields, height_fields, scene_media
from .tessellate import tessellate
from .variants import SceneVariants

#: The AOV frame's channels: depth (0), geometric normal (1:4), shading normal (4:7), uv
#: (7:9) and the hit shape's registry index (9), in the syntax of Mitsuba's and our ``aov``.
AOVS = 'dd:depth,ng:geo_normal,nn:sh_normal,uv:uv,id:shape_index'
#: Side of the pixel tiles in which the path-traced passes are compared (z-scores of the
#: tiles' means): the film must hold at least one.
NOISE_TILE = 8
#: Half-width of the creases left out of the normals' statistics, in units of a quad of the
#: mesh (a cell, or a k-th of one): far wider than float32 rounding, a fraction of a percent
#: of the pixels.
CREASE_WIDTH = 1e-3
#: Mitsuba's integrators for the AOV frame and the path-traced passes: ``path``, or
#: ``volpath`` in a scene with participating media (on its fields, shapes or sensors).
MITSUBA_INTEGRATORS = {False: ('aov', 'path'), True: ('aov', 'volpath')}
#: Ours, by the same key.
OUR_INTEGRATORS = {media: tuple(EQUIVALENT_INTEGRATORS[kind] for kind in kinds)
                   for media, kinds in MITSUBA_INTEGRATORS.items()}


@dataclass(frozen=True)
class Limits:
    """What a comparison must reach (see the module docstring)."""
    hit_agreement: float                    # least fraction of pixels
    depth_p99: float                        # largest p99 of the relative depth difference
    normals_within: Optional[float] = None  # least fraction of pixels with both normals
                                            # within NORMAL_TOLERANCE (None: not checked)
    shading_median: Optional[float] = None  # largest median shading-normal angle (rad)

    def failures(self, surface):
        """What a :class:`~mi_heightfield.agreement.SurfaceAgreement` misses, as phrases."""
        result = []
        if not surface.hit_agreement >= self.hit_agreement:
            result.append(f"hit agreement {surface.hit_agreement:.3%} < {self.hit_agreement:.1%}")
        if not surface.depth_p99 < self.depth_p99:
            result.append(f"depth p99 {surface.depth_p99:.1e} >= {self.depth_p99:.0e}")
        if self.normals_within is not None:
            for name, normals in (('geometric', surface.geometric_normal),
                                  ('shading', surface.shading_normal)):
                if not normals.within_tolerance >= self.normals_within:
                    result.append(f"{name} normals within {NORMAL_TOLERANCE:g} rad on "
                                  f"{normals.within_tolerance:.2%} < {self.normals_within:.1%}")
        median = surface.shading_normal.median
        if self.shading_median is not None and not median < self.shading_median:
            result.append(f"median shading-normal angle {median:.1e} >= "
                          f"{self.shading_median:g} rad")
        return result


@dataclass(frozen=True)
class Setup:
    """One comparison: parameters set on every field, and how finely the mesh is cut."""
    leaf: str
    flat_normals: bool  # True: the fields use flat normals (meshes: the faces' normals)
    subdivision: int
    limits: Limits

    @property
    def title(self):
        return f"{self.leaf} vs mesh k = {self.subdivision}"

    def field_params(self):
        return {'leaf': self.leaf, 'lod_angle': 0.0,
                **({'normals': 'flat'} if self.flat_normals else {})}


def setups(subdivision=8):
    """The two comparisons of the module docstring."""
    return (Setup('triangles', True, 1, Limits(0.999, 1e-5, normals_within=0.999)),
            Setup('bilinear', False, subdivision, Limits(0.995, 1e-4, shading_median=1e-3)))


@dataclass(frozen=True)
class FieldGeometry:
    """What a field's mesh is made of (taken from the loaded field, before any perturbation)."""
    heights: np.ndarray        # (rows, cols) float32, as the field holds them
    scale: float
    to_world: mi.ScalarTransform4f
    normals: str               # the mesh's (tessellate's): the shading normals of the field
    flip_normals: bool
    bsdf: mi.BSDF
    interior: Optional[mi.Medium]  # the field's media, the same objects on the mesh
    exterior: Optional[mi.Medium]
    emitter: Optional[mi.Emitter]  # a copy of the field's area light (one per shape)

    @staticmethod
    def of(field):
        mip = field.mipmap
        normals = field.normals
        if normals == 'flat':  # the normals of the surface the leaf intersects
            normals = 'flat' if field.leaf == 'triangles' else 'bilinear'
        return FieldGeometry(mip.heights.numpy().reshape(mip.rows, mip.cols),
                             float(field.scale[0]), field.object_to_world, normals,
                             field.flip_normals, field.bsdf(), field.interior_medium(),
                             field.exterior_medium(),
                             None if field.emitter() is None else
                             copied_area_light(field.emitter()))

    def mesh(self, subdivision):
        return tessellate(self.heights, self.scale, self.to_world, subdivision, bsdf=self.bsdf,
                          normals=self.normals, flip_normals=self.flip_normals,
                          interior=self.interior, exterior=self.exterior,
                          emitter=self.emitter)


@dataclass(frozen=True)
class Side:
    """One side of a comparison: what was rendered and what it cost."""
    name: str
    load_seconds: float    # load and build (see the module docstring)
    render_seconds: float  # the AOV frame and every pass, kernel compilation included
    geometry_bytes: int    # mipmaps, or the meshes' vertex and index buffers
    peak_rss_bytes: int    # the process's peak resident set after this side


@dataclass(frozen=True)
class Comparison:
    setup: Setup
    field: Side
    mesh: Side
    surface: SurfaceAgreement
    noise: NoiseAgreement

    @property
    def failures(self):
        return self.setup.limits.failures(self.surface) + self.noise.failures()


def _peak_rss_bytes():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # Linux: KiB


def _registry_index(shape):
    """The shape's index as ``aov``'s ``shape_index`` writes it."""
    return int(dr.reinterpret_array(mi.UInt32, mi.ShapePtr(shape))[0])


def _surface_images(aovs, shapes):
    """The AOV frame as :func:`surface_agreement` reads it: ``labels`` is the index in
    ``shapes`` of the shape each ray hit first (-1: another shape, or none)."""
    index = np.rint(aovs[..., 9]).astype(np.int64)
    labels = np.full(index.shape, -1)
    for label, shape in enumerate(shapes):
        labels[index == _registry_index(shape)] = label
    return {'labels': labels, 'depth': aovs[..., 0], 'geo_normal': aovs[..., 1:4],
            'sh_normal': aovs[..., 4:7], 'uv': aovs[..., 7:9].astype(np.float64)}


def crease_pixels(images, grids, subdivision):
    """Pixels whose hit lies within ``CREASE_WIDTH`` of an edge of the mesh's triangles.

    ``grids`` are the fields' ``(nx, ny)`` cells, by label. The hit's uv, times the quads
    per unit of uv, gives its place in its quad; the edges are the quad's sides and the
    diagonal from ``(r, c)`` to ``(r+1, c+1)``.
    """
    near = np.zeros(images['labels'].shape, bool)
    for label, (nx, ny) in enumerate(grids):
        s = np.modf(images['uv'][..., 0] * nx * subdivision)[0]
        t = np.modf(images['uv'][..., 1] * ny * subdivision)[0]
        distance = np.minimum.reduce([s, 1 - s, t, 1 - t, np.abs(s - t) / np.sqrt(2)])
        near |= (images['labels'] == label) & (distance < CREASE_WIDTH)
    return near


def _scale_heights(scene, fields, factor):
    """Multiply the heights of ``fields`` in ``scene`` by ``factor`` (through their scale)."""
    params = mi.traverse(scene)
    for field in fields:
        params[f'{field.id()}.scale'] = mi.Float(float(field.scale[0]) * factor)
    params.update()


def _mesh_bytes(mesh):
    params = mi.traverse(mesh)
    return sum(4 * dr.width(params[key]) for key in
               ('vertex_positions', 'vertex_normals', 'vertex_texcoords', 'faces')
               if key in params)


class _Renderer:
    """Renders both sides of the comparisons with the same settings."""

    def __init__(self, variants, passes, spp, log, subdivision):
        self.variants, self.passes, self.spp, self.log = variants, passes, spp, log
        self.subdivision = subdivision  # the finest mesh's, checked before any render
        self.size = None  # (width, height) of the frames rendered
        self.media = False  # the scene has participating media: volpath and hf_volpath

    def integrators(self, kinds):
        aov, path = kinds
        return (mi.load_dict({'type': aov, 'aovs': AOVS}),
                mi.load_dict({'type': path, **self.variants.path_parameters}))

    def render(self, name, scene, shapes, kinds, first_seed, load_seconds, geometry_bytes):
        """``(Side, surface images, path-traced passes)`` of ``scene`` on ``shapes``."""
        self.log(f"{name}: loaded in {load_seconds:.2f} s; rendering the AOVs and "
                 f"{self.passes} x {self.spp} spp")
        aov, path = self.integrators(kinds)
        start = time.perf_counter()
        aovs = np.array(mi.render(scene, integrator=aov, spp=1, seed=0))
        self.size = (aovs.shape[1], aovs.shape[0])
        passes = np.stack([np.array(mi.render(scene, integrator=path, spp=self.spp,
                                              seed=first_seed + k))
                           for k in range(self.passes)])
        side = Side(name, load_seconds, time.perf_counter() - start, geometry_bytes,
                    _peak_rss_bytes())
        return side, _surface_images(aovs, shapes), passes

    def fields(self, setup, perturb):
        """The field side of ``setup``, and the geometry of the fields' meshes."""
        start = time.perf_counter()
        scene = self.variants.load_fields(**setup.field_params())
        # A field in a shapegroup is not among the scene's own: refused as render refuses
        # it (validate had stopped on its id alone, "mi-heightfield: 'field'").
        check_no_instanced_fields(scene)
        by_id = {field.id(): field for field in height_fields(scene)}
        fields = [by_id[key] for key in self.variants.field_ids]
        loaded = time.perf_counter() - start
        _check_mesh_memory(fields, self.subdivision)
        self.media = bool(scene_media(scene))
        geometry = [FieldGeometry.of(field) for field in fields]
        if perturb:
            _scale_heights(scene, fields, 1 + perturb)
        rendered = self.render(f"fields, leaf '{setup.leaf}'", scene, fields,
                               OUR_INTEGRATORS[self.media],
                               0, loaded, sum(field.mipmap.nbytes for field in fields))
        return rendered, geometry

    def meshes(self, setup, geometry):
        start = time.perf_counter()
        meshes = [part.mesh(setup.subdivision) for part in geometry]
        scene = self.variants.load_meshes(dict(zip(self.variants.field_ids, meshes)))
        return self.render(f"meshes, k = {setup.subdivision}", scene, meshes,
                           MITSUBA_INTEGRATORS[self.media], self.passes,
                           time.perf_counter() - start,
                           sum(_mesh_bytes(mesh) for mesh in meshes))

    def compare(self, setup, perturb):
        (field_side, field_images, field_passes), geometry = self.fields(setup, perturb)
        mesh_side, mesh_images, mesh_passes = self.meshes(setup, geometry)
        if not any((images['labels'] >= 0).any() for images in (field_images, mesh_images)):
            raise ValueError(
                f"no camera ray of {self.variants.path} meets a height field before the "
                f"other shapes: validate compares the surfaces that camera rays meet first, "
                f"so fields that other shapes hide from the sensor (inside a box of fog or "
                f"glass, say) cannot be compared; validate a copy of the scene without the "
                f"shapes around the fields, or with the sensor inside them")
        grids = [(part.heights.shape[1] - 1, part.heights.shape[0] - 1) for part in geometry]
        creases = (crease_pixels(field_images, grids, setup.subdivision) |
                   crease_pixels(mesh_images, grids, setup.subdivision))
        return Comparison(setup, field_side, mesh_side,
                          surface_agreement(field_images, mesh_images, creases),
                          noise_agreement(field_passes, mesh_passes, NOISE_TILE))


@dataclass(frozen=True)
class Report:
    """The outcome of :func:`validate`."""
    scene: str
    size: tuple        # film (width, height) in pixels
    passes: int
    spp: int
    perturb: float
    comparisons: tuple
    path_tracers: tuple = ('path', 'hf_path')  # Mitsuba's and ours: volpath in media

    @property
    def passed(self):
        return not any(comparison.failures for comparison in self.comparisons)

    def verdict(self):
        """``PASS`` or ``FAIL`` with what failed."""
        if self.passed:
            return "PASS: every comparison is within its limits"
        text = "FAIL: " + "; ".join(f"{c.setup.title}: {', '.join(c.failures)}"
                                    for c in self.comparisons if c.failures)
        exact, coarse = self.comparisons
        if not exact.failures and coarse.failures:
            k = coarse.setup.subdivision
            text += (f" (the exact comparison passed, so heights and placement agree; a mesh "
                     f"of k = {k} may be the less accurate side on a rough field, its error "
                     f"falling 4x per doubling of k: compare with --subdivision {2 * k})")
        return text

    def markdown(self):
        """The report as Markdown: settings, one column per comparison, the verdict."""
        rows = [(name, *[cell(c) for c in self.comparisons]) for name, cell in _ROWS]
        perturbed = (f"; field heights scaled by {1 + self.perturb:g} (meshes: true heights)"
                     if self.perturb else "")
        return (f"Validation of `{self.scene}`: {self.size[0]} x {self.size[1]} pixels, AOVs "
                f"at 1 spp, path tracing ({' / '.join(f'`{kind}`' for kind in self.path_tracers)}) "
                f"{self.passes} passes x {self.spp} spp per side, "
                f"fields traced exactly (each comparison's leaf, lod_angle 0){perturbed}.\n\n"
                + markdown_table(['', *[c.setup.title for c in self.comparisons]], rows)
                + f"\n**{self.verdict()}**\n")


def _megabytes(count):
    return f"{count / 2 ** 20:.1f} MB"


def _normals(agreement):
    return f"{agreement.within_tolerance:.2%}, {agreement.max_interior:.1e} rad"


# Rows of the report: (label, cell of a Comparison).
_ROWS = (
    ('pixels seeing a field', lambda c: f"{c.surface.pixels:,}"),
    ('hit agreement', lambda c: f"{c.surface.hit_agreement:.3%}"),
    ('depth rel. diff. median / p99 / max',
     lambda c: f"{c.surface.depth_median:.1e} / {c.surface.depth_p99:.1e} / "
               f"{c.surface.depth_max:.1e}"),
    (f'geometric normal < {NORMAL_TOLERANCE:g} rad, max off edges',
     lambda c: _normals(c.surface.geometric_normal)),
    (f'shading normal < {NORMAL_TOLERANCE:g} rad, max off edges',
     lambda c: _normals(c.surface.shading_normal)),
    ('path traced: max / mean tile z, overall z',
     lambda c: f"{c.noise.max_z:.2f} / {c.noise.mean_z:.2f}, {c.noise.overall_z:+.2f}"),
    ('field: load + build / render (s)',
     lambda c: f"{c.field.load_seconds:.2f} / {c.field.render_seconds:.1f}"),
    ('mesh: load + build / render (s)',
     lambda c: f"{c.mesh.load_seconds:.2f} / {c.mesh.render_seconds:.1f}"),
    ('mipmaps / mesh buffers',
     lambda c: f"{_megabytes(c.field.geometry_bytes)} / {_megabytes(c.mesh.geometry_bytes)}"),
    ('peak RSS after field / mesh',
     lambda c: f"{_megabytes(c.field.peak_rss_bytes)} / {_megabytes(c.mesh.peak_rss_bytes)}"),
    ('result', lambda c: 'FAIL: ' + ', '.join(c.failures) if c.failures else 'PASS'),
)


#: Peak memory per triangle of a field's mesh, tessellated and loaded with its BVH (measured:
#: 129 bytes with flat normals, 171 with the bilinear patches' vertices, 257^2 at k = 8).
MESH_BYTES_PER_TRIANGLE = 200


def _check_mesh_memory(fields, subdivision):
    """Refuse a ``subdivision`` whose meshes of ``fields`` would not fit in half the
    machine's memory (``--subdivision`` named, with the largest k that fits): a 4096^2 field
    at k = 8 has 2.1 billion triangles, and NumPy's allocation error named neither the
    option nor the fix."""
    cells = sum((field.mipmap.rows - 1) * (field.mipmap.cols - 1) for field in fields)
    budget = os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2
    needed = 2 * cells * subdivision ** 2 * MESH_BYTES_PER_TRIANGLE
    if needed > budget:
        fits = int(np.sqrt(budget / (2 * cells * MESH_BYTES_PER_TRIANGLE)))
        hint = (f"give --subdivision {fits} or less" if fits >= 1 else
                "the fields' own triangles do not fit either: validate a cropped copy")
        raise ValueError(f"--subdivision {subdivision}: the meshes of the fields ({cells:,} "
                         f"cells) would have {2 * cells * subdivision ** 2:,} triangles, about "
                         f"{needed / 2 ** 30:.0f} GiB, beyond half of this machine's "
                         f"{2 * budget / 2 ** 30:.0f} GiB; {hint}")


def validate(path, variables=None, width=160, passes=16, spp=8, subdivision=8, perturb=0.0,
             log=None):
    """Validate the height fields of scene file ``path`` (see the module docstring).

    ``variables``: the file's ``<default>`` values (strings); ``width``: film width in
    pixels (``None``: the file's); ``log``: called with a line of progress per step.
    Returns a :class:`Report`.
    """
    if passes < 2 or spp < 1 or subdivision < 1:
        raise ValueError(f"validate needs passes >= 2, spp >= 1 and subdivision >= 1, got "
                         f"{passes}, {spp} and {subdivision}")
    variants = SceneVariants(path, width, **(variables or {}))
    for size in variants.film_sizes:
        if min(size) < NOISE_TILE:
            raise ValueError(f"validate compares the passes in tiles of {NOISE_TILE} x "
                             f"{NOISE_TILE} pixels, but the film of {path} renders "
                             f"{size[0]} x {size[1]}; give a larger width (--width)")
    renderer = _Renderer(variants, passes, spp, log or (lambda line: None), subdivision)
    comparisons = tuple(renderer.compare(setup, perturb) for setup in setups(subdivision))
    return Report(str(path), renderer.size, passes, spp, perturb, comparisons,
                  (MITSUBA_INTEGRATORS[renderer.media][1], OUR_INTEGRATORS[renderer.media][1]))
