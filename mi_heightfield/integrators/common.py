"""What the package's integrators share: the scene's merged geometry, built once, the
render loop (:mod:`.render`) and the readers of their parameters."""

import mitsuba as mi

from . import render as render_loop
from ..scene import SceneGeometry

#: The largest ``UInt32``: the bound of depths and sample counts.
UINT32_MAX = 0xffffffff

#: Mitsuba's property types of scalar parameters: (their XML tag, their Python type).
PARAMETER_TYPES = {
    mi.Properties.Type.Bool: ('boolean', 'bool'),
    mi.Properties.Type.Float: ('float', 'float'),
    mi.Properties.Type.Integer: ('integer', 'int'),
    mi.Properties.Type.String: ('string', 'str'),
}


def described(props, name):
    """Parameter ``name`` of ``props`` in words: its type, and its value if a scalar."""
    kind = props.type(name)
    if kind in PARAMETER_TYPES:
        return f"the {PARAMETER_TYPES[kind][0]} {props.get(name)!r}"
    return f"a value of type {kind.name}"


def typed_parameter(props, plugin, name, kind, default, accepted):
    """Parameter ``name`` of ``props`` (``default`` if absent), which must have the property
    type ``kind`` (``mi.Properties.Type``); else a ``TypeError`` naming ``plugin``,
    ``name``, what is ``accepted`` and how to write it."""
    if name not in props:
        return default
    if props.type(name) != kind:
        tag, python_type = PARAMETER_TYPES[kind]
        raise TypeError(f"{plugin}: '{name}' must be {accepted}; write <{tag} name=\"{name}\" "
                        f"value=\"...\"/> in a scene file, a Python {python_type} in a dict "
                        f"(got {described(props, name)})")
    return props.get(name)


def bool_parameter(props, plugin, name, default):
    """The boolean parameter ``name`` of ``props`` (``default`` if absent)."""
    return typed_parameter(props, plugin, name, mi.Properties.Type.Bool, default, 'a boolean')


def string_parameter(props, plugin, name, default):
    """The string parameter ``name`` of ``props`` (``default`` if absent)."""
    return typed_parameter(props, plugin, name, mi.Properties.Type.String, default, 'a string')


def integer_parameter(props, plugin, name, default, low, high, note=''):
    """The integer parameter ``name`` of ``props`` (``default`` if absent), which must lie
    in ``[low, high]``, else a ``ValueError``; ``note``, if any, tells what special values
    mean (in parentheses after the range)."""
    accepted = f"an integer from {low} to {high}" + (f" ({note})" if note else '')
    value = typed_parameter(props, plugin, name, mi.Properties.Type.Integer, default, accepted)
    if value is not None and not low <= value <= high:
        raise ValueError(f"{plugin}: '{name}' must be {accepted}, got {value}")
    return value


class HeightFieldIntegrator(mi.SamplingIntegrator):
    """A ``mi.SamplingIntegrator`` that traces through :class:`SceneGeometry`.

    It accepts ``samples_per_pass`` as Mitsuba's sampling integrators do (the spp of one
    wavefront, 1 or more; by default all of them) and renders with
    :func:`.render.render`. It checks ``samples_per_pass`` and ``hide_emitters`` (which
    Mitsuba's constructor stores) before Mitsuba's constructor reads them, so that a
    mistyped value is refused with this package's message."""

    #: The plugin's name, in messages.
    name = 'heightfield integrator'

    def __init__(self, props=mi.Properties()):
        samples_per_pass = integer_parameter(props, self.name, 'samples_per_pass', None, 1,
                                             UINT32_MAX, 'leave it out: all in one pass')
        bool_parameter(props, self.name, 'hide_emitters', False)
        super().__init__(props)
        self._geometry = None
        self.samples_per_pass = samples_per_pass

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
