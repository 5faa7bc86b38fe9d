"""Writing rendered images: EXR (every channel, AOVs by name) or PNG (sRGB, 8 bits)."""

from pathlib import Path

import numpy as np
import mitsuba as mi

from .exr_threads import exr_safe_threads
from .files import atomic_path
from .preview import with_metadata, write_png

#: The files :func:`write_image` writes, by suffix.
IMAGE_SUFFIXES = ('.exr', '.png')
#: The names of the colour channels before an image's AOVs, by their count: none
#: (``hf_aov``), RGB and alpha, or a monochrome variant's luminance and alpha (``moment``
#: around ``hf_path`` renders RGB, then its AOVs).
COLOUR_CHANNELS = {0: (), 1: ('Y',), 2: ('Y', 'A'), 3: ('R', 'G', 'B'), 4: ('R', 'G', 'B', 'A')}


def write_image(output, array, channels=(), preview=True, metadata=None):
    """Write ``array`` (height, width, channels), rendered by an integrator whose AOV
    channel names are ``channels`` (empty for plain RGB), to ``output`` atomically, with
    the text ``metadata`` (``{name: str}``; an EXR's header attributes, a PNG's text
    chunks: :func:`read_metadata` reads them back; not given to the preview).

    ``.png``: its first three channels (a monochrome image's one, as grey). Otherwise
    (``.exr``): every channel, the AOVs by their names and the colour channels before them
    (:data:`COLOUR_CHANNELS`); an RGB image also gets a ``.png`` beside it
    if ``preview``. Returns the paths written.
    """
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    array = np.ascontiguousarray(array, dtype=np.float32)
    with atomic_path(output) as temporary:
        if output.suffix.lower() == '.png':
            write_png(temporary, _colour(array), metadata)
            return [output]
        colours = COLOUR_CHANNELS.get(array.shape[2] - len(channels)) if channels else None
        if colours is not None:
            bitmap = mi.Bitmap(array, mi.Bitmap.PixelFormat.MultiChannel,
                               [*colours, *channels])
        else:
            bitmap = mi.Bitmap(array)
        with exr_safe_threads():
            with_metadata(bitmap, metadata).write(str(temporary))
    if channels or not preview:
        return [output]
    with atomic_path(output.with_suffix('.png')) as temporary:
        write_png(temporary, _colour(array))
    return [output, output.with_suffix('.png')]


def read_metadata(path, name):
    """The text ``name`` of the metadata of the image file ``path`` (:func:`write_image`),
    or None if it has none so named. Mitsuba 3.9.1's PNG writer stores a text in quotes
    (``"..."``), and its reader gives them back: they are taken off again."""
    with exr_safe_threads():
        metadata = mi.Bitmap(str(path)).metadata()
    if name not in metadata:
        return None
    text = metadata[name]
    if Path(path).suffix.lower() == '.png' and len(text) >= 2 and text[0] == text[-1] == '"':
        return text[1:-1]
    return text


def _colour(array):
    """The RGB of an image for a PNG: its first three channels, or, from a monochrome
    variant (luminance, and alpha if the film has it), its first channel as grey."""
    if array.shape[2] < 3:
        return np.repeat(array[..., :1], 3, axis=2)
    return array[..., :3]
