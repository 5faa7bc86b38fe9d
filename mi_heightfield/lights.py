"""Emitter sampling in scenes whose height fields carry area lights.

Mitsuba's ``area`` emitter samples a point of its shape and evaluates that sample's density
by calling the shape from C++ (``sample_direction``, ``pdf_direction``), which never
reaches a shape written in Python: on a height field it would sample the one degenerate
triangle of the ``mi.Mesh`` the field is to Mitsuba. The scene's two emitter-sampling
queries are therefore made here as Mitsuba's ``Scene`` makes them (an emitter chosen by
``scene.sample_emitter``, with the same reused sample and the same discrete
probabilities), and a light on a field samples the field's own surface with the strategy
of Mitsuba's area light: by area (:meth:`HeightField.sample_direction`, on the leaf's
surface) for a uniform radiance, by the radiance texture's own distribution over ``uv``
(:meth:`HeightField.position_at`) for a spatially varying one, so that a field glowing in
a few places (lava) is sampled where it glows. The radiance of a sample is the emitter's
``eval_direction``, which reads the texture at the point's ``uv`` and needs no shape;
what a ray sees where it hits the field (``si.emitter(scene).eval(si)``, one-sided towards
the field's normal) is Mitsuba's own. Scenes without such lights ask Mitsuba's scene
directly, in the same kernels as before.
"""

import drjit as dr
import mitsuba as mi

from .shape import direction_towards, per_solid_angle


class FieldLights:
    """The area emitters the height fields ``fields`` of ``scene`` carry, each with its
    index among the scene's emitters (what ``scene.sample_emitter`` returns). A plain class
    holding no reference to the scene (see :class:`~mi_heightfield.scene.SceneAnalysis`)."""

    def __init__(self, scene, fields):
        emitters = list(scene.emitters())
        self.lights = [FieldLight(field, _index_of(field.emitter(), emitters))
                       for field in fields if field.emitter() is not None]

    def __bool__(self):
        return bool(self.lights)

    def prepare(self):
        """Build what the lights sample from, outside the integrators' symbolic loops (after
        an update of a field, its distribution of points by area)."""
        for light in self.lights:
            if not light.by_texture:
                light.field.position_distribution()

    def sample_direction(self, scene, ref, sample, active):
        """``scene.sample_emitter_direction(ref, sample, False, active)``, with the fields'
        lights sampled on their surfaces: ``(ds, radiance / density)``."""
        if not self.lights:
            return scene.sample_emitter_direction(ref, sample, False, active)
        active = mi.Bool(active)
        index, weight, reused = scene.sample_emitter(sample.x, active)
        sample = mi.Point2f(reused, sample.y)
        on_fields = [active & (index == light.index) for light in self.lights]
        elsewhere = active & ~_any(on_fields)
        emitter = dr.gather(mi.EmitterPtr, scene.emitters_dr(), index, elsewhere)
        ds, spectrum = emitter.sample_direction(ref, sample, elsewhere)
        for light, on_field in zip(self.lights, on_fields):
            field_ds, field_spectrum = light.sample_direction(ref, sample, on_field)
            ds = dr.select(on_field, field_ds, ds)
            spectrum = dr.select(on_field, field_spectrum, spectrum)
        ds.pdf *= scene.pdf_emitter(index, active)
        return ds, spectrum * weight

    def pdf_direction(self, scene, ref, ds, active):
        """``scene.pdf_emitter_direction(ref, ds, active)``: the solid-angle density with
        which :meth:`sample_direction` from ``ref`` gives ``ds``."""
        if not self.lights:
            return scene.pdf_emitter_direction(ref, ds, active)
        active = mi.Bool(active)
        on_fields = [active & (ds.emitter == mi.EmitterPtr(light.emitter))
                     for light in self.lights]
        pdf = scene.pdf_emitter_direction(ref, ds, active & ~_any(on_fields))
        for light, on_field in zip(self.lights, on_fields):
            field_pdf = light.pdf_direction(ref, ds, on_field) * \
                scene.pdf_emitter(mi.UInt32(light.index), on_field)
            pdf = dr.select(on_field, field_pdf, pdf)
        return pdf


class FieldLight:
    """The area light of ``field``, the ``index``-th of the scene's emitters, sampled as
    Mitsuba's ``area`` emitter samples its shape (see the module docstring)."""

    def __init__(self, field, index):
        self.field = field
        self.emitter = field.emitter()
        self.index = index
        self.radiance = radiance_texture(self.emitter)
        self.by_texture = self.radiance.is_spatially_varying()

    def sample_direction(self, ref, sample, active):
        """``(ds, radiance / density)`` of a point of the field seen from ``ref``; zero
        where the field faces away from ``ref``."""
        if self.by_texture:
            uv, uv_pdf = self.radiance.sample_position(sample, active)
            active = active & (uv_pdf != 0)
            ds = direction_towards(self.field.position_at(uv, uv_pdf, ref.time, active),
                                   ref)
        else:
            ds = self.field.sample_direction(ref, sample, active)
        active &= (dr.dot(ds.d, ds.n) < 0) & (ds.pdf != 0)
        ds.emitter = mi.EmitterPtr(self.emitter)
        radiance = self.emitter.eval_direction(ref, ds, active)
        return ds, dr.select(active, radiance / ds.pdf, 0)

    def pdf_direction(self, ref, ds, active):
        """The solid-angle density of :meth:`sample_direction` from ``ref`` for ``ds`` (one
        on the field): one-sided, as the area light's."""
        active &= dr.dot(ds.d, ds.n) < 0
        if self.by_texture:
            uv_pdf = self.radiance.pdf_position(ds.uv, active)
            position = self.field.position_at(ds.uv, uv_pdf, ds.time, active)
            pdf = position.pdf * per_solid_angle(ds)
        else:
            pdf = self.field.pdf_direction(ref, ds, active)
        return dr.select(active, pdf, 0)


class _NestedObjects(mi.TraversalCallback):
    """The objects that a Mitsuba object's ``traverse`` puts, by name (its values are
    left out)."""

    def __init__(self):
        super().__init__()
        self.objects = {}

    def put(self, name, value, *flags):
        if isinstance(value, mi.Object):
            self.objects[name] = value


def nested_objects(plugin):
    """The objects that the Mitsuba object ``plugin``'s ``traverse`` puts, by name."""
    nested = _NestedObjects()
    plugin.traverse(nested)
    return nested.objects


def radiance_texture(emitter):
    """The radiance texture of the area light ``emitter``: the object its ``traverse``
    puts as ``radiance`` (Mitsuba 3.9.1's Python bindings give it no accessor). Not
    through the parameters of ``mi.traverse``, which name only the objects that hold
    values: the default radiance of the spectral variants, a D65 spectrum, holds none of
    its own (only its nested spectrum does)."""
    return nested_objects(emitter)['radiance']


def copied_area_light(emitter):
    """A new ``area`` emitter with the radiance texture (the same object) and the sampling
    weight of the area light ``emitter``: an emitter belongs to one shape, so the mesh of a
    field that carries one (:mod:`mi_heightfield.validate`) needs a light of its own."""
    return mi.load_dict({'type': 'area', 'radiance': radiance_texture(emitter),
                         'sampling_weight': float(mi.traverse(emitter)['sampling_weight'])})


def _any(masks):
    """The union of ``masks`` (a non-empty list of ``mi.Bool``)."""
    union = masks[0]
    for mask in masks[1:]:
        union = union | mask
    return union


def _index_of(emitter, emitters):
    """The position of ``emitter`` (by identity) in the scene's list ``emitters``."""
    for position, candidate in enumerate(emitters):
        if candidate is emitter:
            return position
    raise ValueError(f"the area emitter {emitter} of a height field is not among the scene's "
                     f"emitters")
