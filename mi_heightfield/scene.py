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
* ``media``: trace participating media (``hf_volpath``) only if a shape or a sensor has
  one; without, ``hf_volpath`` traces exactly the kernel of ``hf_path``;
* ``heterogeneous_media``: sample null collisions (delta and ratio tracking) only if a
  medium is not homogeneous; homogeneous media get analytic transmittance.
"""

from dataclasses import dataclass

import drjit as dr
import mitsuba as mi

from .shape import HeightField


def height_fields(scene):
    """The ``heightfield`` shapes of ``scene``."""
    return [shape for shape in scene.shapes() if isinstance(shape, HeightField)]


def scene_media(scene):
    """Every participating medium of ``scene`` with where it is: a list of
    ``(place, medium)``, ``place`` such as ``"shape 'water' (interior)"`` or ``"sensor"``."""
    media = []
    for shape in scene.shapes():
        for side, medium in (('interior', shape.interior_medium()),
                             ('exterior', shape.exterior_medium())):
            if medium is not None:
                media.append((f"shape '{shape.id()}' ({side})", medium))
    for sensor in scene.sensors():
        if sensor.get_medium() is not None:
            media.append((f"sensor '{sensor.id()}'", sensor.get_medium()))
    return media


@dataclass(frozen=True)
class SceneFeatures:
    """What the traced kernels of a scene need (see the module docstring)."""
    embree: bool
    emitters: bool
    media: bool = False
    heterogeneous_media: bool = False

    @staticmethod
    def of(scene):
        media = [medium for _, medium in scene_media(scene)]
        return SceneFeatures(embree=len(scene.shapes()) > len(height_fields(scene)),
                             emitters=len(scene.emitters()) > 0, media=bool(media),
                             heterogeneous_media=any(not medium.is_homogeneous()
                                                     for medium in media))


class SceneGeometry:
    """Nearest-hit and any-hit queries over Embree's shapes and the height fields."""

    def __init__(self, scene):
        self.scene = scene
        self.fields = height_fields(scene)
        self.features = SceneFeatures.of(scene)

    def ray_intersect(self, ray, active=True, coherent=False):
        """Merged ``mi.SurfaceInteraction3f`` of the nearest hit (``t = inf`` on a miss).

        ``coherent`` (a Python bool) tells Embree the rays are coherent, as for camera rays:
        it then traces them as packets (1.7x faster on a grazing view of a terrain mesh)."""
        active = mi.Bool(active)
        if self.features.embree:
            si = self.scene.ray_intersect(ray, mi.RayFlags.All, coherent, active)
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
