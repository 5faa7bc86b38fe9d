"""What the package's integrators share: the scene's merged geometry, built once."""

import mitsuba as mi

from ..scene import SceneGeometry


class HeightFieldIntegrator(mi.SamplingIntegrator):
    """A ``mi.SamplingIntegrator`` that traces through :class:`SceneGeometry`."""

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self._geometry = None

    def geometry(self, scene):
        """The :class:`SceneGeometry` of ``scene``, analysed once per scene."""
        if self._geometry is None or self._geometry.scene is not scene:
            self._geometry = SceneGeometry(scene)
            self.prepare(self._geometry)
        return self._geometry

    def prepare(self, geometry):
        """Called once when the integrator first sees a scene (``geometry`` of it)."""
