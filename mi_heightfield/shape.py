"""The ``heightfield`` shape plugin.

.. list-table::
   :header-rows: 1

   * - Parameter
     - Type
     - Description
   * - ``filename``
     - string
     - Height map file: float EXR, 8/16-bit PNG (raw integer codes), PFM or ``.npy``.
       Exactly one of ``filename`` and ``data``.
   * - ``data``
     - tensor
     - Heights as a 2-D ``mi.TensorXf`` (rows, cols); see :func:`mi_heightfield.tensor`.
   * - ``channel``
     - string
     - Channel to read from a multi-channel file (e.g. ``'R'``, ``'Y'``). Default: none.
   * - ``nodata``, ``nodata_fill``
     - float, string
     - Sample value that marks missing data, and what to do with missing samples:
       ``'error'`` (default), ``'min'`` or ``'nearest'``.
   * - ``scale``
     - float
     - Height multiplier: object-space ``z = scale * height``. Default: 1. Not zero.
   * - ``to_world``
     - transform
     - Object-to-world transform. Default: identity.
   * - ``leaf``
     - string
     - Level-0 intersector: ``'bilinear'`` (exact bilinear patches, default),
       ``'triangles'`` (two triangles per cell, as the tessellated mesh) or ``'search'``
       (linear + binary search, approximate).
   * - ``search_linear_steps``, ``search_binary_steps``
     - integer
     - Steps of the ``search`` leaf (default 8 and 4).
   * - (nested) ``bsdf``
     - BSDF
     - The surface's BSDF. Default: diffuse.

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
"""

import numpy as np
import drjit as dr
import mitsuba as mi

from . import heightmap, leaf as leaves
from .mipmap import MaxMipmap
from .surface import object_geometry
from .traversal import traverse

PLUGIN_NAME = 'heightfield'
PARAMETERS = ('filename', 'data', 'channel', 'nodata', 'nodata_fill', 'scale', 'to_world',
              'leaf', 'search_linear_steps', 'search_binary_steps')


class HeightFieldError(ValueError):
    """A ``heightfield`` parameter is missing, unknown or invalid."""


def _read_heights(props):
    """The validated (rows, cols) float32 height grid named by ``filename`` or ``data``."""
    has_file, has_data = 'filename' in props, 'data' in props
    if has_file == has_data:
        raise HeightFieldError("heightfield: give exactly one of 'filename' (a height map file) "
                               "and 'data' (a 2-D mi.TensorXf of heights)")
    options = dict(nodata=props.get('nodata', None),
                   nodata_fill=props.get('nodata_fill', 'error'))
    if has_file:
        resolved = mi.file_resolver().resolve(props['filename'])
        return heightmap.load_height_file(str(resolved), channel=props.get('channel', None),
                                          **options)
    return heightmap.as_height_grid(props['data'], source="heightfield 'data'", **options)


def _check_parameters(props):
    for key in props.keys():
        if key not in PARAMETERS and not isinstance(props[key], mi.BSDF):
            raise HeightFieldError(
                f"heightfield: unknown parameter '{key}'; the parameters are "
                f"{', '.join(PARAMETERS)} and a nested bsdf")


def leaf_intersector(name, linear_steps=8, binary_steps=4):
    """The leaf function called ``name`` (see :mod:`mi_heightfield.leaf`)."""
    if name == 'bilinear':
        return leaves.intersect_bilinear
    if name == 'triangles':
        return leaves.intersect_triangles
    if name == 'search':
        return leaves.search_intersector(linear_steps, binary_steps)
    raise HeightFieldError(f"heightfield: unknown leaf '{name}'; use one of "
                           f"{', '.join(leaves.LEAVES)}")


def _transform64(transform):
    """Any Mitsuba scalar transform (or 4x4 matrix) as a double-precision transform."""
    matrix = getattr(transform, 'matrix', transform)
    return mi.ScalarTransform4d(np.array(matrix, dtype=np.float64))


class HeightField(mi.Mesh):
    """A height field traced with a maximum mipmap (see the module docstring)."""

    def __init__(self, props):
        _check_parameters(props)
        heights = _read_heights(props)
        self.scale = float(props.get('scale', 1.0))
        if not np.isfinite(self.scale) or self.scale == 0:
            raise HeightFieldError(f"heightfield: 'scale' must be finite and non-zero, got "
                                   f"{self.scale} (a zero scale would flatten the field; use a "
                                   f"tiny value such as 1e-6 for an almost flat one)")
        self.leaf = props.get('leaf', 'bilinear')
        steps = (int(props.get('search_linear_steps', 8)), int(props.get('search_binary_steps', 4)))
        try:
            self._intersect_leaf = leaf_intersector(self.leaf, *steps)
        except ValueError as error:
            raise HeightFieldError(f"heightfield: 'search_linear_steps' must be >= 1 and "
                                   f"'search_binary_steps' >= 0 ({error})") from None
        self.to_world = _transform64(props.get('to_world', mi.ScalarTransform4f()))
        super().__init__(props.id() or PLUGIN_NAME, 3, 1, props)
        self.mipmap = MaxMipmap(mi.Float(heights.ravel()), *heights.shape)
        self._update_geometry()

    # -- geometry ---------------------------------------------------------------------

    def _update_geometry(self):
        """Recompute the grid transform and the degenerate triangle spanning the bbox."""
        mip = self.mipmap
        to_world = np.array(self.to_world.matrix)
        grid_from_object = np.diag([mip.nx / 2, mip.ny / 2, 1 / self.scale, 1.0])
        grid_from_object[:2, 3] = [mip.nx / 2, mip.ny / 2]
        self._grid_from_world = dr.opaque(
            mi.Transform4f(grid_from_object @ np.linalg.inv(to_world)))
        self._to_world = dr.opaque(mi.Transform4f(to_world))
        box = self.bbox()
        params = mi.traverse(self)
        params['vertex_positions'] = mi.Float(np.array([box.min, box.max, box.max]).ravel())
        params['faces'] = mi.UInt32([0, 1, 2])
        params.update()

    def object_bbox(self):
        """Object-space bounds: ``[-1, 1]^2`` by the scaled height range."""
        lo, hi = sorted(self.scale * h for h in self.mipmap.height_range)
        return mi.ScalarBoundingBox3f([-1, -1, lo], [1, 1, hi])

    def bbox(self):
        box, local = mi.ScalarBoundingBox3f(), self.object_bbox()
        for corner in range(8):
            box.expand(mi.ScalarPoint3f(self.to_world @ mi.ScalarPoint3d(local.corner(corner))))
        return box

    # -- ray queries (signatures of mi.Shape) -------------------------------------------

    def trace(self, ray, active=True):
        """Traverse the field with world-space ``ray``: a :class:`TraversalResult`."""
        o = self._grid_from_world @ mi.Point3f(ray.o)
        d = self._grid_from_world @ mi.Vector3f(ray.d)
        return traverse(self.mipmap, self._intersect_leaf, o, d, 0.0, ray.maxt, active)

    def ray_intersect_preliminary(self, ray, coherent=False, active=True):
        result = self.trace(ray, active)
        pi = dr.zeros(mi.PreliminaryIntersection3f, dr.width(result.t))
        pi.t = result.t
        pi.prim_uv = mi.Point2f(result.u, result.v)
        pi.prim_index = mi.UInt32(result.cell_y * self.mipmap.nx + result.cell_x)
        pi.shape = dr.select(result.hit, mi.ShapePtr(self), dr.zeros(mi.ShapePtr))
        return pi

    def ray_test(self, ray, coherent=False, active=True):
        return self.trace(ray, active).hit

    def compute_surface_interaction(self, ray, pi, ray_flags=mi.RayFlags.All,
                                    recursion_depth=0, active=True):
        """World-space surface interaction of a hit found by :meth:`ray_intersect_preliminary`.

        ``p`` lies on the leaf's surface (evaluated from the cell and ``(u, v)``, more
        accurate than ``ray(t)``), ``n`` is the geometric normal (``+z`` in object
        space), ``uv`` covers the field in ``[0, 1]^2`` and ``dp_du``, ``dp_dv`` are the
        world-space derivatives along it; the shading frame is ``n`` with its tangent
        along ``dp_du``, as on Mitsuba's meshes.
        """
        active = mi.Bool(active) & dr.isfinite(pi.t)
        nx = self.mipmap.nx
        iy = pi.prim_index // nx
        ix = pi.prim_index - iy * nx
        p, dp_du, dp_dv, uv = object_geometry(self.mipmap, self.leaf, self.scale, ix, iy,
                                              pi.prim_uv.x, pi.prim_uv.y, active)
        si = dr.zeros(mi.SurfaceInteraction3f, dr.width(pi.t))
        si.t = dr.select(active, pi.t, dr.inf)
        si.p = self._to_world @ p
        si.dp_du, si.dp_dv = self._to_world @ dp_du, self._to_world @ dp_dv
        si.n = dr.normalize(dr.cross(si.dp_du, si.dp_dv))
        # Shading frame as on Mitsuba's meshes: tangent s along dp_du (Gram-Schmidt).
        tangent = dr.normalize(dr.fma(-si.n, dr.dot(si.n, si.dp_du), si.dp_du))
        si.sh_frame = mi.Frame3f(tangent, dr.cross(si.n, tangent), si.n)
        si.uv = uv
        si.wi = dr.select(active, si.to_local(-ray.d), -ray.d)
        si.shape = dr.select(active, mi.ShapePtr(self), dr.zeros(mi.ShapePtr))
        si.prim_index = pi.prim_index
        si.time = ray.time
        si.wavelengths = ray.wavelengths
        return si

    def to_string(self):
        mip = self.mipmap
        return (f"HeightField[{mip.rows}x{mip.cols} samples, scale={self.scale}, "
                f"leaf='{self.leaf}', {mip.bytes_per_sample:.2f} bytes/sample]")


def tensor(array):
    """A NumPy (rows, cols) array as the ``mi.TensorXf`` that ``data`` expects."""
    return mi.TensorXf(np.ascontiguousarray(array, dtype=np.float32))


def register():
    mi.register_shape(PLUGIN_NAME, lambda props: HeightField(props))
