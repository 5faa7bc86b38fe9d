"""Scene-level ray queries: Mitsuba's own geometry (Embree) plus every height field.

Mitsuba 3.9.1's ray tracer never calls Python shapes, so the package's integrators ask
:class:`SceneGeometry` instead of ``scene.ray_intersect``: it queries Embree for the
ordinary shapes and then each height field, each only up to the nearest hit found so
far, and returns one merged ``mi.SurfaceInteraction3f``. Shadow rays are any-hit tests
on both. Four or more fields of one kind are traced as one table (:mod:`~mi_heightfield.
field_table`, a table for each kind), each lane walking its own ray's fields; the others
field by field, before the tables, so that a water surface over a terrain's tiles bounds
their walk.

Specialisation: the traced kernel only contains what the scene calls for. The decisions,
made once per scene when the geometry is built, are (see :class:`SceneFeatures`):

* ``embree``: query Embree only if the scene has shapes other than height fields;
* ``emitters``: sample emitters (next-event estimation) only if the scene has any;
* ``media``: trace participating media (``hf_volpath``) only if a shape or a sensor has
  one;
* ``null_surfaces``: a shape's BSDF has a null component (``null``, ``mask``,
  ``thindielectric``), whose crossings ``volpath``'s shadow rays pass and its depth does
  not count, where ``path``'s block and count them; without media or such surfaces
  ``hf_volpath`` traces exactly the kernel of ``hf_path``;
* ``heterogeneous_media``: sample null collisions (delta and ratio tracking) only if a
  medium is not homogeneous; homogeneous media get analytic transmittance.
"""

from dataclasses import dataclass, replace

import drjit as dr
import mitsuba as mi

from .field_table import FieldTable
from .grouping import field_axes, in_direction_order
from .lights import FieldLights, nested_objects
from .shape import HeightField


def height_fields(scene):
    """The ``heightfield`` shapes of ``scene``, each once: a scene file that names a field
    again by a top-level ``<ref>`` lists it twice among its shapes, and it had been
    traced twice per ray."""
    fields = {id(shape): shape for shape in scene.shapes() if isinstance(shape, HeightField)}
    return list(fields.values())


class ShapeGroupError(ValueError):
    """A height field inside a ``shapegroup``, which the package cannot trace."""


def scene_shapes(scene):
    """Every shape of ``scene``, each once: its own (``scene.shapes()``) and those inside
    its ``shapegroup``s (:func:`grouped_shapes`), which ``scene.shapes()`` leaves out (it
    lists their ``instance`` shapes) but whose BSDFs and media the paths meet all the
    same."""
    shapes = {id(shape): shape for shape in scene.shapes()}
    for shape in grouped_shapes(scene):
        shapes.setdefault(id(shape), shape)
    return list(shapes.values())


def grouped_shapes(scene):
    """The shapes inside the shapegroups of ``scene``: those that a shape the scene
    holds holds in turn (of Mitsuba's shapes, only a shapegroup holds shapes). A shape
    also in the scene itself (a top-level one that a group names by a ``<ref>``) is among
    them: ``mi.traverse`` visits it once, where the scene holds it, so its parameters do
    not tell that a group holds it too."""
    shapes = {}
    for holder in nested_objects(scene).values():
        if isinstance(holder, mi.Shape):
            for shape in nested_objects(holder).values():
                if isinstance(shape, mi.Shape):
                    shapes.setdefault(id(shape), shape)
    return list(shapes.values())


def check_no_instanced_fields(scene):
    """Raise :class:`ShapeGroupError` naming the height fields of ``scene`` that sit in a
    ``shapegroup`` (:func:`grouped_shapes`). Mitsuba traces a shapegroup's shapes, through
    its ``instance`` shapes, with Embree alone, which cannot see a height field, so the
    instances of such a field would be silently invisible (also where the scene holds the
    field itself, which then showed once)."""
    grouped = [shape for shape in grouped_shapes(scene) if isinstance(shape, HeightField)]
    if grouped:
        names = ', '.join(f"'{field.id()}'" for field in grouped)
        raise ShapeGroupError(
            f"heightfield {names} is inside a shapegroup: Mitsuba traces a shapegroup's "
            f"instances with Embree alone, which cannot see a height field, so it would be "
            f"invisible; take the field out of the shapegroup and place each copy in the "
            f"scene itself, one heightfield per placement, each with its own to_world")


def scene_media(scene):
    """Every participating medium of ``scene`` with where it is: a list of
    ``(place, medium)``, ``place`` such as ``"shape 'water' (interior)"``, ``"a shape
    without an id (exterior)"`` or ``"sensor 'camera'"`` (the shapes of shapegroups
    included, :func:`scene_shapes`)."""
    media = []
    for shape in scene_shapes(scene):
        for side, medium in (('interior', shape.interior_medium()),
                             ('exterior', shape.exterior_medium())):
            if medium is not None:
                media.append((f"{_named('shape', shape)} ({side})", medium))
    for sensor in scene.sensors():
        if sensor.get_medium() is not None:
            media.append((_named('sensor', sensor), sensor.get_medium()))
    return media


def _named(kind, plugin):
    """``kind`` and the id of ``plugin``, or that it has none (it had read ``shape ''``)."""
    return f"{kind} '{plugin.id()}'" if plugin.id() else f"a {kind} without an id"


@dataclass(frozen=True)
class SceneFeatures:
    """What the traced kernels of a scene need (see the module docstring)."""
    embree: bool
    emitters: bool
    media: bool = False
    heterogeneous_media: bool = False
    null_surfaces: bool = False

    @staticmethod
    def of(scene):
        media = [medium for _, medium in scene_media(scene)]
        return SceneFeatures(embree=any(not isinstance(shape, HeightField)
                                        for shape in scene.shapes()),
                             emitters=len(scene.emitters()) > 0, media=bool(media),
                             heterogeneous_media=any(not medium.is_homogeneous()
                                                     for medium in media),
                             null_surfaces=any(mi.has_flag(shape.bsdf().flags(),
                                                           mi.BSDFFlags.Null)
                                               for shape in scene_shapes(scene)))

    def from_sensor_in(self, medium):
        """These features for a render from a sensor in ``medium`` (``None``: in none). A
        sensor given to ``render()`` need not be one of the scene's, whose media :meth:`of`
        sees: its medium must be traced all the same, as ``volpath`` traces it."""
        if medium is None:
            return self
        return replace(self, media=True, heterogeneous_media=self.heterogeneous_media
                       or not medium.is_homogeneous())


def scene_members(scene):
    """The objects ``scene`` is made of that decide its :class:`SceneAnalysis`: its shapes,
    emitters and sensors."""
    return (*scene.shapes(), *scene.emitters(), *scene.sensors())


class SceneAnalysis:
    """What :class:`SceneGeometry` learns of a scene once: its height fields and its
    :class:`SceneFeatures`, with the members they were learnt from (:func:`scene_members`),
    by which the scene is recognised without a reference to it. The scene holds its
    integrator, which keeps the analysis: a reference back to the scene would make a cycle
    through the scene's C++ side, which Python's collector cannot see, and the scene, its
    fields and their mipmaps would never be freed. (A plain class: Dr.Jit would traverse a
    dataclass held by the integrator into the state of its symbolic loops, the fields'
    heights included.)"""

    def __init__(self, scene):
        check_no_instanced_fields(scene)
        self.members = scene_members(scene)
        self.fields = height_fields(scene)
        self.features = SceneFeatures.of(scene)
        self.lights = FieldLights(scene, self.fields)
        self._tables = []
        self._groups = self._versions = None  # the tables' fields, as of these versions

    def field_tables(self):
        """The :class:`FieldTable` of each group of fields that suits one, as they are now
        (made anew after an update; :meth:`FieldTable.groups`), numbered in order."""
        versions = [field.geometry_version for field in self.fields]
        if versions != self._versions:  # 1024 tiles take 0.1 s to sort: once per update
            self._groups, self._versions = FieldTable.groups(self.fields), versions
        kept = [next((table for table in self._tables
                      if table.number == number and table.describes(members)), None)
                for number, members in enumerate(self._groups)]
        self._tables = [table for table in kept if table]  # stale ones freed before new ones
        self._tables = [table or FieldTable(members, number) for number, (table, members)
                        in enumerate(zip(kept, self._groups))]
        return self._tables

    def describes(self, scene):
        """Whether this is the analysis of ``scene``: one made of the very same members
        (which the analysis keeps alive, so that no other object can take their place)."""
        members = scene_members(scene)
        return len(members) == len(self.members) and all(
            mine is theirs for mine, theirs in zip(self.members, members))


class SceneReach:
    """The scene's bounding sphere as it is now, for the samples of its infinite emitters
    (environment, ``directional``), whose shadow rays must leave it.

    Mitsuba 3.9.1's infinite emitters end a sample's shadow ray at twice the radius of the
    bounding sphere they last saw (or of the point's distance from its centre): a
    ``directional`` light that of the load (its scene is set once), an environment that of
    the update before the last (the scene hands it its bounds before recomputing them). A
    field grown by an update outgrew their shadow rays, which then ended inside the scene:
    scaled 150x, rays from its centre 2.9 units long where 427 were needed, and the field's
    shadows went missing. :meth:`extended` lengthens such rays to the scene's present
    sphere, as Mitsuba would have computed it (radius ``(1 + RayEpsilon)`` times the
    box's), and leaves every other sample's bits alone."""

    def __init__(self, emitters, centre, radius):
        self.emitters = emitters
        self.centre = centre
        self.radius = radius

    @staticmethod
    def of(scene):
        """The reach of ``scene`` (its centre and radius opaque: no kernel is compiled
        again when they change), or None where it has no infinite emitter."""
        infinite = [emitter for emitter in scene.emitters()
                    if mi.has_flag(emitter.flags(), mi.EmitterFlags.Infinite)]
        box = scene.bbox()
        if not infinite or not box.valid():
            return None
        sphere = box.bounding_sphere()
        return SceneReach([mi.EmitterPtr(emitter) for emitter in infinite],
                          mi.Point3f(*(dr.opaque(mi.Float, c) for c in sphere.center)),
                          dr.opaque(mi.Float, sphere.radius * (1 + mi.math.RayEpsilon)))

    def extended(self, ref, ds):
        """``ds``, a sample of the scene's emitters seen from ``ref``, with the shadow ray
        of an infinite emitter's sample ending beyond the scene's present bounding sphere
        where it ended before (well within it: by more than float rounding)."""
        infinite = mi.Bool(False)
        for emitter in self.emitters:
            infinite |= ds.emitter == emitter
        far = 2 * dr.maximum(self.radius, dr.norm(ref.p - self.centre))
        short = infinite & (ds.dist < far * (1 - 2.0 ** -10))
        ds.p = dr.select(short, dr.fma(ds.d, far, ref.p), ds.p)
        ds.dist = dr.select(short, far, ds.dist)
        return ds


class SceneGeometry:
    """Nearest-hit and any-hit queries over Embree's shapes and the height fields of
    ``scene`` (its :class:`SceneAnalysis`, made here unless given)."""

    def __init__(self, scene, analysis=None):
        analysis = analysis or SceneAnalysis(scene)
        self.scene = scene
        self.fields = analysis.fields
        self.features = analysis.features
        self.lights = analysis.lights
        self.lights.prepare()
        self.reach = SceneReach.of(scene)
        self.tables = analysis.field_tables()
        self.loose_fields = self._outside(self.tables)  # traced one by one

    def _outside(self, tables):
        """The scene's fields that none of ``tables`` holds."""
        tabled = {id(field) for table in tables for field in table.fields}
        return [field for field in self.fields if id(field) not in tabled]

    def prepare_view(self, view):
        """Make the horizon tables of ``view`` (a :class:`~mi_heightfield.horizon.
        PinholeView`) for the fields traced one by one, which start its rays at their
        bounds, now rather than where a kernel is being traced."""
        for field in self.loose_fields:
            field.horizon_table(view)

    def ray_intersect(self, ray, active=True, coherent=False, view=None):
        """Merged ``mi.SurfaceInteraction3f`` of the nearest hit (``t = inf`` on a miss).

        ``coherent`` (a Python bool) tells Embree the rays are coherent, as for camera rays:
        it then traces them as packets (1.7x faster on a grazing view of a terrain mesh).
        ``view`` (a :class:`~mi_heightfield.horizon.PinholeView`, camera rays) starts the
        fields' traversals of the rays through its position at their horizon tables'
        bounds."""
        return self.surface_interaction(ray, self.ray_intersect_preliminary(ray, active,
                                                                            coherent, view))

    def ray_intersect_preliminary(self, ray, active=True, coherent=False, view=None):
        """The nearest hit as a ``mi.PreliminaryIntersection3f`` (of Embree's shape or of a
        height field, its ``shape``; ``t = inf`` on a miss): what a path needs to keep of
        a hit to compute its :meth:`surface_interaction` later."""
        active = mi.Bool(active)
        if self.features.embree:
            pi = self.scene.ray_intersect_preliminary(ray, coherent, active)
        else:
            pi = dr.zeros(mi.PreliminaryIntersection3f, dr.width(ray.o))
            pi.t = mi.Float(dr.inf)
        nearest = dr.select(active & pi.is_valid(), pi.t, ray.maxt)
        # The fields beside the table first: a water surface over the tiles then bounds
        # the walk of the tiles under it (1.05-1.07x as fast a frame as the table first).
        for field in self.loose_fields:
            def nearer(ray, nearest, pi, active, field=field):
                hit = field.ray_intersect_preliminary(mi.Ray3f(ray, nearest), active=active,
                                                      view=view)
                closer = active & dr.isfinite(hit.t) & (hit.t < nearest)
                return dr.select(closer, hit.t, nearest), dr.select(closer, hit, pi)

            nearest, pi = self._where_met(field, ray, nearest, active, nearer, (nearest, pi))
        for table in self.tables:
            hit, on_field = table.nearest(ray, nearest, active)
            pi = dr.select(active & hit, on_field, pi)
            nearest = dr.select(active & hit, on_field.t, nearest)
        return pi

    def _where_met(self, field, ray, tmax, active, query, kept):
        """``query(ray, *kept, active)``, the ``kept`` values updated by ``field``'s answer
        for ``ray`` within ``tmax``; in a scene of several fields, only in the packets
        where an ``active`` ray may meet the field's box (:meth:`~mi_heightfield.shape.
        HeightField.may_meet`), ``kept`` elsewhere.

        Every field's traversal runs in every packet otherwise, and its set-up (the ray in
        float64 grid space, its entry into the box) costs about what a field's whole
        traversal does for rays that miss it. The branch returns ``kept`` where it is
        skipped, never values made inside it (Dr.Jit 1.5.0 emits a constant first made in a
        branch inside that branch, and code after it that uses the constant fails LLVM's
        verification). A scene of one field keeps its kernels without the test."""
        if len(self.fields) == 1:
            return query(ray, *kept, active)
        return dr.if_stmt(args=(ray, *kept, active), cond=active & field.may_meet(ray, tmax),
                          true_fn=query, false_fn=lambda ray, *kept: kept[:-1],
                          label='heightfield_where_met')

    def ray_intersect_grouped(self, ray, active):
        """:meth:`ray_intersect_preliminary` of an evaluated wavefront, outside symbolic
        loops, its rays traced in an order grouped by direction (:mod:`~mi_heightfield.
        grouping`): the same hits, sooner."""
        return in_direction_order(self.ray_intersect_preliminary, ray, active,
                                  field_axes(self.fields))

    def ray_test_grouped(self, ray, active):
        """:meth:`ray_test` of an evaluated wavefront, as :meth:`ray_intersect_grouped`."""
        return in_direction_order(self.ray_test, ray, active, field_axes(self.fields))

    def surface_interaction(self, ray, pi):
        """``mi.SurfaceInteraction3f`` of the hits ``pi`` (:meth:`ray_intersect_preliminary`
        of ``ray``): Mitsuba's for Embree's shapes, the height field's for its own (a
        table's for all its fields at once, unless their hits carry derivatives)."""
        tables = [table for table in self.tables if table.interacts_for(ray)]
        one_by_one = self._outside(tables)
        on_field = [pi.shape == mi.ShapePtr(field) for field in one_by_one]
        on_table = [table.hits(pi) for table in tables]
        elsewhere = pi.is_valid()
        for mask in on_field + on_table:
            elsewhere &= ~mask
        if self.features.embree:
            si = pi.compute_surface_interaction(ray, mi.RayFlags.All, elsewhere)
        else:
            si = dr.zeros(mi.SurfaceInteraction3f, dr.width(ray.o))
            si.t = mi.Float(dr.inf)
            si.wi = -ray.d
            si.time = ray.time
            si.wavelengths = ray.wavelengths
        for table, mask in zip(tables, on_table):
            def on_table_of(ray, pi, si, mask, table=table):
                return (dr.select(mask, table.surface_interaction(ray, pi, mask), si),)

            si, = self._where_hit(ray, pi, si, mask, on_table_of)
        for field, mask in zip(one_by_one, on_field):
            def on(ray, pi, si, mask, field=field):
                hit = field.compute_surface_interaction(ray, pi, active=mask)
                return (dr.select(mask, hit, si),)

            si, = self._where_hit(ray, pi, si, mask, on)
        return si

    def _where_hit(self, ray, pi, si, mask, interaction):
        """``interaction(ray, pi, si, mask)``, a field's surface interactions of the hits
        ``pi`` where ``mask`` (merged into ``si``); in a scene of several fields only in
        the packets where some lane hit that field (as :meth:`_where_met` skips
        traversals)."""
        if len(self.fields) == 1:
            return interaction(ray, pi, si, mask)
        return dr.if_stmt(args=(ray, pi, si, mask), cond=mask, true_fn=interaction,
                          false_fn=lambda ray, pi, si, mask: (si,),
                          label='heightfield_where_hit')

    def sample_emitter_direction(self, ref, sample, active=True):
        """A direction from ``ref`` towards a point on one of the scene's emitters, chosen
        with the 2-D ``sample``, visibility not tested: ``scene.sample_emitter_direction``,
        with the height fields' area lights sampled on their surfaces (:mod:`..lights`)."""
        ds, weight = self.lights.sample_direction(self.scene, ref, sample, active)
        return (ds if self.reach is None else self.reach.extended(ref, ds)), weight

    def pdf_emitter_direction(self, ref, ds, active=True):
        """The density of :meth:`sample_emitter_direction` from ``ref`` for ``ds``."""
        return self.lights.pdf_direction(self.scene, ref, ds, active)

    def past_emitters(self, ray, si, active=True):
        """``(ray, si)`` with ``si``, the nearest hits of ``ray``, moved past the shapes that
        carry an area emitter: where a hit is on one, the ray is spawned on along its
        direction from there, until it meets a surface that emits nothing or leaves the
        scene, as Mitsuba's ``path`` and ``volpath`` skip the emitters a camera ray meets
        with ``hide_emitters`` (``skip_area_emitters``), height fields with area lights
        among them."""
        if not ((self.features.embree or self.lights) and self.features.emitters):
            return ray, si

        def on_emitter(si, active):
            return active & si.is_valid() & (si.shape.emitter() != None)  # noqa: E711

        def skip(ray, si, active):
            ray = dr.select(active, si.spawn_ray(ray.d), ray)
            si = dr.select(active, self.ray_intersect(ray, active), si)
            return ray, si, on_emitter(si, active)

        ray, si, _ = dr.while_loop(state=(mi.Ray3f(ray), si, on_emitter(si, active)),
                                   cond=lambda ray, si, active: active, body=skip,
                                   label='past_emitters')
        return ray, si

    def ray_test(self, ray, active=True):
        """Does anything (a shape or a height field) block ``ray`` within its ``maxt``?"""
        active = mi.Bool(active)
        blocked = self.scene.ray_test(ray, active) if self.features.embree else mi.Bool(False)
        for field in self.loose_fields:
            def blocked_by(ray, blocked, active, field=field):
                return (blocked | field.ray_test(ray, active=active & ~blocked),)

            blocked, = self._where_met(field, ray, ray.maxt, active & ~blocked, blocked_by,
                                       (blocked,))
        for table in self.tables:
            blocked |= table.blocked(ray, active & ~blocked)
        return blocked
