"""What the package's integrators share: the scene's merged geometry, built once, and
the render loop (:mod:`.render`)."""

import mitsuba as mi

from . import render as render_loop
from ..scene import SceneGeometry


class HeightFieldIntegrator(mi.SamplingIntegrator):
    """A ``mi.SamplingIntegrator`` that traces through :class:`SceneGeometry`.

    It accepts ``samples_per_pass`` as Mitsuba's sampling integrators do (the spp of one
    wavefront; by default all of them) and renders with :func:`.render.render`."""

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self._geometry = None
        samples_per_pass = props.get('samples_per_pass', -1)
        if samples_per_pass == 0 or samples_per_pass < -1:
            raise ValueError(f"{type(self).__name__}: 'samples_per_pass' must be >= 1 "
                             f"(or -1: all samples in one pass), got {samples_per_pass}")
        self.samples_per_pass = None if samples_per_pass == -1 else samples_per_pass

    def wavefront(self, scene, sampler):
        """The most samples one pass of ``scene`` drawn from ``sampler`` may hold
        (:func:`.render.pass_layout`): the render loop's limit, lower where the
        integrator keeps state per sample."""
        return render_loop.WAVEFRONT_LIMIT

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        return render_loop.render(self, scene, sensor, seed, spp, develop, evaluate,
                                  self.samples_per_pass)

    def geometry(self, scene):
        """The :class:`SceneGeometry` of ``scene``, analysed once per scene."""
        if self._geometry is None or self._geometry.scene is not scene:
            self._geometry = SceneGeometry(scene)
            self.prepare(self._geometry)
        return self._geometry

    def prepare(self, geometry):
        """Called once when the integrator first sees a scene (``geometry`` of it)."""
