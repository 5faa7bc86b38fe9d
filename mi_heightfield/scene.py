"""Scene-level ray queries: Mitsuba's own geometry (Embree) plus every height field.

Mitsuba 3.9.1's ray tracer never calls Python shapes, so the package's integrators ask
:class:`SceneGeometry` instead of ``scene.ray_intersect``: it queries Embree for the
ordinary shapes and then each height field, each only up to the nearest hit found so
far, and returns one merged ``mi.SurfaceInteraction3f``. Shadow rays are any-hit tests
on both.

Specialisation: the traced kernel only contains what the scene calls for. The decisions,
made once per scene when the geometry is built, are (see :class:`SceneFeatures`):

* ``embree``: query Embree only if the scene has shapes other than height fields;
* ``emitters``: sample emitters (next-event estimation) only if the scene has any;
* ``fields_below``: height fields that rays can reach from below (a transmissive BSDF on
  the field, a sensor or emitter under it) get minimum bounds; the others do not build
  or read them (:meth:`mi_heightfield.shape.HeightField.rays_from_below`).
"""

from dataclasses import dataclass

import numpy as np
import drjit as dr
import mitsuba as mi

from .shape import HeightField


def height_fields(scene):
    """The ``heightfield`` shapes of ``scene``."""
    return [shape for shape in scene.shapes() if isinstance(shape, HeightField)]


def _positions(objects):
    """World-space origins of sensors and of emitters at a finite position."""
    points = []
    for obj in objects:
        if isinstance(obj, mi.Emitter) and mi.has_flag(obj.flags(), mi.EmitterFlags.Infinite):
            continue  # environment, directional: light arrives from outside the scene
        shape = obj.get_shape() if hasattr(obj, 'get_shape') else None
        if shape is not None:
            points.append(shape.bbox().center())
            continue
        params = mi.traverse(obj)
        for key in ('to_world', 'position'):
            if key in params:
                value = params[key]
                points.append(value.translation() if hasattr(value, 'translation') else value)
    return [np.array(p, dtype=np.float64).ravel()[:3] for p in points]


def _transmissive(field):
    return mi.has_flag(field.bsdf().flags(), mi.BSDFFlags.Transmission)


@dataclass(frozen=True)
class SceneFeatures:
    """What the traced kernels of a scene need (see the module docstring)."""
    embree: bool
    emitters: bool
    fields_below: tuple

    @staticmethod
    def of(scene):
        fields = height_fields(scene)
        points = _positions(list(scene.sensors()) + list(scene.emitters()))
        below = tuple(i for i, field in enumerate(fields)
                      if _transmissive(field) or any(field.is_below(p) for p in points))
        return SceneFeatures(embree=len(scene.shapes()) > len(fields),
                             emitters=len(scene.emitters()) > 0, fields_below=below)


class SceneGeometry:
    """Nearest-hit and any-hit queries over Embree's shapes and the height fields."""

    def __init__(self, scene):
        self.scene = scene
        self.fields = height_fields(scene)
        self.features = SceneFeatures.of(scene)
        for index in self.features.fields_below:
            self.fields[index].rays_from_below()

    def ray_intersect(self, ray, active=True):
        """Merged ``mi.SurfaceInteraction3f`` of the nearest hit (``t = inf`` on a miss)."""
        active = mi.Bool(active)
        if self.features.embree:
            si = self.scene.ray_intersect(ray, mi.RayFlags.All, False, active)
        else:
            si = dr.zeros(mi.SurfaceInteraction3f, dr.width(ray.o))
            si.t = mi.Float(dr.inf)
            si.wi = -ray.d
            si.time = ray.time
            si.wavelengths = ray.wavelengths
        nearest = dr.select(active & si.is_valid(), si.t, ray.maxt)
        for field in self.fields:
            pi = field.ray_intersect_preliminary(mi.Ray3f(ray, nearest), active=active)
            closer = active & dr.isfinite(pi.t) & (pi.t < nearest)
            si = dr.select(closer, field.compute_surface_interaction(ray, pi, active=closer), si)
            nearest = dr.select(closer, pi.t, nearest)
        return si

    def ray_test(self, ray, active=True):
        """Does anything (a shape or a height field) block ``ray`` within its ``maxt``?"""
        active = mi.Bool(active)
        blocked = self.scene.ray_test(ray, active) if self.features.embree else mi.Bool(False)
        for field in self.fields:
            blocked |= field.ray_test(ray, active=active & ~blocked)
        return blocked
