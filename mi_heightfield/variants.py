"""Variants of a scene file that differ from it only in its height fields.

The file is read by Mitsuba's own parser (``mi.parser``: ``<default>`` values and ``-D``
variables, includes and references, as ``mi.load_file`` reads it) into a description that
is edited before it is instantiated, so every variant is the user's scene with one thing
changed:

* :meth:`SceneVariants.load_fields` gives every ``heightfield`` some parameters (e.g.
  another ``leaf``);
* :meth:`SceneVariants.load_meshes` puts a given shape (e.g. the field's tessellated mesh)
  in place of every ``heightfield``; everything else is instantiated from the file.

In every variant the films can be resized to a given width (the same aspect ratio), and
they get a box pixel filter (unless asked not to), so that each pixel of a 1-spp render
is exactly one camera ray and the images of two variants compare pixel by pixel. Fields
without an ``id`` are named ``heightfield_<n>``, so that a field and what replaces it are
matched by id, and Mitsuba's load-time merging of meshes and of equal objects is off, so
every shape stays a shape of its own. The scene's integrator is instantiated as written;
the caller renders with its own.
"""

from pathlib import Path

import mitsuba as mi

from .exr_threads import exr_safe_threads
from .loading import EQUIVALENT_INTEGRATORS, existing_scene_file, relative_to
from .shape import PLUGIN_NAME

#: hdrfilm's width and height when the file gives none.
FILM_DEFAULT_SIZE = (768, 576)
#: The integrators whose parameters :attr:`SceneVariants.path_parameters` takes over.
PATH_TRACERS = ('path', 'volpath', EQUIVALENT_INTEGRATORS['path'],
                EQUIVALENT_INTEGRATORS['volpath'])


class NoHeightFieldError(ValueError):
    """The scene has no ``heightfield`` shape."""


def _references(node):
    """``(key, node index)`` of every child of ``node`` that is another node."""
    props = node.props
    return [(key, props[key].index()) for key in props.keys()
            if props.type(key) == mi.Properties.Type.ResolvedReference]


def _children(state, node, object_type):
    """``(key, child node)`` of the children of ``node`` of ``object_type``."""
    return [(key, state.nodes[index]) for key, index in _references(node)
            if state.nodes[index].type == object_type]


def _is_field(node):
    return node.type == mi.ObjectType.Shape and node.props.plugin_name() == PLUGIN_NAME


def _path_parameters(state):
    """The parameters of the scene's integrator if it is ``path``, ``volpath`` or ours (all
    take the same), else none (the path tracers' defaults)."""
    for _, node in _children(state, state.root, mi.ObjectType.Integrator):
        if node.props.plugin_name() in PATH_TRACERS:
            return {key: node.props[key] for key in node.props.keys()}
    return {}


def _anchor_file_names(state):
    """Make a node's ``filename`` absolute where it names a file beside the file the node is
    written in: Mitsuba 3.9.1 looks every name up from the top file's folder, where
    :func:`mi_heightfield.loading.load_file` (``render``) finds a name in an included file
    beside that file first, and the variants are the scene it renders."""
    for node in state.nodes:
        props = node.props
        if 'filename' not in props or props.type('filename') != mi.Properties.Type.String:
            continue
        beside = Path(str(state.files[node.file_index])).parent / props['filename']
        if beside.is_file():
            props['filename'] = str(beside.resolve())


def _scale_crop_window(props, size, resized):
    """Scale the crop window that film ``props`` gives (``crop_offset_x``, ``crop_offset_y``,
    ``crop_width``, ``crop_height``: those it has) from the film's ``size`` to its
    ``resized`` (width, height), at least one pixel wide, inside the film: left as the
    file gives them, the window of a 640-pixel film lay outside the film resized to 160,
    which Mitsuba refuses ("Invalid crop window specification")."""
    for axis, extent, index in (('x', 'width', 0), ('y', 'height', 1)):
        factor = resized[index] / size[index]
        offset = props.get(f'crop_offset_{axis}', 0)
        start = min(round(offset * factor), resized[index] - 1)
        if f'crop_offset_{axis}' in props:
            props[f'crop_offset_{axis}'] = start
        if f'crop_{extent}' in props:
            end = round((offset + props[f'crop_{extent}']) * factor)
            props[f'crop_{extent}'] = min(max(end, start + 1), resized[index]) - start


class SceneVariants:
    """A scene file, loaded in variants (see the module docstring).

    ``width``: film width in pixels of every variant (``None`` keeps the file's);
    ``box_filter``: give the films a box pixel filter (``False`` keeps the file's, for
    renders timed against the file's own); ``variables``: values of the file's
    ``<default>``s, as strings (``-D name=value``).
    :attr:`field_ids` are the ids of its height fields, in the file's order,
    :attr:`path_parameters` those of its path tracer, and :attr:`film_sizes` the
    ``(width, height)`` of its films as rendered.
    """

    def __init__(self, path, width=None, box_filter=True, **variables):
        self.path = existing_scene_file(path)
        self.width = width
        self.box_filter = box_filter
        self.variables = variables
        self.film_sizes = []
        _, state = self._parse()
        self.field_ids = [node.props.id() for node in state.nodes if _is_field(node)]
        if not self.field_ids:
            raise NoHeightFieldError(
                f"{self.path} has no heightfield shape: validation compares height fields "
                f"with their tessellated meshes, so there is nothing to check")
        self.path_parameters = _path_parameters(state)

    def _parse(self):
        """A fresh, edited description of the file: ``(parser config, parser state)``."""
        config = mi.parser.ParserConfig(mi.variant())
        # Mitsuba's optimisations would merge meshes (a field's mesh with others of its BSDF)
        # and equal nodes: every shape stays itself, so the variants compare shape by shape.
        config.merge_meshes = config.merge_equivalent = False
        with relative_to(self.path):
            state = mi.parser.parse_file(config, str(self.path), **self.variables)
        mi.parser.transform_all(config, state)
        _anchor_file_names(state)
        for index, node in enumerate(state.nodes):
            if _is_field(node) and not node.props.id():
                node.props.set_id(f'{PLUGIN_NAME}_{index}')
            if node.type == mi.ObjectType.Film:
                self._edit_film(state, node)
        return config, state

    def _edit_film(self, state, film):
        """Resize ``film`` to ``self.width``, its crop window with it, and give it a box
        filter (if ``box_filter``)."""
        props = film.props
        width, height = (props.get(key, default) for key, default in
                         zip(('width', 'height'), FILM_DEFAULT_SIZE))
        if self.width is not None:
            size = (int(self.width), max(1, round(self.width * height / width)))
            _scale_crop_window(props, (width, height), size)
            props['width'], props['height'] = size
            width, height = size
        # As rendered: the crop window's pixels.
        self.film_sizes.append((props.get('crop_width', width), props.get('crop_height', height)))
        if not self.box_filter:
            return
        for key, _ in _children(state, film, mi.ObjectType.ReconstructionFilter):
            del props[key]
        props['rfilter'] = mi.load_dict({'type': 'box'})

    def _instantiate(self, config, state):
        with relative_to(self.path), exr_safe_threads():
            return mi.parser.instantiate(config, state)

    def load_fields(self, **params):
        """The scene with ``params`` set on every ``heightfield`` (e.g. ``leaf='triangles'``)."""
        config, state = self._parse()
        for node in state.nodes:
            if _is_field(node):
                for key, value in params.items():
                    node.props[key] = value
        return self._instantiate(config, state)

    def load_meshes(self, replacements):
        """The scene with ``replacements[id]`` (a ``mi.Shape``) in place of every
        ``heightfield`` (by id, see :attr:`field_ids`)."""
        config, state = self._parse()
        for node in state.nodes:
            for key, index in _references(node):
                if _is_field(state.nodes[index]):
                    node.props[key] = replacements[state.nodes[index].props.id()]
        return self._instantiate(config, state)
