"""The ``heightfield`` shape plugin.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - ``filename``
     - string
     - Height map file: float EXR, 8/16-bit PNG (raw integer codes), PFM, ``.npy``,
       GeoTIFF (``.tif``, ``.tiff``; needs the extra ``geotiff``) or an SRTM tile (``.hgt``,
       ``.hgt.zip``, ``.hgt.gz``), rows as stored; or, with ``georeference``, a glob pattern
       (``tiles/*.tif``, ``srtm/*.hgt``) of tiles of one DEM, laid into one field by their
       georeferencing (:mod:`mi_heightfield.mosaic`).
       Exactly one of ``filename`` and ``data``.
   * - ``data``
     - tensor
     - Heights as a 2-D ``mi.TensorXf`` (rows, cols); see :func:`mi_heightfield.tensor`.
       Differentiable, as is ``scale`` (see :meth:`HeightField.compute_surface_interaction`).
   * - ``channel``
     - string
     - Channel to read from a multi-channel file (e.g. ``'R'``, ``'Y'``). Default: none.
   * - ``nodata``, ``nodata_fill``
     - float, string
     - Sample value that marks missing data (default: a GeoTIFF band's GDAL no-data value;
       for a band GDAL reads through a scale and an offset, a stored value, as GDAL's), and
       what to do with missing samples (NaN, Inf, ``nodata``): ``'error'`` (default), ``'min'``
       (the lowest valid height) or ``'nearest'`` (the nearest valid sample's). Without
       ``nodata``, conventional sentinels (int16 -32768, uint16 65535, <= -1e38, and
       -99999, -32768, -32767, -9999 far below the other samples) are refused;
       ``nodata_fill='keep'`` takes them, and every finite sample, as real heights
       (see :mod:`mi_heightfield.heightmap`).
   * - ``scale``
     - float
     - Height multiplier: object-space ``z = scale * height``. Default: 1. Not zero.
   * - ``to_world``
     - transform
     - Object-to-world transform. Default: identity. With ``georeference``, applied after
       it (e.g. a scale by 0.001 for kilometres); ``mi.traverse`` shows this parameter
       (an update places the ground as a load with it would), ``object_to_world`` the
       product.
   * - ``georeference``
     - boolean
     - Place a GeoTIFF or an SRTM tile on its ground: object space maps to x east, y north
       in the CRS's units (metres for degrees) from the raster's centre, so the field spans
       its true size, and ``z = scale * height`` (``scale`` is then the vertical
       exaggeration for heights in the ground's units; without a ``scale``, heights in
       another unit than the ground's warn, naming the scale of the true relief). North-up
       rows need a mirror, whose downward normals the field flips by itself;
       ``flip_normals`` keeps its meaning (see :mod:`mi_heightfield.geotiff`). Default:
       false.
   * - ``ground_origin``
     - point
     - With ``georeference``: the CRS coordinates ``(x, y)`` (z 0) that the world origin
       lies at, instead of the raster's centre, so that tiles of one CRS given the same
       origin lie side by side as on the ground (a geographic CRS's degrees become metres
       with the lengths of a degree at the origin's latitude). Default: none.
   * - ``leaf``
     - string
     - Level-0 intersector: ``'bilinear'`` (exact bilinear patches, default),
       ``'triangles'`` (two triangles per cell, as the tessellated mesh) or ``'search'``
       (linear + binary search, approximate).
   * - ``search_linear_steps``, ``search_binary_steps``
     - integer
     - Steps of the ``search`` leaf (default 8 and 4).
   * - ``lod_angle``
     - float
     - Level of detail, in radians: a mipmap node whose width and height range, seen from
       the ray's origin, are both below this angle is treated as a solid box instead of
       being refined. Set it to the pixel's angular size (e.g. ``fov / width`` in
       radians) for an image within about a pixel of the exact one at a fraction of the
       iterations on distant terrain. It applies to every ray, shadow rays
       (``ray_test``) too, each seen from its own origin. Default 0: exact.
   * - ``normals``
     - string
     - Shading normals: ``'smooth'`` (default; vertex normals from central differences
       of the heights, interpolated bilinearly) or ``'flat'`` (the geometric normal).
   * - ``flip_normals``
     - boolean
     - Make the normals point to ``-z`` in object space instead of ``+z``. Default: false.
   * - (nested) ``bsdf``
     - BSDF
     - The surface's BSDF. Default: diffuse.
   * - (nested) ``emitter``
     - area light
     - The surface glows (an ``area`` emitter, any radiance texture over the field's uv),
       sampled on the field's surface by the package's integrators
       (:mod:`mi_heightfield.lights`). Default: none.
   * - (nested) ``interior``, ``exterior``
     - medium
     - Participating media on either side of the surface, as on Mitsuba's shapes:
       ``interior`` is the side the geometric normal points away from (below the surface,
       ``-z`` in object space, unless ``flip_normals``), ``exterior`` the side it points
       to. ``si.target_medium(d)`` picks between them by the sign of ``dot(d, si.n)``, as
       on a mesh with the same normals. Rendered by ``hf_volpath``. Default: none.

Object space, fixed so that textures, meshes and fields line up: sample ``(r, c)`` of a
``rows x cols`` array lies at ``x = -1 + 2 c / (cols - 1)``, ``y = -1 + 2 r / (rows - 1)``,
``z = scale * h[r, c]``, over ``[-1, 1]^2`` like Mitsuba's ``rectangle``;
``uv = ((x + 1) / 2, (y + 1) / 2)``. Rays are traced in *grid space*
(``gx = (x + 1) nx / 2``, ``gy = (y + 1) ny / 2``, ``gz = z / scale``), an affine map, so
distances ``t`` are those of the world-space ray.

Mitsuba 3.9.1 cannot subclass ``mi.Shape`` from Python, so the plugin is a ``mi.Mesh``
whose only triangle is degenerate (invisible to Embree, but spanning the field's bounding
box so the scene's bounds are right). It offers ``ray_intersect_preliminary`` and
``ray_test`` with the signatures of ``mi.Shape``; the package's integrators call them.
Media need nothing of their own: the base constructor takes the nested ``interior`` and
``exterior`` media from ``props`` as it does for every Mitsuba shape, so
``interior_medium()``, ``exterior_medium()``, ``is_medium_transition()`` and
``si.target_medium`` of the field's surface interactions work unchanged.

``mi.traverse`` exposes ``data`` (the heights as a ``mi.TensorXf``), ``scale`` and
``to_world`` (and the parameters of the BSDF and of the media, under ``interior_medium``
and ``exterior_medium`` as on Mitsuba's shapes). Changing them and calling ``params.update()``
validates the new values and, for new heights, rebuilds the mipmap in place (a few
milliseconds, the traversal kernel is not recompiled for the same grid size; a new
``scale`` or ``to_world`` alone needs no rebuild); a rejected update raises and leaves the
previous field in place. The mipmap holds the heights in tiles
(:mod:`mi_heightfield.mipmap`); ``data`` is their row-major view, computed when it is
read, so the field keeps one copy of its heights (a ``data`` that has been evaluated holds
a row-major copy until the next update or render, see :meth:`HeightField.release_data_copy`).

``data`` and ``scale`` are differentiable, as a mesh's vertex positions: the traversal
finds each hit on detached values, and :meth:`HeightField.compute_surface_interaction`
attaches its distance, point, texture coordinates and frames to the heights, the scale and
the ray (the interior derivative, the point sliding along the ray, as on Mitsuba's meshes);
the BSDF's and the media's parameters are differentiable as on any shape. ``sample_position``
and its kin sample the surface itself (see :meth:`HeightField.sample_position`).
"""

import glob
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import drjit as dr
import mitsuba as mi

from . import heightmap, leaf as leaves
from .geotiff import GEOREFERENCED_SUFFIXES
from .mosaic import ground_of, is_pattern, read_mosaic
from .mipmap import MaxMipmap
from .parameters import (bool_parameter, described, integer_parameter, real_parameter,
                         string_parameter, transform_parameter)
from .surface import (height_and_slopes, hit_corners, object_geometry, sample_height,
                      smooth_normal)
from .traversal import traverse, unpacked_cell

PLUGIN_NAME = 'heightfield'
PARAMETERS = ('filename', 'data', 'channel', 'nodata', 'nodata_fill', 'scale', 'to_world',
              'georeference', 'ground_origin', 'leaf', 'search_linear_steps', 'search_binary_steps',
              'lod_angle', 'normals', 'flip_normals')
NORMALS = ('smooth', 'flat')
#: Names of the nested media, as on Mitsuba's shapes.
MEDIA = ('interior', 'exterior')


class HeightFieldError(ValueError):
    """A ``heightfield`` parameter is missing, unknown or invalid."""


def _read_heights(props, reading):
    """The validated (rows, cols) float32 height grid named by ``filename`` or ``data``,
    read as ``reading`` (a :class:`HeightReading`) says, and the no-data value it was read
    with (a GeoTIFF's own where ``nodata`` is not given), in the units of the heights (see
    :class:`~mi_heightfield.heightmap.HeightFile`): ``(heights, nodata)``."""
    has_file, has_data = 'filename' in props, 'data' in props
    if has_file == has_data:
        raise HeightFieldError("heightfield: give exactly one of 'filename' (a height map file) "
                               "and 'data' (a 2-D mi.TensorXf of heights)")
    if has_data and 'channel' in props:
        raise HeightFieldError("heightfield: 'channel' picks a channel of a 'filename'; 'data' "
                               "is one grid of heights already (pass the channel's values)")
    if has_file:
        if is_pattern(_string(props, 'filename', None)):
            if not _bool(props, 'georeference', False):
                raise HeightFieldError(
                    "heightfield: a 'filename' pattern names GeoTIFF or SRTM tiles, which are "
                    "laid into one field by their georeferencing: set 'georeference' to true")
            read = read_mosaic(_filename(props), reading)
        else:
            read = reading.read(_filename(props))
        return read.heights, read.nodata
    # Not copied where it is a valid float32 grid: the mipmap copies it into its tiles.
    return reading.grid(props['data'], source="heightfield 'data'", copy=False), reading.nodata


@dataclass(frozen=True)
class HeightReading:
    """How a field reads heights (its ``channel``, ``nodata`` and ``nodata_fill``): its own
    at load, and any that replace them later in the same way (the frames of a sequence)."""
    channel: object = None
    nodata: object = None
    nodata_fill: str = 'error'

    @staticmethod
    def of(props):
        return HeightReading(_string(props, 'channel', None), _real(props, 'nodata', None),
                             _string(props, 'nodata_fill', 'error'))

    def read(self, path, fill=True):
        """The height map file ``path`` read: a :class:`~mi_heightfield.heightmap.HeightFile`
        (``fill=False``: its missing samples NaN, to be filled over a larger grid)."""
        return heightmap.read_height_file(str(path), channel=self.channel, nodata=self.nodata,
                                          nodata_fill=self.nodata_fill, fill=fill)

    def load(self, path):
        """The validated height grid of the height map file ``path``."""
        return self.read(path).heights

    def grid(self, values, source, copy=True):
        """``values`` (an array of heights, ``source`` naming it) as a validated grid."""
        return heightmap.as_height_grid(values, source=source, copy=copy, nodata=self.nodata,
                                        nodata_fill=self.nodata_fill)


def _filename(props):
    """The ``filename`` as Mitsuba's file resolver finds it. A relative name it finds in none
    of its folders is refused naming them (the scene file's folder, the working directory
    where the process started, ...): "maps/h.npy does not exist" alone did not say where it
    had been looked for, which on a cluster's worker is another machine's folders. A glob
    pattern of tiles (:mod:`mi_heightfield.mosaic`) is looked for the same way, in the first
    folder where it matches a file."""
    name = _string(props, 'filename', None)
    resolver = mi.file_resolver()
    folders = [Path(str(resolver[index])) for index in range(len(resolver))]
    if is_pattern(name):  # tiles (mi_heightfield.mosaic): in the first folder that has any
        found = next((str(folder / name) for folder in folders if glob.glob(str(folder / name))),
                     name)
        if Path(name).is_absolute() or found != name:
            return found
    else:
        found = str(resolver.resolve(name))
    if not Path(name).is_absolute() and not Path(found).exists():
        folders = ', '.join(map(str, folders))
        raise HeightFieldError(f"heightfield: 'filename' {name} is in none of the folders "
                               f"of Mitsuba's file resolver ({folders}); give a path "
                               f"relative to the scene file, or an absolute one")
    return found


def _placement(props):
    """``(to_world, ground, flip_normals, georeference, origin)``: the ``to_world``
    parameter, the map from object space to the GeoTIFF's ground applied before it
    (identity without ``georeference``), both float64 matrices, whether the geometric
    normals are flipped (a north-up ground is a mirror, whose flip the field undoes by
    itself), the field's :class:`~mi_heightfield.geotiff.GeoReference` (None without
    ``georeference``) and its ``ground_origin`` (None: none given, the raster's centre)."""
    to_world = transform_parameter(props, PLUGIN_NAME, 'to_world', mi.ScalarTransform4f(),
                                   error=HeightFieldError)
    matrix = np.array(to_world.matrix, dtype=np.float64)
    flip_normals = _bool(props, 'flip_normals', False)
    origin = _ground_origin(props)
    if not _bool(props, 'georeference', False):
        if origin is not None:
            raise HeightFieldError("heightfield: 'ground_origin' places a georeferenced "
                                   "GeoTIFF; set 'georeference' to true, or drop it")
        return matrix, np.eye(4), flip_normals, None, None
    path = _filename(props) if 'filename' in props else ''
    if not path.lower().endswith(GEOREFERENCED_SUFFIXES):
        raise HeightFieldError("heightfield: 'georeference' places a GeoTIFF or an SRTM tile "
                               "on its ground; give a .tif or .hgt 'filename', or place "
                               "other data with 'to_world'")
    ground = ground_of(path, origin)
    if 'scale' not in props:
        _warn_of_other_height_units(ground, path)
    return matrix, ground.matrix, flip_normals != ground.flip_normals, ground, origin


def _warn_of_other_height_units(ground, path):
    """Warn through Mitsuba's log where the georeferenced file ``path`` names its heights'
    unit and it is not its ground's (heights in feet over a ground in metres, say): without
    a ``scale`` its relief is then drawn out of proportion, by the units' ratio."""
    ratio = ground.true_relief_scale
    if ratio is not None and not np.isclose(ratio, 1.0, rtol=1e-9, atol=0):
        mi.Log(mi.LogLevel.Warn,
               f"{path}: its heights are in {ground.height_units} and its ground in "
               f"{ground.units}, so at scale 1 its relief is drawn {1 / ratio:.4g}x as high "
               f"as it is; for the true relief give scale={ratio:.9g} (times any "
               f"exaggeration: GeoReference.true_relief_scale)")


def _ground_origin(props):
    """The ``ground_origin`` parameter: the CRS coordinates ``(x, y)`` that a georeferenced
    field's world origin lies at (None: its raster's centre), a point or vector whose z is
    0."""
    if 'ground_origin' not in props:
        return None
    if props.type('ground_origin') != mi.Properties.Type.Vector:
        raise HeightFieldError(
            f"heightfield: 'ground_origin' must be a point, the CRS coordinates (x, y) of the "
            f"world origin; write <point name=\"ground_origin\" x=\"...\" y=\"...\"/> in a "
            f"scene file, a list [x, y, 0] in a dict (got {described(props, 'ground_origin')})")
    x, y, z = (float(value) for value in props['ground_origin'])
    if not (np.isfinite(x) and np.isfinite(y)) or z != 0:
        raise HeightFieldError(
            f"heightfield: 'ground_origin' must be finite CRS coordinates (x, y) with z 0, "
            f"got ({x:g}, {y:g}, {z:g}); give the x and y of the point the world origin lies at")
    return x, y


def _check_parameters(props):
    for key in props.keys():
        value = props[key]
        if isinstance(value, mi.Emitter) and not mi.has_flag(value.flags(),
                                                             mi.EmitterFlags.Surface):
            raise HeightFieldError(
                f"heightfield: a nested emitter must be an area light (type 'area'), got "
                f"'{key}', a {value.class_name()}; place other emitters in the scene itself")
        if isinstance(value, mi.Sensor):  # (in a scene file: an unnamed '_arg_0')
            raise HeightFieldError(
                f"heightfield: a nested sensor is not supported, got '{key}', a "
                f"{value.class_name()}: Mitsuba samples a sensor's shape through C++ calls "
                f"that never reach a height field; attach it to a 'rectangle' or 'disk' "
                f"placed on or over the field")
        if isinstance(value, mi.Medium):
            if key not in MEDIA:
                raise HeightFieldError(
                    f"heightfield: a nested medium must be named 'interior' (the side the "
                    f"normal points away from: below, unless flip_normals) or 'exterior', "
                    f"got '{key}'")
        elif key not in PARAMETERS and not isinstance(value, (mi.BSDF, mi.Emitter)):
            raise HeightFieldError(
                f"heightfield: unknown parameter '{key}'; the parameters are "
                f"{', '.join(PARAMETERS)}, a nested bsdf and nested media "
                f"{' and '.join(MEDIA)}")


def _checked_choice(name, value, choices):
    if value not in choices:
        raise HeightFieldError(f"heightfield: unknown {name} '{value}'; use one of "
                               f"{', '.join(choices)}")
    return value


#: The largest object-space height, ``|scale * height|``: beyond it the float32 surface
#: geometry (the cross product of the tangents, for the normal) would overflow.
HEIGHT_LIMIT = 2.0 ** 60
#: The search leaf's steps are unrolled into its kernel: bounds that keep it compilable.
MAX_SEARCH_STEPS = {'search_linear_steps': 256, 'search_binary_steps': 32}


def _real(props, name, default):
    return real_parameter(props, PLUGIN_NAME, name, default, error=HeightFieldError)


def _string(props, name, default):
    return string_parameter(props, PLUGIN_NAME, name, default, error=HeightFieldError)


def _bool(props, name, default):
    return bool_parameter(props, PLUGIN_NAME, name, default, error=HeightFieldError)


def _search_steps(props, name, default, least):
    """A ``search`` leaf's step count: an integer in ``[least, MAX_SEARCH_STEPS]``."""
    return integer_parameter(props, PLUGIN_NAME, name, default, least, MAX_SEARCH_STEPS[name],
                             error=HeightFieldError)


def _checked_scale(value):
    """``value`` as the height scale: finite and non-zero in float32, as the kernels
    use it."""
    scale = float(value)
    if not np.isfinite(scale) or scale == 0:
        raise HeightFieldError(f"heightfield: 'scale' must be finite and non-zero, got "
                               f"{scale} (a zero scale would flatten the field; use a "
                               f"tiny value such as 1e-6 for an almost flat one)")
    if not np.finfo(np.float32).tiny <= abs(scale) <= HEIGHT_LIMIT:
        raise HeightFieldError(f"heightfield: 'scale' = {scale:g} is outside float32's "
                               f"usable range ({np.finfo(np.float32).tiny:.3g} .. "
                               f"{HEIGHT_LIMIT:.3g} in magnitude); rescale the heights "
                               f"instead")
    return scale


def _checked_height_range(largest, scale):
    """Refuse heights whose object-space magnitude ``|scale| * largest`` exceeds
    :data:`HEIGHT_LIMIT`."""
    if largest * abs(scale) > HEIGHT_LIMIT:
        raise HeightFieldError(f"heightfield: heights times 'scale' reach "
                               f"{largest * abs(scale):.3g}, beyond {HEIGHT_LIMIT:.3g}, where "
                               f"the float32 surface geometry overflows; rescale the heights "
                               f"or 'scale'")


def _checked_to_world(matrix):
    """``matrix`` (float64 4x4, the whole object-to-world map) if it is finite, also in
    float32 (the surface geometry's precision), affine, and its linear part invertible (a
    condition below 2^40); a field cannot be placed by a singular map. A projective last
    row had been half applied: rays were traced through its inverse, the surface placed
    by the affine part alone, so hits lay off the surface (by 0.15 for a last row of
    0, 0, 0.5, 1)."""
    if not np.isfinite(matrix).all():
        raise HeightFieldError("heightfield: 'to_world' must be finite, got NaN or Inf "
                               "entries")
    if not np.array_equal(matrix[3], [0, 0, 0, 1]):
        raise HeightFieldError(f"heightfield: 'to_world' must be affine, its last row "
                               f"0, 0, 0, 1, got {', '.join(f'{v:g}' for v in matrix[3])} "
                               f"(a projective map cannot place a height field)")
    with np.errstate(over='ignore'):
        if not np.isfinite(matrix.astype(np.float32)).all():
            raise HeightFieldError(f"heightfield: 'to_world' (after the georeference, if any) "
                                   f"reaches {np.abs(matrix).max():.3g}, beyond float32's "
                                   f"range, in which the surface geometry is computed; "
                                   f"scale the scene down")
    spread = np.linalg.svd(matrix[:3, :3], compute_uv=False)
    if not spread[-1] > spread[0] * 2.0 ** -40:
        raise HeightFieldError(f"heightfield: 'to_world' must be invertible; its linear "
                               f"part's singular values are {', '.join(f'{v:.3g}' for v in spread)}"
                               f" (a zero scale flattens the field: use 'scale' for heights)")
    return matrix


def _checked_lod_angle(value):
    angle = float(value)
    if not np.isfinite(angle) or not 0 <= angle < np.pi:
        raise HeightFieldError(f"heightfield: 'lod_angle' must be an angle in radians in "
                               f"[0, pi), got {angle} (0 is exact; a pixel's angular size, "
                               f"fov / width, is a good choice)")
    return angle


def _checked_data(data, scale, reading):
    """Validate a ``data`` tensor given through ``mi.traverse`` (kept on the device) as a
    load validates heights: finite, within :data:`HEIGHT_LIMIT` once scaled, and without
    the field's ``nodata`` value or the conventional no-data sentinels unless the field
    was loaded with ``nodata_fill='keep'`` (``reading``: its :class:`HeightReading`).
    Returns its ``(rows, cols)``: a ``(rows, cols, 1)`` tensor (a one-channel
    ``mi.Bitmap``'s) is taken as the load takes it (an update had refused it)."""
    shape = tuple(data.shape)
    if not (len(shape) == 2 or (len(shape) == 3 and shape[2] == 1)):
        raise HeightFieldError(f"heightfield: 'data' must be a 2-D tensor of at least 2x2 "
                               f"heights (or rows x cols x 1), got shape {shape}")
    shape = heightmap.checked_grid_shape(shape, "heightfield 'data'")  # 2x2 up, memory
    # One reduction: the largest magnitude, infinite where a sample is NaN or Inf.
    values = data.array
    largest = dr.max(dr.select(dr.isfinite(values), dr.abs(values), dr.inf))[0]
    if not np.isfinite(largest):
        raise HeightFieldError("heightfield: 'data' contains NaN or Inf heights; fill them "
                               "first (mi_heightfield.heightmap.as_height_grid(..., "
                               "nodata_fill='nearest')); from an optimizer's step, lower "
                               "its learning rate (the field keeps its last heights)")
    _checked_height_range(largest, scale)
    if reading.nodata_fill == 'keep':
        return shape
    _reject_nodata(values, reading.nodata, largest)
    if heightmap.may_hold_sentinel(largest):
        heightmap.reject_sentinels(data.numpy().reshape(shape), "heightfield 'data'",
                                   reading.nodata)
    return shape


def _reject_nodata(values, nodata, largest):
    """Refuse heights ``values`` (largest magnitude ``largest``) that hold the field's
    ``nodata`` value: an update is not filled, so they would have become real heights
    (pits at -500, say), where the load had refused or filled them."""
    if nodata is None or abs(nodata) > largest:
        return
    missing = dr.count(values == nodata)[0]
    if missing:
        raise HeightFieldError(
            f"heightfield: 'data' holds {missing} sample{'s' if missing > 1 else ''} equal to "
            f"the field's 'nodata' ({nodata:.9g}); an update takes heights as they are, so "
            f"fill them first (mi_heightfield.heightmap.as_height_grid(heights, "
            f"nodata={nodata:.9g}, nodata_fill='nearest'))")


def leaf_intersector(name, linear_steps=8, binary_steps=4):
    """The leaf function called ``name`` (see :mod:`mi_heightfield.leaf`)."""
    _checked_choice('leaf', name, leaves.LEAVES)
    if name == 'bilinear':
        return leaves.intersect_bilinear
    if name == 'triangles':
        return leaves.intersect_triangles
    return leaves.search_intersector(linear_steps, binary_steps)  # steps checked by the caller


#: The parameters ``mi.traverse`` exposes that shape the field; the others (its BSDF's, its
#: media's) leave it as it is when they change.
GEOMETRY_PARAMETERS = ('data', 'scale', 'to_world')
#: How much larger than the field's own box the bounds the scene holds for it may be, per
#: axis: this factor times the box's extent, plus this fraction of its largest extent.
SCENE_BOX_LOOSENESS = (2.0, 0.25)


#: Grid-space directions of unit world directions whose largest component lies outside
#: ``[2^-LIMIT, 2^LIMIT]`` are rescaled by a power of two for the traversal (see
#: :func:`traversal_t_unit`).
DIRECTION_EXPONENT_LIMIT = 64


def traversal_t_unit(grid_from_world):
    """``None``, or the world-space ``t`` per unit of the traversal's own ``t`` (a power
    of two, as opaque ``(Float64, Float)``) for a field whose grid-space directions are far
    from unit length.

    A field placed by a ``to_world`` of 1e37 (or 1e-36) has grid-space ray directions of
    about 1e-36 (or 1e37) cells per unit: near float32's least normal number the stepping's
    replacement of tiny components took over whole directions (2.3% of the rays missed
    their hit at 1e37, 19% at 3e37), and near its largest the reciprocals lost their
    precision (0.03% at 1e-36). The traversal then runs on the direction times that unit,
    of about one cell per unit, and its ``t`` is mapped back: exactly, as both are powers of
    two. ``grid_from_world`` is the float64 4x4 matrix; fields within the limits keep the
    kernels without the rescale."""
    largest = float(np.abs(grid_from_world[:3, :3]).max())
    exponent = int(np.round(np.log2(largest)))
    if abs(exponent) <= DIRECTION_EXPONENT_LIMIT:
        return None
    unit = 2.0 ** -exponent
    return dr.opaque(mi.Float64, unit), dr.opaque(mi.Float, unit)


#: The culling box's widening relative to its extent and its corners' magnitudes.
CULL_BOX_WIDENING = 2.0 ** -16
#: The slab test's widening relative to the ray origin's magnitude (its coordinates'
#: absolute sum), for the rounding of ``box - o``.
CULL_ORIGIN_ROUNDING = 2.0 ** -18
#: A ray's range widened by this factor for the culling test (rounding of ``t``).
CULL_T_WIDENING = 1 + 2.0 ** -16


def culling_box(box):
    """The world-space box ``box`` (a ``mi.ScalarBoundingBox3f``) widened for a float32
    slab test that must never cull a ray that meets it (the traversal widens the field's
    own box by its slack as well), as opaque ``(lo, hi)`` ``mi.Point3f``: an update moves
    it without compiling the kernels again."""
    lo, hi = np.array(box.min, dtype=np.float64), np.array(box.max, dtype=np.float64)
    margin = CULL_BOX_WIDENING * ((hi - lo).max() + np.abs(lo).max() + np.abs(hi).max())
    return (dr.opaque(mi.Point3f, (lo - margin).tolist()),
            dr.opaque(mi.Point3f, (hi + margin).tolist()))


def origin_rounding(ray):
    """The rounding of float32 positions computed from ``ray``'s origin (its coordinates'
    absolute sum times :data:`CULL_ORIGIN_ROUNDING`): it grows with the origin's distance
    from the world's origin."""
    return (dr.abs(ray.o.x) + dr.abs(ray.o.y) + dr.abs(ray.o.z)) * CULL_ORIGIN_ROUNDING


def culled_range(lo, hi, ray, tmax):
    """``(t_lo, t_hi)``, the float32 slab interval of the world-space ``ray`` within the box
    ``lo``, ``hi`` (a :func:`culling_box`) and ``[0, tmax]``, each slab widened by the
    rounding of the ray's origin; empty where ``t_lo > t_hi * CULL_T_WIDENING``."""
    reach = origin_rounding(ray)
    inv = dr.rcp(ray.d)
    t_lo, t_hi = mi.Float(0), mi.Float(tmax)
    for axis in range(3):
        t_a = (lo[axis] - reach - ray.o[axis]) * inv[axis]
        t_b = (hi[axis] + reach - ray.o[axis]) * inv[axis]
        t_lo = dr.maximum(dr.minimum(t_a, t_b), t_lo)
        t_hi = dr.minimum(dr.maximum(t_a, t_b), t_hi)
    return t_lo, t_hi


def box_may_meet(lo, hi, ray, tmax):
    """False where ``ray`` surely misses the box ``lo``, ``hi`` (a :func:`culling_box`)
    within ``[0, tmax]`` (:func:`culled_range`; a NaN slab counts as met)."""
    t_lo, t_hi = culled_range(lo, hi, ray, tmax)
    return ~(t_lo > t_hi * CULL_T_WIDENING)


def scene_box_for(exact, held):
    """The bounds the scene should hold for a field whose box is now ``exact``, given those
    it ``held`` (None at load): ``held`` itself where it contains ``exact`` and is not too
    loose (:data:`SCENE_BOX_LOOSENESS`), else their union where that is not, else
    ``exact``. Bounds that keep their union converge to an animation's envelope (waves
    whose crest rises and falls), so that updates soon stop changing them."""
    factor, share = SCENE_BOX_LOOSENESS
    size = np.array(exact.extents(), dtype=np.float64)
    allowed = factor * size + share * size.max()

    def fits(box):
        return (box.contains(exact)
                and (np.array(box.extents(), dtype=np.float64) <= allowed).all())

    if held is not None and fits(held):
        return held
    if held is not None:
        union = mi.ScalarBoundingBox3f(held)
        union.expand(exact)
        if fits(union):
            return union
    return mi.ScalarBoundingBox3f(exact)


#: The face attribute that keeps a field out of the meshes Mitsuba's loader merges.
UNMERGED_ATTRIBUTE = 'face_heightfield'


class HeightField(mi.Mesh):
    """A height field traced with a maximum mipmap (see the module docstring)."""

    def __init__(self, props):
        _check_parameters(props)
        self.reading = HeightReading.of(props)
        heights, nodata = _read_heights(props, self.reading)
        # Updates, heights, are checked against the load's no-data value as a height (a
        # file's own included, through its scale and offset).
        self._update_reading = replace(self.reading, nodata=nodata)
        self.scale = mi.Float(_checked_scale(_real(props, 'scale', 1.0)))
        self.leaf = _string(props, 'leaf', 'bilinear')
        # The leaf and its search steps: fields of the same kind share a traced table.
        self.leaf_kind = (self.leaf, _search_steps(props, 'search_linear_steps', 8, 1),
                          _search_steps(props, 'search_binary_steps', 4, 0))
        self._intersect_leaf = leaf_intersector(*self.leaf_kind)
        self.lod_angle = _checked_lod_angle(_real(props, 'lod_angle', 0.0))
        self.normals = _checked_choice('normals', _string(props, 'normals', 'smooth'), NORMALS)
        # Where a GeoTIFF's field lies on its ground, for the checks of tiles that will not
        # meet (mi_heightfield.tile_checks).
        matrix, self._ground64, self.flip_normals, self.ground, self.ground_origin = \
            _placement(props)
        _checked_to_world(matrix @ self._ground64)
        self.to_world = mi.ScalarTransform4f(matrix.astype(np.float32))
        # A field with an area light gets texture coordinates (all zero), so that its
        # radiance texture can be traced: Mitsuba records every emitter's C++ sampling in
        # its symbolic calls, and a textured area light asks its shape for
        # ``eval_parameterization``, which refuses a mesh without them (the package samples
        # the field itself: mi_heightfield.lights). Other fields have none, and the kernels
        # of their scenes stay as they were.
        glows = any(isinstance(props[key], mi.Emitter) for key in props.keys())
        super().__init__(props.id() or PLUGIN_NAME, 3, 1, props, has_vertex_texcoords=glows)
        # Mitsuba's loader merges the meshes of a scene that share a BSDF (and media) into
        # one, unless they carry attributes: the field, a mesh to Mitsuba, would become a
        # plain mesh of its bounding triangle, and vanish from the render.
        self.add_attribute(UNMERGED_ATTRIBUTE, 1, [0.0])
        self.mipmap = MaxMipmap(mi.Float(heights.ravel()), *heights.shape)
        _checked_height_range(max(map(abs, self.mipmap.height_range)), self.scale[0])
        self.data = mi.TensorXf()
        self._tracked_data = None  # the accepted heights, where tracked (_roll_back)
        self._view_data()
        self._commit(matrix)

    # -- parameters and updates ---------------------------------------------------------

    _mesh_buffers = False
    _scene_box = None  # the bounds the scene holds for the field (bbox); None before load

    def traverse(self, callback):
        if self._mesh_buffers:
            super().traverse(callback)
            return
        # Differentiable, and discontinuous as a mesh's vertex positions (silhouettes and
        # shadows move with them); the placement is not differentiable.
        moving = mi.ParamFlags.Differentiable | mi.ParamFlags.Discontinuous
        callback.put('data', self.data, moving)
        callback.put('scale', self.scale, moving)
        callback.put('to_world', self.to_world, mi.ParamFlags.NonDifferentiable)
        callback.put('bsdf', self.bsdf(), mi.ParamFlags.Differentiable)
        if self.emitter() is not None:
            callback.put('emitter', self.emitter(), mi.ParamFlags.Differentiable)
        for name, medium in (('interior_medium', self.interior_medium()),
                             ('exterior_medium', self.exterior_medium())):
            if medium is not None:
                callback.put(name, medium, mi.ParamFlags.Differentiable)

    def parameters_changed(self, keys=()):
        """Validate and apply new ``data`` / ``scale`` / ``to_world`` (those of ``keys``; all
        three where it is empty); roll back on error. Only new heights rebuild the mipmap:
        an update of the scale or the placement alone re-derives what the kernels read, one
        of the BSDF's or the media's parameters alone leaves the field as it is (each had
        rebuilt the mipmap from its heights: 65 ms at 4097^2 on two cores, 1 ms now)."""
        if 'vertex_positions' in keys:  # the bounding-box triangle (see _set_bbox_triangle)
            super().parameters_changed(keys)
            return
        changed = set(keys or GEOMETRY_PARAMETERS) & set(GEOMETRY_PARAMETERS)
        if not changed:
            return
        try:
            if dr.width(self.scale) != 1:
                raise HeightFieldError(f"heightfield: 'scale' must hold one value, got "
                                       f"{dr.width(self.scale)}")
            scale = _checked_scale(self.scale[0])
            if 'data' in changed:
                shape = _checked_data(self.data, scale, self._update_reading)
            else:
                _checked_height_range(max(map(abs, self.mipmap.height_range)), scale)
            matrix = self._given_to_world()
            _checked_to_world(matrix @ self._ground64)
        except (HeightFieldError, ValueError):
            self._roll_back(changed)
            raise
        if 'data' in changed:
            self._rebuild(shape)
        self._commit(matrix)

    def _given_to_world(self):
        """The float64 matrix of the ``to_world`` parameter after an update: the one the
        field is placed with while the parameter holds its float32 rounding (what
        ``mi.traverse`` exposes), else the parameter's new value. A placement read in
        float64 (a scene file's, an ``mi.ScalarTransform4d``) had been rounded to float32
        by every update, also of the heights or the scale alone: a tile at x = 123554.006
        moved by 1.8e-3 and opened a crack at its seam, through which 8.4% of the rays
        landing within 8e-3 of it fell."""
        given = np.array(self.to_world.matrix, dtype=np.float64)
        if np.array_equal(given, self._user_to_world64.astype(np.float32)):
            return self._user_to_world64
        return given

    def _rebuild(self, shape):
        """Build the mipmap of the new ``data`` (``shape``: its rows and columns), in place
        for a grid of the same size, and make ``data`` its view."""
        if shape == (self.mipmap.rows, self.mipmap.cols):
            self.mipmap.update(dr.detach(self.data.array))
        else:
            self.mipmap = MaxMipmap(dr.detach(self.data.array), *shape)
        # Differentiated heights stay the caller's, and are what a refused update restores.
        self._tracked_data = mi.TensorXf(self.data) if dr.grad_enabled(self.data) else None
        if self._tracked_data is None:
            self._view_data()

    def _view_data(self):
        """Make ``data`` the mipmap's heights, row-major and unevaluated (no memory held).
        In place: the ``SceneParameters`` of ``mi.traverse`` hold this very object."""
        mip = self.mipmap
        mi.set_property(self.data, mi.TensorXf(mip.heights, (mip.rows, mip.cols)))
        self._data_index = self.data.array.index

    def release_data_copy(self):
        """Drop the row-major copy of the heights that evaluating ``data`` made, unless
        ``data`` has been given new heights since (they wait for ``params.update()``).
        ``SceneParameters.update`` evaluates every parameter it holds, so without this a
        field that was not updated would keep a second copy; the integrators call it
        before they render. Heights whose gradients are tracked stay: the hits' geometry
        reads them (:meth:`_differentiable_geometry`)."""
        array = self.data.array
        if array.index_ad:  # tracked, also while the primal render suspends gradients
            return
        if array.index == self._data_index and array.state != dr.VarState.Unevaluated:
            self._view_data()

    def mipmap_moved(self):
        """View ``data`` from the mipmap's arrays again after they were replaced by others
        of the same values (views of a table's pool, :func:`~mi_heightfield.mipmap.
        pooled`), so that the arrays they replaced are freed; unless ``data`` has been
        given new heights since (they wait for ``params.update()``) or its gradients are
        tracked."""
        array = self.data.array
        if array.index == self._data_index and not array.index_ad:
            self._view_data()

    geometry_version = 0  # counts the commits: a table of fields made before is stale

    def _commit(self, user_to_world):
        """Derive everything the kernels read from the current parameters (``to_world``'s
        float64 matrix given)."""
        self.geometry_version += 1
        self._user_to_world64 = user_to_world
        to_world = user_to_world @ self._ground64
        mip = self.mipmap
        scale = float(self.scale[0])
        grid_from_object = np.diag([mip.nx / 2, mip.ny / 2, 1 / scale, 1.0])
        grid_from_object[:2, 3] = [mip.nx / 2, mip.ny / 2]
        self._to_world64 = to_world
        self._grid_from_world64 = grid_from_object @ np.linalg.inv(to_world)
        # Double precision: rays far from the field, or grazing its border, keep their hit.
        self._grid_from_world = dr.opaque(mi.Transform4d(self._grid_from_world64))
        self._t_unit = traversal_t_unit(self._grid_from_world64)
        # In float32, for the derivatives of hits (_attached_hit), whose values it leaves.
        self._grid_from_world32 = dr.opaque(mi.Transform4f(
            self._grid_from_world64.astype(np.float32)))
        self._to_world = dr.opaque(mi.Transform4f(to_world))
        self._scale = dr.opaque(mi.Float, scale)
        self._accepted_scale = mi.Float(self.scale)  # tracked where it is (_roll_back)
        # World-space width of one cell (the longer axis) and of one raw height unit: the
        # level-of-detail test compares node widths and heights with lod_angle * distance.
        # Opaque, as the values above: as literals they had compiled the render kernel anew
        # after every update of the scale, the placement or the grid's size.
        self._cell_width = dr.opaque(mi.Float, max(np.linalg.norm(to_world[:3, 0]) * 2 / mip.nx,
                                                   np.linalg.norm(to_world[:3, 1]) * 2 / mip.ny))
        self._height_unit = dr.opaque(mi.Float, abs(scale) * np.linalg.norm(to_world[:3, 2]))
        # Geometric normals are cross(dp_du, dp_dv), which a mirroring to_world flips;
        # shading normals (transformed by the inverse transpose) must follow them.
        self._normal_sign = dr.opaque(mi.Float, (-1.0 if self.flip_normals else 1.0) * float(
            np.sign(np.linalg.det(to_world[:3, :3]))))
        self._distribution = None  # of the triangles' areas, rebuilt when sampled
        exact = self.exact_bbox()
        self._hold_scene_box(exact)
        self._cull_box = culling_box(exact)

    def _roll_back(self, changed):
        """Restore the parameters ``changed`` (names among :data:`GEOMETRY_PARAMETERS`) to
        those of the last accepted update (the mipmap still holds its heights), in place:
        the ``SceneParameters`` of ``mi.traverse`` hold these very objects, and a later
        update through them must reach the field. Heights and a scale whose gradients were
        tracked are restored as the very variables that were accepted, still tracked, and
        the parameters that did not change are left alone (a refused placement or NaN
        heights from an optimizer's step had made them the field's detached values, whose
        gradients later renders left at zero without a word)."""
        if 'data' in changed:
            if self._tracked_data is None:
                self._view_data()
            else:
                mi.set_property(self.data, self._tracked_data)
        if 'scale' in changed:
            mi.set_property(self.scale, self._accepted_scale)
        if 'to_world' in changed:
            mi.set_property(self.to_world,
                            mi.ScalarTransform4f(self._user_to_world64.astype(np.float32)))

    def _hold_scene_box(self, exact):
        """Make the bounds the scene holds for the field (:meth:`bbox`) contain its box
        ``exact``, changing them only where they do not, or where they have grown too loose
        (:func:`scene_box_for`). The scene rebuilds Embree's BVH over all of its meshes
        whenever a shape's bounds change (Mitsuba 3.9.1's one BVH per scene): beside a
        524,288-triangle mesh, 0.46 s for each update of a field's heights, while bounds
        that still hold the field need no rebuild."""
        box = scene_box_for(exact, self._scene_box)
        if box is not self._scene_box:
            self._scene_box = box
            self._set_bbox_triangle(box)

    def _set_bbox_triangle(self, box):
        """Make the single (degenerate) triangle span ``box``: right scene bounds, no hits."""
        self._mesh_buffers = True  # let mi.traverse see the mesh's own buffers, once
        try:
            params = mi.traverse(self)
        finally:
            self._mesh_buffers = False
        params['vertex_positions'] = mi.Float(np.array([box.min, box.max, box.max]).ravel())
        params['faces'] = mi.UInt32([0, 1, 2])
        params.update()

    # -- geometry ---------------------------------------------------------------------

    @property
    def object_to_world(self):
        """The whole map from object space to the world: the georeference (if any), then
        ``to_world``."""
        return mi.ScalarTransform4f(self._to_world64.astype(np.float32))

    def world_axes(self):
        """Unit world-space directions of the field's x, y and up (object z) axes, as
        ``mi.ScalarVector3f``: the frame in which :mod:`mi_heightfield.grouping` groups
        rays by direction."""
        return [mi.ScalarVector3f(axis / np.linalg.norm(axis))
                for axis in self._to_world64[:3, :3].T]

    def object_bbox(self):
        """Object-space bounds: ``[-1, 1]^2`` by the scaled height range."""
        lo, hi = sorted(float(self.scale[0]) * h for h in self.mipmap.height_range)
        return mi.ScalarBoundingBox3f([-1, -1, lo], [1, 1, hi])

    def bbox(self):
        """World-space bounds that contain the field, those the scene and Embree hold for
        it: its :meth:`exact_bbox` at load, kept by updates that stay within them and do
        not leave them much larger than the field (:func:`scene_box_for`), so that an
        animated field's updates rebuild no BVH over the scene's meshes."""
        return mi.ScalarBoundingBox3f(self._scene_box)

    def exact_bbox(self):
        """The field's world-space bounding box as it is now: its object-space box
        (:meth:`object_bbox`) through ``to_world``."""
        box, local = mi.ScalarBoundingBox3f(), self.object_bbox()
        for corner in range(8):
            corner = np.append(np.array(local.corner(corner), dtype=np.float64), 1.0)
            box.expand(mi.ScalarPoint3f((self._to_world64 @ corner)[:3]))
        return box

    # -- ray queries (signatures of mi.Shape) -------------------------------------------

    def trace(self, ray, active=True, any_hit=False, counters=None, view=None):
        """Traverse the field with world-space ``ray``: a :class:`TraversalResult`.

        ``any_hit`` runs the shadow-ray kernel, which only finds out whether the ray is
        blocked; ``counters`` collects a profile (see
        :func:`mi_heightfield.traversal.traverse`). ``view``, a
        :class:`~mi_heightfield.horizon.PinholeView`, starts the rays that pass through
        its position where its horizon table says they may first meet the field (camera
        rays; the same hits)."""
        # The traversal itself is piecewise constant: its hits are found on the detached
        # ray, and compute_surface_interaction attaches them again.
        ray = dr.detach(ray)
        o = self._grid_from_world @ mi.Point3d(ray.o)
        d = self._grid_from_world @ mi.Vector3d(ray.d)
        maxt, angle = ray.maxt, dr.norm(ray.d) * self.lod_angle
        if self._t_unit is not None:  # the traversal's t in units of _t_unit world t
            unit64, unit = self._t_unit
            d, maxt, angle = d * unit64, mi.Float64(maxt) / unit64, angle * unit
        footprint = None
        if self.lod_angle > 0:  # cells and raw height units per unit of t within lod_angle
            footprint = lod_footprint(angle, self._cell_width, self._height_unit)
        tmin, near_start = 0.0, None
        table = None if any_hit else self.horizon_table(view)
        if table is not None:
            tmin, near_start = table.starts(o, d, active)
        result = traverse(self.mipmap, self._intersect_leaf, o, d, tmin, maxt, active,
                          footprint=footprint, any_hit=any_hit, counters=counters,
                          near_start=near_start)
        if self._t_unit is not None:
            result.t = result.t * self._t_unit[1]
        return result

    _horizon = None  # (key, table): the horizon table of the last view traced

    def horizon_table(self, view):
        """The :class:`~mi_heightfield.horizon.HorizonTable` of ``view`` over the field as
        it is now (made when the view or the field changes), or ``None`` (no view, a
        view the table cannot serve, or a level of detail, whose hits may lie before the
        surface's)."""
        if view is None or self.lod_angle > 0:
            return None
        key = (view.key, self.geometry_version)
        if self._horizon is None or self._horizon[0] != key:
            self._horizon = None  # the last one freed first
            self._horizon = (key, view.table(self.mipmap, self._grid_from_world64))
        return self._horizon[1]

    # What a table of fields (mi_heightfield.field_table) reads of each of its fields.
    @property
    def intersect_leaf(self):
        """The leaf intersector the traversal calls (:func:`leaf_intersector`)."""
        return self._intersect_leaf

    @property
    def grid_from_world64(self):
        """The float64 4x4 matrix from world space to grid space (NumPy)."""
        return self._grid_from_world64

    @property
    def culling_bounds(self):
        """The world-space box of :meth:`may_meet`, as opaque ``(lo, hi)``."""
        return self._cull_box

    @property
    def placement(self):
        """What the surface interactions apply, as opaque values: the float32 object-to-world
        transform, the sign of the transformed shading normals (-1 where ``flip_normals``
        or a mirroring ``to_world``, but not both, turns them) and the value of ``scale``."""
        return self._to_world, self._normal_sign, self._scale

    @property
    def lod_units(self):
        """``(lod_angle, cell width, raw height unit)`` as Python floats: the world-space
        sizes the level of detail divides a ray's cone by (:func:`lod_footprint`), for a
        table of fields to read per lane."""
        return self.lod_angle, float(self._cell_width[0]), float(self._height_unit[0])

    @property
    def rescales_t(self):
        """Whether the traversal runs in a rescaled ``t`` (:func:`traversal_t_unit`)."""
        return self._t_unit is not None

    def may_meet(self, ray, tmax):
        """False where the world-space ``ray`` surely misses the field's box within
        ``[0, tmax]`` (:func:`box_may_meet` of its :func:`culling_box`): what a scene of
        several fields tests to skip a field's traversal in packets whose rays all pass
        beside it."""
        return box_may_meet(*self._cull_box, ray, tmax)

    def ray_intersect_preliminary(self, ray, coherent=False, active=True, view=None):
        result = self.trace(ray, active, view=view)
        return preliminary_intersection(
            result.t, result.u, result.v, result.cell_x, result.cell_y,
            dr.opaque(mi.Int32, self.mipmap.nx),
            dr.select(result.hit, mi.ShapePtr(self), dr.zeros(mi.ShapePtr)))

    def ray_test(self, ray, coherent=False, active=True):
        return self.trace(ray, active, any_hit=True).hit

    def compute_surface_interaction(self, ray, pi, ray_flags=mi.RayFlags.All,
                                    recursion_depth=0, active=True):
        """World-space surface interaction of a hit found by :meth:`ray_intersect_preliminary`.

        ``p`` lies on the leaf's surface (evaluated from the cell and ``(u, v)``, more
        accurate than ``ray(t)``), ``n`` is the geometric normal (``+z`` in object
        space), ``uv`` covers the field in ``[0, 1]^2`` and ``dp_du``, ``dp_dv`` are the
        world-space derivatives along it; the shading frame is ``n`` with its tangent
        along ``dp_du``, as on Mitsuba's meshes. Where gradients of the heights, the
        scale or the ray are tracked, ``t``, ``p``, ``uv`` and the frames carry them
        (:meth:`_attached_hit`).
        """
        active = mi.Bool(active) & dr.isfinite(pi.t)
        ix, iy = unpacked_cell(pi.prim_index, dr.opaque(mi.UInt32, self.mipmap.nx))
        u, v, t = pi.prim_uv.x, pi.prim_uv.y, pi.t
        heights, scale = self._differentiable_geometry()
        corners = None  # gathered in object_geometry, unless the attached hit needs them
        if heights is not None or dr.grad_enabled(self.scale, ray):
            corners = hit_corners(self.mipmap, ix, iy, active, heights)
            t, u, v = self._attached_hit(ray, t, ix, iy, u, v, corners, scale, active)
        geometry = object_geometry(self.mipmap, self.leaf, scale, ix, iy, u, v, active,
                                   heights, corners)

        def shading_normal(n):
            if self.normals == 'flat':
                return n
            n_object = smooth_normal(self.mipmap, scale, ix, iy, u, v, active, heights)
            return self._normal_sign * dr.normalize(self._to_world @ mi.Normal3f(n_object))
        return interaction_at(ray, pi, active, t, geometry, self._to_world, self.flip_normals,
                              shading_normal, mi.ShapePtr(self))

    def _differentiable_geometry(self):
        """``(heights, scale)`` for the hit's geometry: ``heights`` the row-major ``data``
        where its gradients are tracked (else ``None``: the mipmap's detached tiles), and
        the scale, the opaque one carrying the gradient of ``scale`` where that is
        tracked."""
        heights = self.data.array if dr.grad_enabled(self.data) else None
        scale = self._scale
        if dr.grad_enabled(self.scale):
            scale = dr.replace_grad(scale, self.scale)
        return heights, scale

    def _attached_hit(self, ray, t, ix, iy, u, v, corners, scale, active):
        """The hit's ``(t, u, v)`` with the derivatives of the point where ``ray`` meets
        the surface as both move (the interior derivative: the point slides along the ray,
        as on Mitsuba's meshes without ``FollowShape``); the values are the traversal's.

        In grid space (the ray ``o + t d``, heights in raw units ``z / scale``), the gap
        ``g = o.z + t d.z - (scale / scale_0) h(o.x + t d.x - ix, o.y + t d.y - iy)``
        between the ray and the cell's surface vanishes at the hit. Its derivative with
        respect to the parameters (the heights, the scale, the ray) at a fixed ``t`` over
        its derivative along the ray gives ``dt = -dg / g'(t)`` (the implicit function
        theorem), and ``u``, ``v`` follow the ray to that ``t``. Where the ray grazes the
        surface (``g' = 0``) the derivative is left out, and so are lanes without a hit
        (whose infinite ``t`` would make the values NaN). ``corners``: the cell's heights
        (:func:`~mi_heightfield.surface.hit_corners`)."""
        o, d = self._grid_from_world32 @ ray.o, self._grid_from_world32 @ ray.d
        t = dr.select(active, t, 0)

        def along_ray(t):
            # The ray's in-cell point at t, with the hit's values (t is the hit's).
            gx, gy = dr.fma(d.x, t, o.x), dr.fma(d.y, t, o.y)
            return dr.replace_grad(u, gx), dr.replace_grad(v, gy)
        h, slope_u, slope_v = height_and_slopes(self.leaf, corners, *along_ray(t))
        relative = scale / dr.detach(scale)
        gap = dr.fma(d.z, t, o.z) - relative * h
        slope = dr.detach(d.z - relative * (slope_u * d.x + slope_v * d.y))
        t_moved = dr.select(active & (slope != 0), t - (gap - dr.detach(gap)) / slope, t)
        return (t_moved, *along_ray(t_moved))

    def _triangle_areas(self):
        """World-space areas of the two triangles of every cell, as the tessellated mesh
        splits it: entry ``2 * cell`` the lower one (``v <= u``), ``2 * cell + 1`` the
        upper one; ``cell = iy * nx + ix``."""
        mip = self.mipmap
        cell = dr.arange(mi.UInt32, mip.nx * mip.ny)
        iy = cell // mip.nx
        ix = cell - iy * mip.nx

        def corner(dx, dy):
            gx, gy = mi.Float(ix + dx), mi.Float(iy + dy)
            h = sample_height(mip, iy + dy, ix + dx)
            return self._to_world @ mi.Point3f(2 * gx / mip.nx - 1, 2 * gy / mip.ny - 1,
                                               self._scale * h)
        p00, p10, p01, p11 = corner(0, 0), corner(1, 0), corner(0, 1), corner(1, 1)
        lower = 0.5 * parallelogram_area(p10 - p00, p11 - p00)
        upper = 0.5 * parallelogram_area(p11 - p00, p01 - p00)
        areas = dr.empty(mi.Float, 2 * mip.nx * mip.ny)
        dr.scatter(areas, lower, 2 * cell)
        dr.scatter(areas, upper, 2 * cell + 1)
        return areas

    def surface_area(self):
        """World-space area of the two triangles of every cell (the bilinear patches' area
        to second order in the cell size), summed on the device."""
        return float(dr.sum(self._triangle_areas())[0])

    # -- position sampling (signatures of mi.Shape) -------------------------------------
    #
    # The base mi.Mesh would sample its one degenerate triangle (points on the bounding
    # box's diagonal, a density of ~1e6), and its sample_direction gave NaN: a point is
    # sampled on a cell's triangle chosen by area, mapped to the leaf's surface at the same
    # (u, v), with the density of that map.

    def position_distribution(self):
        """The distribution of the triangles (:meth:`_triangle_areas`) by area, built on
        the first sample after each update (two floats per triangle, 16 bytes per sample;
        not within a symbolic loop, where no array can be computed: an area light's field
        builds it before, :mod:`mi_heightfield.lights`)."""
        if self._distribution is None:
            self._distribution = mi.DiscreteDistribution(self._triangle_areas())
        return self._distribution

    def _position_sample(self, triangle, ix, iy, u, v, pmf, time, active):
        """The position sample at in-cell ``(u, v)`` of cell ``(ix, iy)``, whose triangle
        was chosen with probability ``pmf``: uniform in ``(u, v)`` over the triangle
        (density 2), divided by the area the surface has per unit of ``(u, v)``."""
        mip = self.mipmap
        heights, scale = self._differentiable_geometry()
        p, dp_du, dp_dv, uv = object_geometry(mip, self.leaf, scale, ix, iy, u, v, active,
                                              heights)
        dp_du, dp_dv = self._to_world @ dp_du, self._to_world @ dp_dv
        nx, ny = dr.opaque(mi.Float, mip.nx), dr.opaque(mi.Float, mip.ny)
        jacobian = parallelogram_area(dp_du / nx, dp_dv / ny)
        ps = dr.zeros(mi.PositionSample3f, dr.width(triangle))
        ps.p = self._to_world @ p
        ps.n = geometric_normal(dp_du, dp_dv, self.flip_normals)
        ps.uv = uv
        ps.time = time
        ps.pdf = dr.select(active & (jacobian > 0), 2 * pmf / jacobian, 0)
        return ps

    def sample_position(self, time, sample, active=True):
        """A point of the surface for the 2-D ``sample``: a triangle of a cell by its area,
        uniformly in ``(u, v)`` over it, on the leaf's surface (for ``triangles``, uniform
        over the area, as a mesh's); ``pdf`` per unit of world-space area. The sample's
        components are used as ``mi.Mesh`` uses them (``y`` picks the triangle and, reused,
        is the second of the triangle's coordinates), so that the field's area light, given
        the sample its scene gives the tessellated mesh's, samples the mesh's point, and
        the ``x`` that the scene's choice of an emitter has reused is not reused again."""
        triangle, reused, pmf = self.position_distribution().sample_reuse_pmf(sample.y, active)
        # The reused sample exceeds 1 by the CDF's float32 rounding (by up to 3e-4 in one
        # sample in 2e4 of a 2624-triangle field): the point fell beyond the triangle's
        # edge, where the neighbour's slopes were taken (a density off by up to 3x).
        reused = dr.minimum(reused, dr.one_minus_epsilon(mi.Float))
        b = mi.warp.square_to_uniform_triangle(mi.Point2f(sample.x, reused))
        upper = (triangle & 1) == 1
        cell = triangle >> 1
        ix, iy = unpacked_cell(cell, dr.opaque(mi.UInt32, self.mipmap.nx))
        # Lower triangle (0,0), (1,0), (1,1); upper (0,0), (1,1), (0,1) in (u, v).
        u = dr.select(upper, b.x, b.x + b.y)
        v = dr.select(upper, b.x + b.y, b.y)
        return self._position_sample(triangle, ix, iy, u, v, pmf, time, active)

    def _cell_at(self, uv):
        """The cell ``(ix, iy)``, in-cell ``(u, v)`` and triangle (as numbered by
        :meth:`_triangle_areas`) of the field's texture coordinates ``uv``."""
        mip = self.mipmap
        nx, ny = dr.opaque(mi.UInt32, mip.nx), dr.opaque(mi.UInt32, mip.ny)
        gx, gy = uv.x * mi.Float(nx), uv.y * mi.Float(ny)
        ix = dr.minimum(mi.UInt32(dr.maximum(dr.floor(gx), 0)), nx - 1)
        iy = dr.minimum(mi.UInt32(dr.maximum(dr.floor(gy), 0)), ny - 1)
        u, v = gx - mi.Float(ix), gy - mi.Float(iy)
        return 2 * (iy * nx + ix) + mi.UInt32(v > u), ix, iy, u, v

    def pdf_position(self, ps, active=True):
        """The density of :meth:`sample_position` at ``ps`` (found from ``ps.uv``)."""
        triangle, ix, iy, u, v = self._cell_at(ps.uv)
        pmf = self.position_distribution().eval_pmf_normalized(triangle, active)
        return self._position_sample(triangle, ix, iy, u, v, pmf, ps.time, active).pdf

    def position_at(self, uv, uv_pdf, time, active=True):
        """The point of the surface at texture coordinates ``uv`` (``mi.Shape``'s
        ``eval_parameterization``, as a position sample), whose ``pdf`` is the density per
        unit of world-space area of points drawn with density ``uv_pdf`` over ``uv``: how
        an area light samples its radiance texture's own distribution."""
        triangle, ix, iy, u, v = self._cell_at(uv)
        cells = dr.opaque(mi.Float, self.mipmap.nx * self.mipmap.ny)
        # _position_sample takes the probability of the triangle, of density 2 in (u, v).
        return self._position_sample(triangle, ix, iy, u, v, uv_pdf / (2 * cells), time,
                                     active)

    def sample_direction(self, it, sample, active=True):
        """A direction from ``it`` towards :meth:`sample_position`'s point, its ``pdf`` per
        unit solid angle (as ``mi.Shape.sample_direction``)."""
        return direction_towards(self.sample_position(it.time, sample, active), it)

    def pdf_direction(self, it, ds, active=True):
        """The solid-angle density of :meth:`sample_direction` for ``ds``."""
        dp = dr.abs_dot(ds.d, ds.n)
        return self.pdf_position(ds, active) * dr.select(dp != 0, ds.dist * ds.dist / dp, 0)

    def to_string(self):
        mip = self.mipmap
        return (f"HeightField[{mip.rows}x{mip.cols} samples, scale={float(self.scale[0])}, "
                f"leaf='{self.leaf}', {mip.bytes_per_sample:.2f} bytes/sample]")


def geometric_normal(dp_du, dp_dv, flip):
    """The unit geometric normal of world-space tangents ``dp_du``, ``dp_dv``, turned where
    ``flip`` (a field's ``flip_normals``, or -1 / 1 per lane). Of the unit tangents: the
    cross product of the tangents themselves under- or overflows float32 in a field scaled
    by 1e-12 or 3e9 (a zero or infinite normal)."""
    n = dr.normalize(dr.cross(dr.normalize(dp_du), dr.normalize(dp_dv)))
    if isinstance(flip, bool):
        return -n if flip else n
    return n * flip


def interaction_at(ray, pi, active, t, geometry, to_world, flip, shading_normal, shape):
    """The ``mi.SurfaceInteraction3f`` of ``ray``'s hits ``pi`` at ``t`` where ``active``,
    of object-space ``geometry`` (:func:`~mi_heightfield.surface.object_geometry`'s
    ``(p, dp_du, dp_dv, uv)``) placed by ``to_world``: the geometric normal turned by
    ``flip`` (see :func:`geometric_normal`), ``shading_normal(n)`` the shading normal for
    the geometric one, and ``shape`` the hit shape (one field's, or each lane's). The
    shading frame is the one of Mitsuba's meshes: its tangent along ``dp_du``
    (Gram-Schmidt)."""
    p, dp_du, dp_dv, uv = geometry
    si = dr.zeros(mi.SurfaceInteraction3f, dr.width(pi.t))
    si.t = dr.select(active, t, dr.inf)
    si.p = to_world @ p
    si.dp_du, si.dp_dv = to_world @ dp_du, to_world @ dp_dv
    si.n = geometric_normal(si.dp_du, si.dp_dv, flip)
    shading = shading_normal(si.n)
    tangent = dr.normalize(dr.fma(-shading, dr.dot(shading, si.dp_du), si.dp_du))
    si.sh_frame = mi.Frame3f(tangent, dr.cross(shading, tangent), shading)
    si.uv = uv
    si.wi = dr.select(active, si.to_local(-ray.d), -ray.d)
    si.shape = dr.select(active, shape, dr.zeros(mi.ShapePtr))
    si.prim_index = pi.prim_index
    si.time = ray.time
    si.wavelengths = ray.wavelengths
    return si


def lod_footprint(angle, cell_width, height_unit):
    """The level of detail's ``footprint`` (:func:`~mi_heightfield.traversal.traverse`):
    cells and raw height units per unit of ``t`` within a ray's cone of ``angle`` (times the
    direction's length), for a field of world-space ``cell_width`` and ``height_unit``."""
    return angle / cell_width, angle / height_unit


def preliminary_intersection(t, u, v, cell_x, cell_y, nx, shape):
    """The ``mi.PreliminaryIntersection3f`` of hits at ``t`` in cell ``(cell_x, cell_y)``
    of a grid ``nx`` cells wide, at ``(u, v)`` in it, on ``shape`` (the null pointer where
    nothing was hit, and ``t`` infinite): a field's primitive is its cell, row-major.
    ``valid`` marks the hits, as on Mitsuba's own shapes (``pi.is_valid()`` reads it)."""
    pi = dr.zeros(mi.PreliminaryIntersection3f, dr.width(t))
    pi.t = t
    pi.valid = dr.isfinite(t)
    pi.prim_uv = mi.Point2f(u, v)
    pi.prim_index = mi.UInt32(cell_y * nx + cell_x)
    pi.shape = shape
    return pi


def parallelogram_area(a, b):
    """The area of the parallelogram of the vectors ``a`` and ``b``: their lengths times the
    sine between them, from the cross product of the unit vectors, as
    :func:`geometric_normal` takes the normal. The squared norm of their own
    cross product leaves float32 where the area does not: it overflows beyond areas of
    1.8e19 (the tangents ``dp_du``, ``dp_dv`` span the whole field: a field scaled by
    2.5e9 had given every light sample the density 0, so that its light was found by BSDF
    samples alone) and flushes to zero below 1e-19 (the triangles of a field scaled by
    1e-12 had no area)."""
    return dr.norm(a) * dr.norm(b) * dr.norm(dr.cross(dr.normalize(a), dr.normalize(b)))


def direction_towards(ps, it):
    """The direction sample from ``it`` to the position sample ``ps``: ``ps.pdf`` (per unit
    of area) made a density per unit solid angle seen from ``it``
    (:func:`per_solid_angle`)."""
    ds = mi.DirectionSample3f(ps)
    ds.d = ds.p - it.p
    ds.dist = dr.norm(ds.d)
    ds.d /= ds.dist
    ds.pdf *= per_solid_angle(ds)
    return ds


def per_solid_angle(ds):
    """The factor from area to solid-angle density at the direction sample ``ds``: distance
    squared over the cosine at the surface (zero where that is not finite)."""
    factor = dr.square(ds.dist) / dr.abs_dot(ds.d, ds.n)
    return dr.select(dr.isfinite(factor), factor, 0)


def tensor(array):
    """A NumPy (rows, cols) array of integer or float heights as the ``mi.TensorXf`` that
    ``data`` expects (booleans, complex numbers and objects are refused, as in files)."""
    array = np.asarray(array)
    if array.dtype.kind not in 'iuf':
        raise HeightFieldError(f"tensor: heights must be integer or float numbers, got an "
                               f"array of {array.dtype}")
    with np.errstate(over='ignore'):
        heights = np.ascontiguousarray(array, dtype=np.float32)
    overflow = np.isinf(heights) & np.isfinite(array)
    if overflow.any():  # an infinite height would then be reported as a void, or filled
        raise HeightFieldError(f"tensor: {heightmap.float32_overflow(array, overflow, 'heights')}")
    return mi.TensorXf(heights)


def constructed(props):
    """The :class:`HeightField` of ``props``, as Mitsuba's loader asks for it. Its parallel
    loader builds the scene's shapes as tasks of one thread pool, and a thread that waits
    (for Dr.Jit, reading the heights) runs other tasks meanwhile: each field loaded so nests
    in the one before on the same thread, and about 150 of them exceed Python's recursion
    limit. That is refused with the fix (the package's loaders load such scenes one shape
    after the other: :data:`mi_heightfield.loading.MOST_FIELDS_IN_PARALLEL`)."""
    try:
        return HeightField(props)
    except RecursionError:
        raise HeightFieldError(
            "heightfield: Mitsuba's parallel loader nested the loading of this scene's many "
            "height fields beyond Python's recursion limit; load the scene with "
            "mi_heightfield.load_dict or load_file (which load it one shape after the "
            "other), or with mi.load_dict(..., parallel=False)") from None


def register():
    mi.register_shape(PLUGIN_NAME, constructed)
