"""A quick look at a height field: primary rays from a camera, shaded by the normal.

No path tracing: each pixel is traced once through its centre and shaded with a
Lambertian sun plus a constant sky term, which is enough to judge the geometry and to
time the traversal. Used by ``mi-heightfield trace``.
"""

import time
from dataclasses import dataclass

import numpy as np
import drjit as dr
import mitsuba as mi


@dataclass
class Preview:
    image: np.ndarray      # (height, width, 3) linear RGB in [0, 1]
    depth: np.ndarray      # (height, width) hit distance, inf where the ray missed
    trace_seconds: float   # traversal only, warm kernel
    iterations: np.ndarray  # (height, width) traversal iterations per ray


def perspective_sensor(origin, target, width, height=None, fov=45.0):
    """A pinhole camera at ``origin`` looking at ``target`` with +z up, its clip planes at
    1e-4 and 1e3 times the distance between them: Mitsuba's defaults (0.01 and 10^4 units)
    had cut every ray short of a georeferenced DEM 100 km wide, 150 km away."""
    distance = float(np.linalg.norm(np.subtract(target, origin)))
    return mi.load_dict({
        'type': 'perspective', 'fov': fov,
        'near_clip': 1e-4 * distance, 'far_clip': 1e3 * distance,
        'to_world': mi.ScalarTransform4f().look_at(origin=origin, target=target, up=[0, 0, 1]),
        'film': {'type': 'hdrfilm', 'width': width,
                 'height': width if height is None else height}})


def camera_rays(sensor, offset=(0.5, 0.5)):
    """One ray through every pixel of ``sensor``'s film (row-major), at ``offset`` within
    the pixel (its centre by default)."""
    width, height = sensor.film().size()
    index = dr.arange(mi.UInt32, width * height)
    row = index // width
    pixel = mi.Point2f(mi.Float(index - row * width) + offset[0], mi.Float(row) + offset[1])
    ray, _ = sensor.sample_ray(0, 0.5, pixel / mi.ScalarVector2f(width, height), mi.Point2f(0.5))
    dr.make_opaque(ray)
    return ray


SUN = (0.4, -0.5, 0.75)
ALBEDO = (0.62, 0.58, 0.5)
SKY = (0.55, 0.7, 0.9)


def shade(ray, si, hit, sun=SUN, albedo=ALBEDO):
    """Flat-shaded linear RGB per ray (``(rays, 3)`` NumPy): Lambertian sun on the geometric
    normal ``si.n`` plus a constant ambient term where ``hit``, the sky colour elsewhere."""
    light = dr.normalize(mi.Vector3f(sun))
    facing = dr.select(dr.dot(si.n, ray.d) < 0, si.n, -si.n)
    brightness = (0.2 + 0.8 * dr.maximum(dr.dot(facing, light), 0)).numpy()[:, None]
    return np.where(hit.numpy()[:, None], brightness * np.array(albedo),
                    np.array(SKY)).astype(np.float32)


def render_preview(shape, sensor, sun=SUN, albedo=ALBEDO):
    """Trace ``shape`` from ``sensor`` and shade it (see the module docstring)."""
    ray = camera_rays(sensor)
    warm_up = shape.trace(ray)  # compiles the kernel, warms the caches, counts iterations
    dr.eval(warm_up.t, warm_up.iterations)
    start = time.perf_counter()
    pi = shape.ray_intersect_preliminary(ray)
    dr.eval(pi.t)
    dr.sync_thread()
    seconds = time.perf_counter() - start
    si = shape.compute_surface_interaction(ray, pi)
    width, height = sensor.film().size()
    image = shade(ray, si, dr.isfinite(pi.t), sun, albedo).reshape(height, width, 3)
    iterations = warm_up.iterations.numpy().reshape(height, width)
    return Preview(image=image, depth=pi.t.numpy().reshape(height, width),
                   trace_seconds=seconds, iterations=iterations)


def write_png(path, image, metadata=None):
    """Write linear RGB ``image`` as an sRGB 8-bit PNG, with the text ``metadata``
    (``{name: str}``) in its text chunks."""
    bitmap = mi.Bitmap(np.ascontiguousarray(image, dtype=np.float32), mi.Bitmap.PixelFormat.RGB)
    srgb = bitmap.convert(mi.Bitmap.PixelFormat.RGB, mi.Struct.Type.UInt8, srgb_gamma=True)
    with_metadata(srgb, metadata).write(str(path))


def with_metadata(bitmap, metadata):
    """``bitmap`` given the text ``metadata`` (``{name: str}``, or None), which its writer
    stores in the file."""
    for name, text in (metadata or {}).items():
        bitmap.metadata()[name] = text
    return bitmap
