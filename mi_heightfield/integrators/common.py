"""What the package's integrators share: the scene's merged geometry, built once, and the
render loop (:mod:`.render`)."""

import mitsuba as mi

from . import render as render_loop
from ..parameters import UINT32_MAX, bool_parameter, integer_parameter
from ..scene import SceneAnalysis, SceneGeometry


class HeightFieldIntegrator(mi.SamplingIntegrator):
    """A ``mi.SamplingIntegrator`` that traces through :class:`SceneGeometry`.

    It accepts ``samples_per_pass`` as Mitsuba's sampling integrators do (the spp of one
    wavefront, 1 or more; by default all of them) and renders with
    :func:`.render.render`; it differentiates renders a pass at a time
    (:func:`.render.differentiated_passes`), which bounds the memory of naive AD. It
    checks ``samples_per_pass`` and ``hide_emitters`` (which Mitsuba's constructor stores)
    before Mitsuba's constructor reads them, so that a mistyped value is refused with this
    package's message."""

    #: The plugin's name, in messages.
    name = 'heightfield integrator'
    #: The :class:`~mi_heightfield.horizon.PinholeView` of the pass being rendered (set by
    #: :func:`.render.render_pass`), whose camera rays the fields may start late; ``None``
    #: outside a pass, or for a camera whose rays do not share an origin.
    camera_view = None

    def __init__(self, props=mi.Properties()):
        samples_per_pass = integer_parameter(props, self.name, 'samples_per_pass', None, 1,
                                             UINT32_MAX, 'leave it out: all in one pass')
        bool_parameter(props, self.name, 'hide_emitters', False)
        super().__init__(props)
        self._analysis = None
        self.samples_per_pass = samples_per_pass

    def wavefront(self, scene, sampler):
        """The most samples one pass of ``scene`` drawn from ``sampler`` may hold
        (:func:`.render.pass_layout`): the render loop's limit, lower where the
        integrator keeps state per sample."""
        return render_loop.WAVEFRONT_LIMIT

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        return render_loop.render(self, scene, sensor, seed, spp, develop, evaluate,
                                  self.samples_per_pass)

    def image_channels(self, image):
        """The channels of a developed ``image`` that a render returns (all of them here),
        differentiated renders' passes too."""
        return image

    def render_forward(self, scene, params=None, sensor=0, seed=0, spp=0):
        return render_loop.render_forward(self, scene, sensor, seed, spp,
                                          self.samples_per_pass)

    def render_backward(self, scene, params, grad_in, sensor=0, seed=0, spp=0):
        render_loop.render_backward(self, scene, grad_in, sensor, seed, spp,
                                    self.samples_per_pass)

    def geometry(self, scene):
        """The :class:`SceneGeometry` of ``scene``, analysed once per scene. Only the
        analysis is kept (:class:`SceneAnalysis`), not the scene, which holds its
        integrator: the two would never be freed."""
        seen = self._analysis is not None and self._analysis.describes(scene)
        if not seen:
            self._analysis = SceneAnalysis(scene)
        geometry = SceneGeometry(scene, self._analysis)
        if not seen:
            self.prepare(geometry)
        return geometry

    def prepare(self, geometry):
        """Called once when the integrator first sees a scene (``geometry`` of it)."""
