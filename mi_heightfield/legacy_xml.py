"""Mitsuba's upgrade of scene XML older than version 2.0, for included files.

Mitsuba 3.9.1 upgrades every object of a scene by the ``version`` of the file it was
written in (``transform_upgrade`` in its ``parser.cpp``): below 2.0.0, property names go
from camelCase to underscore_case (``maxDepth`` to ``max_depth``, ``toWorld`` to
``to_world``), a diffuse BSDF's ``diffuse_reflectance`` becomes ``reflectance``, and a
texture's ``uoffset``/``voffset``/``uscale``/``vscale`` become its ``to_uv`` transform.
:func:`mi_heightfield.loading.load_file` inlines the files a scene includes into the top
file, whose version Mitsuba then applies to all of them; an included file written for
Mitsuba 0.6 is therefore upgraded here first, as Mitsuba would have upgraded it.
"""

import re
import xml.etree.ElementTree as ElementTree

#: The first version whose files Mitsuba reads without an upgrade.
CURRENT_SYNTAX = (2, 0, 0)
UV_PROPERTIES = ('uoffset', 'voffset', 'uscale', 'vscale')


def file_version(root):
    """The ``version`` of a scene file's root element as a tuple of integers, or ``None``
    where it has none or it is not ``major.minor.patch``."""
    match = re.fullmatch(r'\s*(\d+)\.(\d+)\.(\d+)\s*', root.get('version', ''))
    return tuple(int(part) for part in match.groups()) if match else None


def underscore_case(name):
    """``name`` from camelCase to underscore_case as Mitsuba converts it: an underscore
    before each capital that follows a lower-case letter, that capital and the capitals
    right after it in lower case (``toWorld`` to ``to_world``, ``sampleIOR`` to
    ``sample_ior``)."""
    return re.sub(r'(?<=[a-z])[A-Z]+', lambda capitals: '_' + capitals.group().lower(), name)


def upgrade_to_current_syntax(root):
    """Upgrade the elements under ``root``, read from a file older than version 2.0, in
    place, as Mitsuba upgrades such a file's objects."""
    for element in root.iter():
        for child in element:
            if child.tag != 'default' and 'name' in child.attrib:
                child.set('name', underscore_case(child.get('name')))
        if element.tag == 'bsdf' and element.get('type') == 'diffuse':
            for child in element:
                if child.get('name') == 'diffuse_reflectance':
                    child.set('name', 'reflectance')
        _uv_transform(element)


def _uv_transform(element):
    """Replace ``element``'s ``uoffset``/``voffset``/``uscale``/``vscale`` floats by a
    ``to_uv`` transform: the offset applied first, then the scale."""
    values = {child.get('name'): child for child in element
              if child.tag == 'float' and child.get('name') in UV_PROPERTIES}
    if not values:
        return
    for child in values.values():
        element.remove(child)

    def value(name, default):
        return values[name].get('value') if name in values else default

    transform = ElementTree.SubElement(element, 'transform', name='to_uv')
    ElementTree.SubElement(transform, 'translate', x=value('uoffset', '0'),
                           y=value('voffset', '0'))
    ElementTree.SubElement(transform, 'scale', x=value('uscale', '1'), y=value('vscale', '1'))
