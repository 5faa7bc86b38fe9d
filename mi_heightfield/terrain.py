"""Synthetic and sample terrain: fBm noise and the DEM that ships with matplotlib.

Used by the tests, benchmarks and example scenes, so every one of them sees the same
fields for the same arguments.
"""

import numpy as np


def fbm(rows, cols=None, amplitude=0.3, roughness=1.8, seed=0):
    """Fractional Brownian motion heights in ``[0, amplitude]``, shape ``(rows, cols)``.

    Spectral synthesis: white Gaussian noise shaped by a ``1 / f^roughness`` amplitude
    spectrum and transformed back with a real FFT. ``roughness`` 1.8 gives natural-looking
    relief; lower is rougher. Deterministic for a given ``seed``.
    """
    cols = rows if cols is None else cols
    rng = np.random.default_rng(seed)
    fy, fx = np.fft.fftfreq(rows)[:, None], np.fft.rfftfreq(cols)[None, :]
    frequency = np.hypot(fx, fy)
    frequency[0, 0] = 1
    spectrum = (rng.standard_normal(frequency.shape) + 1j * rng.standard_normal(frequency.shape))
    spectrum /= frequency ** roughness
    spectrum[0, 0] = 0
    h = np.fft.irfft2(spectrum, s=(rows, cols))
    h -= h.min()
    return (h * (amplitude / h.max())).astype(np.float32)


def _jacksboro():
    from matplotlib import cbook
    return cbook.get_sample_data('jacksboro_fault_dem.npz')


def jacksboro_dem():
    """matplotlib's sample DEM: int16 elevations in metres, shape (344, 403), 236..1076.

    3 arc-seconds per pixel in both directions, which is about 92 m north-south but
    74 m east-west: its pixels are not square, see :func:`jacksboro_extent`.
    """
    return np.asarray(_jacksboro()['elevation'])


def jacksboro_extent():
    """Ground size ``(east_west, north_south)`` in metres of :func:`jacksboro_dem`.

    From the file's own spacing (``dx``, ``dy`` in degrees) and latitude, with the
    spherical-Earth lengths of a degree (111.32 km of longitude at the equator, scaled
    by the cosine of the latitude; 110.57 km of latitude).
    """
    data = _jacksboro()
    rows, cols = data['elevation'].shape
    latitude = np.radians(0.5 * (float(data['ymin']) + float(data['ymax'])))
    return (cols * float(data['dx']) * 111320.0 * np.cos(latitude),
            rows * float(data['dy']) * 110574.0)
