"""Loading scenes that contain height fields, with integrators that can see them.

Mitsuba 3.9.1's built-in integrators trace Embree only, so a ``heightfield`` rendered by
them is silently invisible. :func:`load_file` and :func:`load_dict` prevent that: in a
scene with height fields, Mitsuba's ``path`` becomes ``hf_path``, ``volpath`` becomes
``hf_volpath`` and ``aov`` becomes ``hf_aov``, with the same parameters (a scene without
an integrator gets ``hf_path``, as Mitsuba would give it ``path``), and any other
integrator is refused with a message that says what to use. The switch is logged, the
choice of ``hf_path`` for a scene without an integrator too. Scenes without height fields
load as they are.
"""

import re
import xml.etree.ElementTree as ElementTree
import xml.parsers.expat
from contextlib import contextmanager
from pathlib import Path

import mitsuba as mi

from .exr_threads import exr_safe_threads
from .files import file_problem
from .integrators.common import HeightFieldIntegrator
from .integrators.render import check_film_holds
from .legacy_xml import CURRENT_SYNTAX, file_version, upgrade_to_current_syntax
from .runtime import check_active_variant
from .scene import check_no_instanced_fields, height_fields
from .tile_checks import warn_of_mixed_grounds, warn_of_stacked_grounds, warn_of_torn_tiles
from .shape import HeightField

EQUIVALENT_INTEGRATORS = {'path': 'hf_path', 'volpath': 'hf_volpath', 'aov': 'hf_aov'}
OUR_INTEGRATORS = set(EQUIVALENT_INTEGRATORS.values())
#: Mitsuba's integrators that render and differentiate what one of ours does, though
#: another way: ``prb`` (path replay backpropagation) renders ``path``'s image and, with the
#: same samples, its gradients (the BSDF's reflectance on a terrain mesh: ``path``,
#: ``prb`` and ``hf_path`` 0.169801, 0.169801 and 0.169801 at 4 x 256 spp); ``hf_path``
#: keeps a render's memory bounded by differentiating it pass by pass instead. Their
#: parameters' defaults that differ from ours (integers: a scene file gets them as
#: ``<integer>``) are given to ours.
DIFFERENTIABLE_EQUIVALENTS = {'prb': ('hf_path', {'max_depth': 6})}
#: Mitsuba's integrators that wrap others and render with their ``sample()``, by their
#: class name: ``moment`` (each nested integrator's colour as XYZ and its square, the
#: samples' second moment, as AOVs), whose nested integrators are switched as a scene's
#: are (:func:`equivalent_integrator`; ``stokes`` is polarized variants' alone).
WRAPPING_INTEGRATORS = {'moment': 'MomentIntegrator'}


class IntegratorError(ValueError):
    """A scene with height fields asks for an integrator that cannot see them."""


class SceneFileError(ValueError):
    """A scene file that is not Mitsuba scene XML (not text, or not well-formed XML)."""


_switches_logged = [True]  # whether the switch of an integrator is logged (see below)


@contextmanager
def switches_unlogged():
    """Load scenes in the block without logging the switch of their integrators: a cluster's
    workers load the scene file the client has checked and logged already (with two
    workers a render had logged it three times)."""
    _switches_logged.append(False)
    try:
        yield
    finally:
        _switches_logged.pop()


def _log_switch(message):
    if _switches_logged[-1]:
        mi.Log(mi.LogLevel.Warn, message)


def equivalent_integrator(kind, has_nested=False):
    """``(our integrator type, defaults)`` for Mitsuba's ``kind``: the parameters Mitsuba's
    gives values other than ours where they are not given (:data:`DIFFERENTIABLE_EQUIVALENTS`),
    or raise :class:`IntegratorError`."""
    if kind in OUR_INTEGRATORS or (kind in WRAPPING_INTEGRATORS and has_nested):
        return kind, {}
    if kind in EQUIVALENT_INTEGRATORS and not has_nested:
        _log_switch(f"the scene has height fields, which Mitsuba's '{kind}' integrator cannot "
                    f"see: rendering with '{EQUIVALENT_INTEGRATORS[kind]}' and the same "
                    f"parameters")
        return EQUIVALENT_INTEGRATORS[kind], {}
    if kind in DIFFERENTIABLE_EQUIVALENTS:
        ours, defaults = DIFFERENTIABLE_EQUIVALENTS[kind]
        _log_switch(f"the scene has height fields, which Mitsuba's '{kind}' integrator cannot "
                    f"see: rendering with '{ours}' and the same parameters ("
                    f"{', '.join(f'{name} {value}' for name, value in defaults.items())} "
                    f"unless given, as '{kind}'), which renders the same image and "
                    f"differentiates it with the same samples, a pass at a time")
        return ours, defaults
    nesting = ''
    if has_nested and kind == 'aov':
        nesting = ("; hf_aov takes no nested integrator: render the image and the AOVs in two "
                   "renders")
    elif has_nested:  # stokes: it had been told of hf_aov's nesting alone
        nesting = (f"; an integrator that wraps others, as '{kind}' does, is not supported with "
                   f"height fields: render with the nested integrator alone")
    raise IntegratorError(
        f"the scene has height fields, but its integrator '{kind}'"
        f"{' (with nested integrators)' if has_nested else ''} cannot see them and has no "
        f"equivalent here; use one of {', '.join(sorted(OUR_INTEGRATORS))} "
        f"(e.g. <integrator type=\"hf_path\"/>{nesting})")


def default_integrator():
    """Our integrator type for a scene with height fields and no integrator (where Mitsuba
    would use its ``path``, which cannot see them), logged as a replacement is."""
    _log_switch("the scene has height fields and no integrator: rendering with 'hf_path' "
                "(Mitsuba's default 'path' cannot see them)")
    return 'hf_path'


def check_integrator(scene):
    """Raise :class:`IntegratorError` if ``scene`` has height fields its integrator misses,
    or if the integrator is one of ours rendering AOVs (``hf_aov``) and a sensor's film
    holds none (a ``specfilm``: :func:`~.integrators.render.check_film_holds`; Mitsuba
    3.9.1's ``aov`` loads such a scene and crashes the process when it renders it),
    :class:`~mi_heightfield.scene.ShapeGroupError` if a field is inside a shapegroup; logs
    the tiles that will not meet (:mod:`~mi_heightfield.tile_checks`)."""
    check_no_instanced_fields(scene)
    fields = height_fields(scene)
    warn_of_mixed_grounds(fields)
    warn_of_stacked_grounds(fields)
    warn_of_torn_tiles(fields)
    integrator = scene.integrator()
    if isinstance(integrator, HeightFieldIntegrator):
        for index, sensor in enumerate(scene.sensors()):
            check_film_holds(sensor.film(), integrator.aov_names(),
                             f"{integrator.name}: sensor '{sensor.id() or index}': ")
    # A wrapping integrator's nested ones were switched to ours, or refused, as it loaded.
    wrapping = integrator is not None and \
        integrator.class_name() in WRAPPING_INTEGRATORS.values()
    if fields and not (wrapping or isinstance(integrator, HeightFieldIntegrator)):
        name = str(integrator).split('[')[0].strip()  # its class, not its whole dump
        raise IntegratorError(
            f"the scene has height fields, but its integrator ({name}) cannot see them; "
            f"use one of {', '.join(sorted(OUR_INTEGRATORS))} (mi_heightfield.load_file and "
            f"load_dict switch Mitsuba's "
            f"{', '.join(sorted({*EQUIVALENT_INTEGRATORS, *DIFFERENTIABLE_EQUIVALENTS}))} to them "
            f"by themselves)")
    return scene


def _substituted(value, variables):
    """``value`` with each ``$name`` replaced by ``variables[name]`` as Mitsuba's parser
    does it (longer names first, ``\\$`` left alone)."""
    for name in sorted(variables, key=len, reverse=True):
        value = re.sub(rf'(?<!\\)\${re.escape(name)}', lambda _: str(variables[name]), value)
    return value


def _scene_variables(root, variables):
    """The values of the ``$name``s of the scene XML ``root``: ``variables``, else the
    scene's first ``<default>`` of each name (Mitsuba's parser ignores the later ones, an
    included file's too)."""
    defaults = {}
    for element in root.iter('default'):
        if element.get('name'):
            defaults.setdefault(element.get('name'), element.get('value', ''))
    return {**defaults, **variables}


def convert_xml(text, variables=None):
    """Scene XML with its integrator replaced as described in the module docstring.

    ``variables`` (``-D`` values, as for :func:`load_file`) and the scene's ``<default>``s
    resolve a ``$name`` in an integrator's type; a type naming an undefined parameter is
    left for Mitsuba's parser to report. Every element stays on its line of ``text``, so
    that the lines Mitsuba's errors name are the lines of ``text``."""
    root = _parsed_xml(text, comments=True)
    if not any(shape.get('type') == 'heightfield' for shape in root.iter('shape')):
        return text
    integrators = root.findall('integrator')
    if not integrators:
        ElementTree.SubElement(root, 'integrator', {'type': default_integrator()})
    values = _scene_variables(root, variables or {})
    for element in integrators:
        _convert_integrator(element, values)
    return _serialized(root, text)


def _convert_integrator(element, values):
    """Switch the ``<integrator>`` ``element`` to ours (:func:`equivalent_integrator`),
    and the integrators nested in one that wraps them (:data:`WRAPPING_INTEGRATORS`)."""
    kind = _substituted(element.get('type', ''), values)
    if '$' in kind:
        return
    nested = element.findall('integrator')
    ours, defaults = equivalent_integrator(kind, bool(nested))
    element.set('type', ours)
    given = {child.get('name') for child in element}
    for name, value in defaults.items():
        if name not in given:
            ElementTree.SubElement(element, 'integer', {'name': name, 'value': str(value)})
    if ours in WRAPPING_INTEGRATORS:
        for child in nested:
            _convert_integrator(child, values)


#: What may come before the root element of XML text: white space, the XML declaration,
#: processing instructions, comments and a document type declaration.
_PROLOG = re.compile(r'(?:\s+|<\?.*?\?>|<!--.*?-->|<!DOCTYPE[^\[>]*(?:\[.*?\])?\s*>)*', re.S)


def _parsed_xml(text, comments=False):
    """The root element of the XML ``text``. With ``comments``, its comments are kept as
    comments holding only their line breaks, and the white space before each element gets
    the line breaks of its start tag (:func:`_keep_lines`): serialised again, every element
    stays on its line (and the comments' ``$name``\\s are not taken for uses of the
    variables). Without, the tree is for reading (an included file's, put on one line)."""
    parser = ElementTree.XMLParser(target=ElementTree.TreeBuilder(insert_comments=comments))
    parser.feed(text)
    root = parser.close()
    if comments:
        for comment in root.iter(ElementTree.Comment):
            comment.text = '\n' * comment.text.count('\n')
        _keep_lines(root, _start_lines(text))
    return root


def _start_lines(text):
    """The line of ``text`` on which each element's start tag begins, in document order."""
    lines = []
    parser = xml.parsers.expat.ParserCreate()
    parser.StartElementHandler = lambda *_: lines.append(parser.CurrentLineNumber)
    parser.Parse(text, True)
    return lines


def _keep_lines(root, lines):
    """Give the white space before each element of ``root`` the line breaks it lacks to
    start on its line ``lines`` (:func:`_start_lines`) when serialised: ElementTree writes a
    start tag on one line, so a tag spread over several lines moved every later element up
    (a misspelt parameter after a shape whose attributes were on two lines was reported one
    line early)."""
    starts = iter(lines)
    line = next(starts)

    def place(element):
        nonlocal line
        line += (element.text or '').count('\n')
        previous = None
        for child in element:
            if isinstance(child.tag, str):  # an element, not a comment
                missing = next(starts) - line
                if missing > 0:
                    if previous is None:
                        element.text = _with_line_breaks(element.text, missing)
                    else:
                        previous.tail = _with_line_breaks(previous.tail, missing)
                    line += missing
            place(child)
            line += (child.tail or '').count('\n')
            previous = child

    place(root)


def _with_line_breaks(space, count):
    """White space ``space`` with ``count`` more line breaks, before its last line's
    indentation (so that the element after it keeps its column)."""
    space = space or ''
    cut = space.rfind('\n') + 1 if '\n' in space else len(space)
    return space[:cut] + '\n' * count + space[cut:]


def _serialized(root, text):
    """``root``, parsed from ``text`` with its comments, as XML text whose elements are on
    the lines of ``text``: ElementTree drops the prolog (the XML declaration, comments
    before the root), so a line break stands for each of its lines."""
    return '\n' * _PROLOG.match(text).group().count('\n') + \
        ElementTree.tostring(root, encoding='unicode')


def existing_scene_file(path):
    """``path`` as a ``Path``, or ``FileNotFoundError`` naming it and what is wrong
    (missing, a directory, ...: :func:`mi_heightfield.files.file_problem`)."""
    path = Path(path)
    problem = file_problem(path)
    if problem:
        raise FileNotFoundError(f"scene file {problem}")
    return path


@contextmanager
def relative_to(path, included=()):
    """Resolve relative file names from the folder of scene file ``path``, as
    ``mi.load_file`` does, then from the ``included`` folders (those of the files it
    includes), while parsing and instantiating it."""
    resolver = mi.file_resolver()
    saved = mi.FileResolver(resolver)
    for folder in reversed([Path(path).resolve().parent, *included]):
        resolver.prepend(str(folder))
    try:
        yield
    finally:
        mi.set_file_resolver(saved)


def _scene_file_text(path):
    """The text of scene file ``path``; :class:`SceneFileError` names the file if it is not
    UTF-8 text."""
    try:
        return path.read_text(encoding='utf-8')
    except UnicodeDecodeError:
        raise SceneFileError(f"scene file {path} is not a Mitsuba scene XML file: it is not "
                             f"UTF-8 text; give the scene's .xml file") from None


def _parsed_scene_file(path, text=None, comments=False):
    """The XML root of scene file ``path`` (whose ``text`` may be given; ``comments``: see
    :func:`_parsed_xml`); :class:`SceneFileError` names the file if it is not XML, with the
    line and column where the XML parser stopped."""
    fault = f"scene file {path} is not a Mitsuba scene XML file"
    try:
        return _parsed_xml(_scene_file_text(path) if text is None else text, comments)
    except ElementTree.ParseError as error:
        raise SceneFileError(f"{fault}: not well-formed XML ({error}); correct it there, "
                             f"e.g. close every element") from None


def _inline_includes(root, path, values, trail=()):
    """Replace every ``<include filename="..."/>`` in ``root`` (of scene file ``path``) by
    what the file it names holds (a ``<scene>``'s children, or its one object), recursively,
    as Mitsuba's parser includes them, so that the integrators and height fields of
    included files are seen; ``values`` resolve a ``$name`` in a file name. A name is
    looked up beside the including file, then by Mitsuba's file resolver. A file older than
    version 2.0 is upgraded first (:mod:`mi_heightfield.legacy_xml`), since the inlined
    content is read with the top file's version. Returns the files included, in order."""
    trail = (*trail, path.resolve())
    files = []
    for parent in list(root.iter()):
        for index, element in reversed(list(enumerate(parent))):
            if element.tag != 'include':
                continue
            name = _substituted(element.get('filename', ''), values)
            included = path.parent / name
            if not included.is_file():
                included = Path(str(mi.file_resolver().resolve(name)))
            problem = file_problem(included)
            if problem:
                raise SceneFileError(f"scene file {path}: <include filename=\"{name}\"/>: "
                                     f"{problem}")
            if included.resolve() in trail:
                raise SceneFileError(f"scene file {path} includes {included}, which includes "
                                     f"it in turn: remove one of the <include>s")
            content = _parsed_scene_file(included)
            if 'version' not in content.attrib:  # as Mitsuba's parser refuses it
                raise SceneFileError(f"scene file {included}, included by {path}: its root "
                                     f"<{content.tag}> has no version attribute; add one, "
                                     f"e.g. <{content.tag} version=\"3.0.0\">")
            version = file_version(content)
            if version is None:  # as Mitsuba's parser refuses it
                raise SceneFileError(f"scene file {included}, included by {path}: its version "
                                     f"\"{content.get('version')}\" is not major.minor.patch; "
                                     f"write e.g. version=\"3.0.0\"")
            if version < CURRENT_SYNTAX:  # before its own includes
                upgrade_to_current_syntax(content)
            files += [included, *_inline_includes(content, included, values, trail)]
            _anchor_file_names(content, included.parent)
            _replace_on_its_line(parent, index, list(content) if content.tag == 'scene'
                                 else [content])
    return files


def _replace_on_its_line(parent, index, elements):
    """Put ``elements`` (what an included file holds) in place of ``parent``'s child
    ``index`` (its ``<include>``), on that child's line: the line breaks in and between
    them become spaces, so that every line after it keeps its number (Mitsuba's errors name
    the top file's lines; an error in an included file names its ``<include>``'s line)."""
    tail = parent[index].tail
    del parent[index]
    for element in elements:
        for each in element.iter():
            each.text, each.tail = _on_one_line(each.text), _on_one_line(each.tail)
    for offset, element in enumerate(elements):
        parent.insert(index + offset, element)
    if elements:
        parent[index + len(elements) - 1].tail = tail
    elif index > 0:  # an empty file: the line breaks after the <include> follow the sibling
        parent[index - 1].tail = (parent[index - 1].tail or '') + (tail or '')
    else:
        parent.text = (parent.text or '') + (tail or '')


def _on_one_line(text):
    """The white space ``text`` between elements as a space (other text as it is)."""
    return ' ' if text and text.isspace() else text


def _anchor_file_names(root, folder):
    """Make the file names under ``root`` that name a file in ``folder`` absolute: a name in
    an included file is looked up beside that file first, which the included content, once
    inlined, would no longer be (Mitsuba 3.9.1's own loader looks it up from the top file's
    folder only; :mod:`mi_heightfield.variants` does as this). File names are the ``<string
    name="filename">`` values (every plugin that reads a file) and the ``filename`` of a
    ``<spectrum>`` read from a file."""
    for element in root.iter():
        if element.tag == 'string' and element.get('name') == 'filename':
            attribute = 'value'
        elif element.tag == 'spectrum' and 'filename' in element.attrib:
            attribute = 'filename'
        else:
            continue
        name = element.get(attribute, '')
        if '$' not in name and (folder / name).is_file():
            element.set(attribute, str((folder / name).resolve()))


def _inlined_scene_file(path, variables):
    """``(XML text, files included)`` of scene file ``path`` with its includes inlined
    (:func:`_inline_includes`; ``variables`` and the file's ``<default>``s resolve their
    names), its elements on their lines of the file. :class:`SceneFileError` names a file
    that is not XML."""
    text = _scene_file_text(path)
    root = _parsed_scene_file(path, text, comments=True)
    included = _inline_includes(root, path, _scene_variables(root, variables))
    return _serialized(root, text), included


def converted_scene_file(path, variables):
    """The XML of scene file ``path`` with its includes inlined and converted by
    :func:`convert_xml`, the ``variables`` to load it with (not those that only the replaced
    integrator types used, which Mitsuba's parser would refuse as unused; one the file never
    used is kept, for the parser to report) and the files it includes."""
    text, included = _inlined_scene_file(path, variables)
    converted = convert_xml(text, variables)
    kept = {name: value for name, value in variables.items()
            if f'${name}' in converted or f'${name}' not in text}
    return converted, kept, included


def scene_files(path, variables=()):
    """Scene file ``path`` and every file it includes (:func:`_inline_includes`;
    ``variables`` the ``<default>`` values): what a scene's description is read from."""
    path = existing_scene_file(path)
    return [path, *_inlined_scene_file(path, dict(variables))[1]]


def explicit_variables(path, variables):
    """``variables`` (``-D`` values, a dict) without those equal to the ``<default>`` of the
    same name in scene file ``path`` (its includes inlined): the same scene told one way, so
    that a render resumed with ``-D resx=48`` where 48 is the default is the same render."""
    root = ElementTree.fromstring(_inlined_scene_file(existing_scene_file(path),
                                                      variables)[0])
    defaults = _scene_variables(root, {})
    return {name: value for name, value in variables.items() if defaults.get(name) != value}


def readable_scene_file(path, variables=()):
    """``path`` as a ``Path`` once checked as a scene file without loading it: it exists
    and is XML (the errors of :func:`existing_scene_file` and
    :func:`converted_scene_file`, ``variables`` the ``<default>`` values). A cluster's
    client checks the file so before any worker starts."""
    path = existing_scene_file(path)
    converted_scene_file(path, dict(variables))
    return path


#: Integrators whose image holds AOV channels alone (Mitsuba's ``aov`` without a nested
#: integrator, and ``hf_aov``, which takes none).
AOV_INTEGRATORS = ('aov', 'hf_aov')


def renders_colours(path, variables=()):
    """False where the integrator of scene file ``path`` (``variables`` the ``<default>``
    values) renders AOV channels alone: depths, normals, positions, ... and no colour, so
    no picture for an 8-bit sRGB file. Read from the XML, without loading the scene (nor
    logging the switch of its integrator, which the render logs), its type's ``$name``
    resolved as the parser resolves it (:func:`convert_xml` resolves it only in scenes with
    height fields)."""
    with switches_unlogged():
        text, _, _ = converted_scene_file(existing_scene_file(path), dict(variables))
    root = ElementTree.fromstring(text)
    integrator = root.find('integrator')
    if integrator is None or integrator.find('integrator') is not None:
        return True
    kind = _substituted(integrator.get('type', ''), _scene_variables(root, dict(variables)))
    return kind not in AOV_INTEGRATORS


#: Scenes of more height fields than this are loaded one shape after the other: Mitsuba's
#: parallel loader nests the fields' loading on one thread (see
#: :func:`mi_heightfield.shape.constructed`), which about 150 of them take beyond Python's
#: recursion limit. 400 fields of 9 x 9 samples load in 0.5 s so.
MOST_FIELDS_IN_PARALLEL = 64
#: A height-field shape in a scene file's text.
_HEIGHT_FIELD_TAG = re.compile(r'<shape\s[^>]*type\s*=\s*["\']heightfield["\']')


def load_file(path, **variables):
    """``mi.load_file`` for scenes with height fields (``variables`` fill ``<default>``s)."""
    check_active_variant()
    path = existing_scene_file(path)
    text, variables, included = converted_scene_file(path, variables)
    parallel = len(_HEIGHT_FIELD_TAG.findall(text)) <= MOST_FIELDS_IN_PARALLEL
    with relative_to(path, [file.parent for file in included]), exr_safe_threads():
        try:
            scene = mi.load_string(text, parallel=parallel, **variables)
        except RuntimeError as error:
            located = _located(str(error), path)
            if located == str(error):
                raise
            raise RuntimeError(located) from error
    return check_integrator(scene)


#: Where Mitsuba's parser says an error is in the text :func:`load_file` gives it.
_STRING_LOCATION = re.compile(
    r'\b(Error while loading|While loading|At) string \((line (\d+), col \d+)\)')


def _located(message, path):
    """Mitsuba's error ``message`` about the text of scene file ``path`` naming the file
    where it says "string": the lines are the file's (:func:`_inlined_scene_file`), and an
    error on the line of an ``<include>`` is in the file it includes."""
    lines = path.read_text(encoding='utf-8').splitlines()

    def named(match):
        line = int(match.group(3))
        if 0 < line <= len(lines) and '<include' in lines[line - 1]:
            return f"{match.group(1)} {path} (line {line}, in the file its <include> holds)"
        return f"{match.group(1)} {path} ({match.group(2)})"
    return _STRING_LOCATION.sub(named, message, count=1)


def _is_integrator(value):
    if not isinstance(value, dict) or 'type' not in value:
        return False
    if value['type'] in OUR_INTEGRATORS or value['type'] in DIFFERENTIABLE_EQUIVALENTS:
        return True  # (prb is registered from Python, unknown to the plugin manager)
    try:
        kind = mi.PluginManager.instance().plugin_type(value['type'])
    except Exception:  # an unknown or Python-registered plugin: not one of Mitsuba's
        return False
    return kind == mi.ObjectType.Integrator


def _is_height_field(value):
    return (isinstance(value, dict) and value.get('type') == 'heightfield') or \
        isinstance(value, HeightField)


def _refuse_none(scene_dict, where=()):
    """Raise naming the first key of ``scene_dict`` (nested dicts included) whose value is
    ``None``: Mitsuba 3.9.1's ``load_dict`` crashes the process on one."""
    for key, value in scene_dict.items():
        if value is None:
            raise ValueError(f"scene dict: '{'.'.join((*where, key))}' is None; leave the key "
                             f"out for its default")
        if isinstance(value, dict):
            _refuse_none(value, (*where, key))


def _converted_integrator(integrator):
    """The integrator dict ``integrator`` switched to ours (:func:`equivalent_integrator`),
    with the integrators nested in one that wraps them (:data:`WRAPPING_INTEGRATORS`)."""
    nested = [key for key, value in integrator.items() if _is_integrator(value)]
    kind, defaults = equivalent_integrator(integrator['type'], bool(nested))
    integrator = {**defaults, **integrator, 'type': kind}
    if kind in WRAPPING_INTEGRATORS:
        integrator.update({key: _converted_integrator(integrator[key]) for key in nested})
    return integrator


def load_dict(scene_dict):
    """``mi.load_dict`` for scenes with height fields (the dict is not modified)."""
    check_active_variant()
    _refuse_none(scene_dict)
    scene_dict = dict(scene_dict)
    if any(_is_height_field(value) for value in scene_dict.values()):
        keys = [key for key, value in scene_dict.items() if _is_integrator(value)]
        # An instance is the scene's integrator under any key (another had made two:
        # "Only one integrator can be specified per scene").
        given = any(isinstance(value, mi.Integrator) for value in scene_dict.values())
        if not keys and not given and 'integrator' not in scene_dict:
            # (an integrator registered from Python, e.g. a subclass of ours, is kept;
            # check_integrator refuses it below if it cannot see height fields)
            scene_dict['integrator'] = {'type': default_integrator()}
        for key in keys:
            scene_dict[key] = _converted_integrator(scene_dict[key])
    fields = sum(_is_height_field(value) for value in scene_dict.values())
    with exr_safe_threads():
        scene = mi.load_dict(scene_dict, parallel=fields <= MOST_FIELDS_IN_PARALLEL)
    return check_integrator(scene)
