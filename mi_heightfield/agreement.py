"""How closely two renders of the same scene agree: per-pixel surfaces and Monte Carlo noise.

Two kinds of comparison, both on NumPy images of shape (height, width, ...):

* :func:`surface_agreement` compares what camera rays hit (one ray per pixel): which
  pixels see the surface under test, the depth there (relative difference) and the angle
  between normals, over the pixels where both renders see it.
* :func:`noise_agreement` compares two path-traced estimates of the same image, each given
  as independent passes (different seeds): per tile of pixels, the difference of the two
  means in units of its standard error estimated from the passes' spread (Student's t,
  reported as the normal z of the same probability). Two unbiased renders of the same
  scene give z-scores of a standard normal variable (mean |z| about 0.8) however few
  their passes; a real difference makes them grow with the number of samples.
"""

import math
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np

#: Limits of :meth:`NoiseAgreement.within_noise`: the largest tile |z|, the mean tile |z|,
#: and |z| of the difference of the two images' overall means.
MAX_Z, MEAN_Z, OVERALL_Z = 5.0, 1.0, 4.0
#: Angle (radians) under which two normals count as the same.
NORMAL_TOLERANCE = 1e-3
#: Neighbouring depths that differ by more than this ratio mark an occlusion edge.
EDGE_DEPTH_RATIO = 1.1
#: Relative depth difference from which two renders' rays meet different points.
SAME_POINT_DEPTH = 1e-3

# Added to variances, so identical noiseless images (zero spread) give z = 0, not NaN.
_VARIANCE_FLOOR = 1e-12


@dataclass(frozen=True)
class NoiseAgreement:
    """z-scores of two path-traced images (see the module docstring)."""
    tiles: int          # tile-channel pairs compared
    max_z: float        # largest |z| over tiles and channels
    mean_z: float       # mean |z| over tiles and channels
    overall_z: float    # z of the difference of the two images' means over all pixels

    def failures(self):
        """What exceeds the limits (``MAX_Z``, ``MEAN_Z``, ``OVERALL_Z``), as phrases (of
        absolute values, written without bars so that they fit in Markdown tables)."""
        checks = [('max tile z', self.max_z, MAX_Z), ('mean tile z', self.mean_z, MEAN_Z),
                  ('overall z', abs(self.overall_z), OVERALL_Z)]
        return [f"{name} {value:.2f} >= {limit:g}" for name, value, limit in checks
                if not value < limit]

    def within_noise(self):
        return not self.failures()


def _tile_means(passes, tile):
    """Per pass, the mean of every ``tile x tile`` block (incomplete blocks dropped)."""
    p, h, w, c = passes.shape
    blocks = passes[:, :h - h % tile, :w - w % tile].reshape(p, h // tile, tile, w // tile,
                                                             tile, c)
    return blocks.mean(axis=(2, 4))


def _z(means_a, means_b):
    """z-score of the difference of the means over axis 0 (the passes) of two samples.

    The difference over its standard error estimated from the passes is Student's t
    (Welch's, with the Welch-Satterthwaite degrees of freedom), not normal: with 4 passes
    a side, a correct render exceeded |t| = 5 in some tile of every other validation. It
    is returned as the normal z that is as unlikely (:func:`normal_equivalent`), so that the
    limits mean the same whatever the number of passes."""
    def mean_and_variance(means):
        return means.mean(axis=0), means.var(axis=0, ddof=1) / len(means)
    (mean_a, var_a), (mean_b, var_b) = mean_and_variance(means_a), mean_and_variance(means_b)
    t = (mean_a - mean_b) / np.sqrt(var_a + var_b + _VARIANCE_FLOOR)
    spread = (var_a + var_b) ** 2
    shares = var_a ** 2 / (len(means_a) - 1) + var_b ** 2 / (len(means_b) - 1)
    with np.errstate(invalid='ignore', divide='ignore'):
        dof = np.where(shares > 0, spread / shares, len(means_a) + len(means_b) - 2)
    return np.sign(t) * normal_equivalent(np.abs(t), dof)


def normal_equivalent(t, dof):
    """The |z| of a standard normal variable whose two-sided tail probability is that of
    |t| for Student's t with ``dof`` degrees of freedom (arrays, broadcast together)."""
    t, dof = np.broadcast_arrays(np.asarray(t, np.float64), np.asarray(dof, np.float64))
    tail = _regularized_beta(dof / (dof + t * t), dof / 2, 0.5)  # P(|T| > t)
    normal = NormalDist()
    z = [-normal.inv_cdf(p / 2) if p > 0 else np.inf for p in np.clip(tail, 0, 1).ravel()]
    return np.array(z).reshape(t.shape)


def _regularized_beta(x, a, b):
    """The regularized incomplete beta function I_x(a, b), elementwise, by its continued
    fraction (modified Lentz), on the side of its symmetry where that converges fast."""
    x, a, b = np.broadcast_arrays(*(np.asarray(v, np.float64) for v in (x, a, b)))
    flip = x > (a + 1) / (a + b + 2)
    x, a, b = np.where(flip, 1 - x, x), np.where(flip, b, a), np.where(flip, a, b)
    with np.errstate(divide='ignore'):
        log_front = (_log_gamma(a + b) - _log_gamma(a) - _log_gamma(b)
                     + a * np.log(x) + b * np.log1p(-x))
    tiny = 1e-300
    c, d = np.ones_like(x), 1 - (a + b) * x / (a + 1)
    d = 1 / np.where(np.abs(d) < tiny, tiny, d)
    fraction = d.copy()
    for m in range(1, 301):
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1 + numerator * d
            d = 1 / np.where(np.abs(d) < tiny, tiny, d)
            c = 1 + numerator / c
            c = np.where(np.abs(c) < tiny, tiny, c)
            fraction *= c * d
    value = np.exp(log_front) * fraction / a
    return np.where(flip, 1 - value, value)


_log_gamma = np.vectorize(math.lgamma, otypes=[np.float64])


def noise_agreement(ours, theirs, tile=8):
    """Compare two sets of independent passes, each (passes, height, width, channels)."""
    ours, theirs = np.asarray(ours, np.float64), np.asarray(theirs, np.float64)
    if min(len(ours), len(theirs)) < 2:
        raise ValueError("noise_agreement needs at least 2 passes of each image")
    z = np.abs(_z(_tile_means(ours, tile), _tile_means(theirs, tile)))
    overall = _z(ours.mean(axis=(1, 2, 3)), theirs.mean(axis=(1, 2, 3)))
    return NoiseAgreement(tiles=z.size, max_z=float(z.max()), mean_z=float(z.mean()),
                          overall_z=float(overall))


def normal_angles(a, b):
    """Angles (radians, float64) between the normals of images ``a`` and ``b`` (..., 3).

    ``atan2(|a x b|, a . b)`` keeps its precision at small angles, where ``arccos`` of a
    float32 dot product cannot resolve less than about 3e-4 rad.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, axis=-1))


def interior_pixels(labels, depth):
    """Pixels away from edges: the 3 x 3 block around them (inside the image) holds one
    label and no depth ratio above ``EDGE_DEPTH_RATIO`` (no silhouette, occlusion edge or
    change of surface), so a slightly different ray there still meets the same smooth
    surface."""
    h, w = labels.shape
    inner = np.zeros((h, w), bool)
    inner[1:-1, 1:-1] = True
    centre_labels, centre_depth = labels[1:-1, 1:-1], depth[1:-1, 1:-1]
    for dy in range(3):
        for dx in range(3):
            near_labels = labels[dy:h - 2 + dy, dx:w - 2 + dx]
            near_depth = depth[dy:h - 2 + dy, dx:w - 2 + dx]
            # A near-zero depth beside a far one overflows to inf: an edge, as intended.
            with np.errstate(over='ignore'):
                ratio = np.maximum(near_depth, centre_depth) / np.maximum(
                    np.minimum(near_depth, centre_depth), np.finfo(np.float32).tiny)
            inner[1:-1, 1:-1] &= (near_labels == centre_labels) & (ratio <= EDGE_DEPTH_RATIO)
    return inner


@dataclass(frozen=True)
class NormalAgreement:
    """Angles between two normal images over the pixels where both see the same surface,
    off its creases (see :func:`surface_agreement`)."""
    within_tolerance: float  # fraction of those pixels under NORMAL_TOLERANCE
    median: float            # median angle (radians)
    max_interior: float      # largest angle (radians) over those away from edges

    @staticmethod
    def of(normals_a, normals_b, compared, interior):
        angles = normal_angles(normals_a[compared], normals_b[compared])
        if not angles.size:
            return NormalAgreement(0.0, np.inf, np.inf)
        inner = angles[interior[compared]]
        return NormalAgreement(within_tolerance=float((angles < NORMAL_TOLERANCE).mean()),
                               median=float(np.median(angles)),
                               max_interior=float(inner.max()) if inner.size else 0.0)


@dataclass(frozen=True)
class SurfaceAgreement:
    """Per-pixel agreement of two renders of a surface (see :func:`surface_agreement`)."""
    pixels: int              # pixels where either render sees the surface
    hit_agreement: float     # fraction of those where both see it (the same part of it)
    depth_median: float      # relative depth difference over pixels where both see it
    depth_p99: float
    depth_max: float
    geometric_normal: NormalAgreement
    shading_normal: NormalAgreement


def surface_agreement(a, b, creases=None):
    """Compare two renders ``a`` and ``b``, each a dict of per-pixel images: ``labels``
    (integer: which of the surfaces under test the pixel's ray hit first, numbered alike
    in both renders, -1 for anything else or nothing), ``depth`` (distance along the
    ray), ``geo_normal`` and ``sh_normal`` (..., 3, world space).

    ``creases`` (boolean image) marks the pixels whose ray meets a crease between two
    faces, which either render may assign to either face: they are left out of the normals'
    statistics. Their largest angle also leaves out silhouettes and occlusion edges
    (:func:`interior_pixels`) and rays that meet different points on the two sides (depths
    differing by ``SAME_POINT_DEPTH`` or more: a ridge one side grazes and the other
    misses)."""
    seen = (a['labels'] >= 0) | (b['labels'] >= 0)
    if not seen.any():
        raise ValueError("neither render sees the surface under test")
    common = seen & (a['labels'] == b['labels'])
    off_creases = common if creases is None else common & ~creases
    depth_a, depth_b = (np.asarray(r['depth'], np.float64) for r in (a, b))
    relative = np.full(depth_a.shape, np.inf)
    relative[common] = np.abs(depth_a - depth_b)[common] / depth_b[common]
    interior = (interior_pixels(a['labels'], a['depth']) &
                interior_pixels(b['labels'], b['depth']) & (relative < SAME_POINT_DEPTH))
    depths = relative[common] if common.any() else np.array([np.inf])
    return SurfaceAgreement(
        pixels=int(seen.sum()), hit_agreement=float(common.sum() / seen.sum()),
        depth_median=float(np.median(depths)), depth_p99=float(np.percentile(depths, 99)),
        depth_max=float(depths.max()),
        geometric_normal=NormalAgreement.of(a['geo_normal'], b['geo_normal'], off_creases,
                                            interior),
        shading_normal=NormalAgreement.of(a['sh_normal'], b['sh_normal'], off_creases,
                                          interior))
