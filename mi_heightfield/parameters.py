"""Typed plugin parameters: the readers every plugin of the package takes its scalar
parameters from.

They hold a parameter to Mitsuba's own typing of ``mi.Properties`` (a boolean must be a
``<boolean>`` / Python ``bool``, an integer an ``<integer>`` / ``int``, a string a
``<string>`` / ``str``; a number may be written as a ``<float>`` or an ``<integer>``, as
Mitsuba's plugins allow), so that ``compaction: 'false'`` is refused rather than read as
true, and they name the plugin, the parameter, what it accepts and how to write it.
"""

import mitsuba as mi

#: The largest ``UInt32``: the bound of depths and sample counts.
UINT32_MAX = 0xffffffff

#: Mitsuba's property types of scalar parameters: (their XML tag, their Python type).
PARAMETER_TYPES = {
    mi.Properties.Type.Bool: ('boolean', 'bool'),
    mi.Properties.Type.Float: ('float', 'float'),
    mi.Properties.Type.Integer: ('integer', 'int'),
    mi.Properties.Type.String: ('string', 'str'),
}
#: How a scene file writes a parameter of a property type, and the Python type of a dict's.
WRITTEN_AS = {
    **{kind: (f'<{tag} name="{{name}}" value="..."/>', python_type)
       for kind, (tag, python_type) in PARAMETER_TYPES.items()},
    mi.Properties.Type.Transform: ('<transform name="{name}">...</transform>',
                                   'mi.ScalarTransform4f'),
}


class ParameterError(TypeError, ValueError):
    """A plugin parameter has the wrong type or a value out of its range (a ``TypeError``
    and a ``ValueError``, so that either catches it)."""


def described(props, name):
    """Parameter ``name`` of ``props`` in words: its type, and its value if a scalar."""
    kind = props.type(name)
    if kind in PARAMETER_TYPES:
        return f"the {PARAMETER_TYPES[kind][0]} {props.get(name)!r}"
    return f"a value of type {kind.name}"


def typed_parameter(props, plugin, name, kinds, default, accepted, error=ParameterError):
    """Parameter ``name`` of ``props`` (``default`` if absent), whose property type must be
    one of ``kinds`` (``mi.Properties.Type``, the first of them the one to write); else an
    ``error`` naming ``plugin``, ``name``, what is ``accepted`` and how to write it."""
    if name not in props:
        return default
    if props.type(name) not in kinds:
        element, python_type = WRITTEN_AS[kinds[0]]
        raise error(f"{plugin}: '{name}' must be {accepted}; write {element.format(name=name)} "
                    f"in a scene file, a Python {python_type} in a dict "
                    f"(got {described(props, name)})")
    return props.get(name)


def bool_parameter(props, plugin, name, default, error=ParameterError):
    """The boolean parameter ``name`` of ``props`` (``default`` if absent)."""
    return typed_parameter(props, plugin, name, (mi.Properties.Type.Bool,), default,
                           'a boolean', error)


def string_parameter(props, plugin, name, default, error=ParameterError):
    """The string parameter ``name`` of ``props`` (``default`` if absent)."""
    return typed_parameter(props, plugin, name, (mi.Properties.Type.String,), default,
                           'a string', error)


def real_parameter(props, plugin, name, default, error=ParameterError):
    """The number ``name`` of ``props`` as a Python float (``default`` if absent); an
    integer is a number too."""
    value = typed_parameter(props, plugin, name,
                            (mi.Properties.Type.Float, mi.Properties.Type.Integer), default,
                            'a number', error)
    return None if value is None else float(value)


def transform_parameter(props, plugin, name, default, error=ParameterError):
    """The transform ``name`` of ``props`` (``default`` if absent)."""
    return typed_parameter(props, plugin, name, (mi.Properties.Type.Transform,), default,
                           'a transform', error)


def integer_parameter(props, plugin, name, default, low, high, note='', error=ParameterError):
    """The integer parameter ``name`` of ``props`` (``default`` if absent), which must lie
    in ``[low, high]``; ``note``, if any, tells what special values mean (in parentheses
    after the range)."""
    accepted = f"an integer from {low} to {high}" + (f" ({note})" if note else '')
    value = typed_parameter(props, plugin, name, (mi.Properties.Type.Integer,), default,
                            accepted, error)
    if value is not None and not low <= value <= high:
        raise error(f"{plugin}: '{name}' must be {accepted}, got {value}")
    return value
