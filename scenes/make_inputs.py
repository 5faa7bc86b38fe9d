"""Write the input files of the example scenes (height maps and a colour map).

Run ``python3 scenes/make_inputs.py [OUTPUT_DIR]`` (default: the folder of this script) or
import it and call :func:`make_all`. Every random choice has a fixed seed, so the files are
regenerated exactly; ``tests/test_scenes.py`` checks that they match the committed ones.

Files (all float32 single-channel EXRs unless said otherwise):

``jacksboro.exr``
    matplotlib's sample DEM of the Jacksboro fault, 344 x 403 samples, elevations in metres
    exactly as shipped (int16 236..1076 converted to float32). Row 0 is the northern edge,
    column 0 the western edge (3 arc-seconds per sample, see
    :func:`mi_heightfield.terrain.jacksboro_extent`).
``jacksboro_color.png``
    8-bit sRGB RGB colour map of the same DEM, 344 x 403 pixels, pixel ``(r, c)`` = sample
    ``(r, c)`` (Mitsuba's ``bitmap`` texture puts image row 0 at ``v = 0``, which is where
    the height field puts sample row 0, so no flip is needed): matplotlib's ``terrain``
    colormap over the height range, softly hill-shaded from the north-west.
``waves.exr``
    Ocean waves: 257 x 257 heights in metres (about mean sea level 0) over a 64 m x 64 m
    patch (0.25 m between samples), from a Phillips directional spectrum for a 4 m/s wind
    along +x, random Gaussian amplitudes and an inverse FFT on a 256 x 256 periodic grid;
    the last row and column repeat the first, so the patch tiles seamlessly. Scaled so
    that the significant wave height (4 x standard deviation) is the fully developed
    sea's ``0.21 U^2 / g`` (about 0.34 m).
``seafloor.exr``
    Sandy sea floor under the same 64 m x 64 m patch: 257 x 257 heights in metres below
    mean sea level (negative), sloping from about -1.5 m at row 0 (y = -32 m) to about
    -6 m at the last row, with wave-driven sand ripples (1.6 m apart) and fBm dunes.
``seafloor_color.png``
    8-bit sRGB colours of the sea floor, 257 x 257 (pixel ``(r, c)`` = sample ``(r, c)``):
    sand, lighter on the ripple crests, with dark patches of sea grass.
``jacksboro_glow.exr``
    Radiance of ``lava.xml``'s glowing valleys, RGB float32, one pixel per DEM sample (as
    ``jacksboro_color.png``): molten rock in the lowest 12% of the DEM's height range (9%
    of the samples), its glow falling off with height above the valley floor and broken by
    a dark crust (fBm), the colour of lava at about 1100 K; zero elsewhere.
``room_floor.exr``
    Floor relief of ``room.xml``: 129 x 129 fBm heights in metres, 0..0.15, over the
    room's 4 m x 4 m floor.
``jacksboro_tile_{row}_{col}.tif``
    The same DEM as 2 x 2 GeoTIFF tiles of ``dem_tiles.xml``, as a survey ships them: int16
    metres as in matplotlib's file, 172 x 201 or 202 pixels each, WGS 84 longitudes and
    latitudes (EPSG:4326, pixels standing for their areas, 3 arc-seconds), each tile
    starting one pixel after its neighbour (no shared border samples). Written with
    tifffile (the ``geotiff`` extra).
"""

import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent

WAVE_PATCH = 64.0        # metres, side of the wave and sea-floor patch
WAVE_GRID = 256          # FFT size; the files have one more sample (periodic repeat)
WIND_SPEED = 4.0         # m/s, along +x
GRAVITY = 9.81


def _write_exr(path, heights):
    import mi_heightfield  # noqa: F401  (selects a variant for mi.Bitmap)
    import mitsuba as mi
    heights = np.ascontiguousarray(heights, dtype=np.float32)
    assert heights.ndim == 2
    mi.Bitmap(heights).write(str(path))


def jacksboro_heights():
    """The DEM as float32 metres, unchanged (row 0 = north)."""
    from mi_heightfield import terrain
    return terrain.jacksboro_dem().astype(np.float32)


def jacksboro_colors(heights=None):
    """(rows, cols, 3) uint8 sRGB colours of the DEM: ``terrain`` colormap, hill-shaded."""
    try:
        from matplotlib import colormaps, colors
    except ImportError:
        raise SystemExit("make_inputs.py colours the DEM with matplotlib's 'terrain' colormap: "
                         "pip install matplotlib") from None
    from mi_heightfield import terrain
    heights = jacksboro_heights() if heights is None else heights
    lo, hi = float(heights.min()), float(heights.max())
    # The lowest quarter of 'terrain' is sea blue: start at its lowland green instead.
    cmap = colors.ListedColormap(colormaps['terrain'](np.linspace(0.25, 1.0, 256)))
    east_west, north_south = terrain.jacksboro_extent()
    rows, cols = heights.shape
    light = colors.LightSource(azdeg=315, altdeg=45)
    rgb = light.shade(heights.astype(np.float64), cmap=cmap, norm=colors.Normalize(lo, hi),
                      blend_mode='soft', vert_exag=3, dx=east_west / cols,
                      dy=north_south / rows, fraction=0.6)[..., :3]
    return np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)


#: The glow's colour (linear RGB of rock at about 1100 K, normalised) and peak radiance.
LAVA_COLOR = np.array([1.0, 0.30, 0.04])
LAVA_RADIANCE = 12.0


def jacksboro_glow(heights=None, seed=17):
    """(rows, cols, 3) float32 radiance of the DEM's valleys (see the module doc)."""
    from mi_heightfield import terrain
    heights = jacksboro_heights() if heights is None else heights
    lo, hi = float(heights.min()), float(heights.max())
    depth = 1.0 - (heights - lo) / (0.12 * (hi - lo))   # 1 on the valley floor, 0 above
    crust = terrain.fbm(*heights.shape, amplitude=1.0, roughness=1.4, seed=seed)
    molten = np.clip(depth, 0, 1) ** 1.5 * np.clip((crust - 0.45) / 0.2, 0, 1)
    return (LAVA_RADIANCE * molten[..., None] * LAVA_COLOR).astype(np.float32)


def _periodic(grid):
    """Append the first row and column: an N x N periodic grid -> (N+1) x (N+1) samples."""
    return np.concatenate([np.concatenate([grid, grid[:1]], 0),
                           np.concatenate([grid, grid[:1]], 0)[:, :1]], 1)


def wave_heights(n=WAVE_GRID, patch=WAVE_PATCH, wind_speed=WIND_SPEED, seed=7):
    """(n+1, n+1) float32 ocean heights in metres from a Phillips spectrum (see module doc).

    ``P(k) = exp(-1 / (k L)^2) / k^4 * (k_hat . w_hat)^2 * exp(-(k l)^2)`` with
    ``L = U^2 / g`` (the largest waves the wind raises) and ``l = L / 1000`` (damping of
    capillary waves); waves against the wind are halved.
    """
    rng = np.random.default_rng(seed)
    k = 2 * np.pi * np.fft.fftfreq(n, d=patch / n)          # rad/m
    ky, kx = np.meshgrid(k, k, indexing='ij')
    k_len = np.hypot(kx, ky)
    k_len[0, 0] = 1.0
    big = wind_speed ** 2 / GRAVITY
    small = big / 1000.0
    cos_wind = kx / k_len
    spectrum = (np.exp(-1.0 / (k_len * big) ** 2) / k_len ** 4 * cos_wind ** 2
                * np.exp(-(k_len * small) ** 2))
    spectrum[cos_wind < 0] *= 0.25        # amplitude halved against the wind
    spectrum[0, 0] = 0.0
    amplitude = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))) / np.sqrt(2)
    h = np.fft.ifft2(amplitude * np.sqrt(spectrum)).real
    h -= h.mean()
    significant = 0.21 * wind_speed ** 2 / GRAVITY
    h *= significant / (4 * h.std())
    return _periodic(h).astype(np.float32)


def seafloor_heights(n=WAVE_GRID + 1, patch=WAVE_PATCH, seed=11):
    """(n, n) float32 sea-floor heights in metres (negative, see module doc)."""
    from mi_heightfield import terrain
    y, x = np.meshgrid(np.linspace(-patch / 2, patch / 2, n),
                       np.linspace(-patch / 2, patch / 2, n), indexing='ij')
    slope = -1.5 - 4.5 * (y + patch / 2) / patch                  # -1.5 m .. -6 m
    dunes = terrain.fbm(n, n, amplitude=1.2, roughness=2.2, seed=seed) - 0.6
    warp = terrain.fbm(n, n, amplitude=6.0, roughness=2.4, seed=seed + 1)
    ripples = 0.06 * np.sin(2 * np.pi * (x + 0.4 * y + warp) / 1.6)   # ~1.6 m sand ripples
    return (slope + dunes + ripples).astype(np.float32)


def seafloor_colors(n=WAVE_GRID + 1, patch=WAVE_PATCH, seed=11):
    """(n, n, 3) uint8 sRGB sand colours of :func:`seafloor_heights`: lighter ripple crests,
    darker troughs, and dark patches of sea grass."""
    from mi_heightfield import terrain
    y, x = np.meshgrid(np.linspace(-patch / 2, patch / 2, n),
                       np.linspace(-patch / 2, patch / 2, n), indexing='ij')
    warp = terrain.fbm(n, n, amplitude=6.0, roughness=2.4, seed=seed + 1)
    crest = 0.5 + 0.5 * np.sin(2 * np.pi * (x + 0.4 * y + warp) / 1.6)
    grain = terrain.fbm(n, n, amplitude=1.0, roughness=0.8, seed=seed + 2)
    grass = np.clip((terrain.fbm(n, n, amplitude=1.0, roughness=1.6, seed=seed + 3) - 0.64)
                    / 0.08, 0, 1)[..., None]
    sand = np.array([0.88, 0.72, 0.46]) * (0.78 + 0.16 * crest + 0.12 * (grain - 0.5))[..., None]
    weed = np.array([0.22, 0.30, 0.16]) * (0.8 + 0.4 * grain)[..., None]
    rgb = (1 - grass) * sand + grass * weed
    return np.round(np.clip(rgb, 0, 1) * 255).astype(np.uint8)


def room_floor_heights(n=129, seed=3):
    """(n, n) float32 fBm floor relief in metres, 0..0.15."""
    from mi_heightfield import terrain
    return terrain.fbm(n, n, amplitude=0.15, roughness=1.6, seed=seed).astype(np.float32)


#: The DEM's tiles (dem_tiles.xml): rows and columns of tiles.
TILES = (2, 2)
#: GeoKeys of a geographic WGS 84 raster whose pixels stand for their areas:
#: GTModelTypeGeoKey geographic, GTRasterTypeGeoKey PixelIsArea, GeographicTypeGeoKey 4326.
GEOGRAPHIC_AREA_KEYS = ((1024, 2), (1025, 1), (2048, 4326))


def jacksboro_tiles(out_dir):
    """Write the DEM as :data:`TILES` GeoTIFF tiles on its real ground into ``out_dir``
    (see the module docstring); returns their paths."""
    try:
        import tifffile
    except ImportError:
        raise SystemExit("make_inputs.py writes the DEM's GeoTIFF tiles with tifffile: pip "
                         "install 'mi-heightfield[geotiff]'") from None
    from mi_heightfield import terrain
    data = terrain._jacksboro()
    elevation, step = data['elevation'], float(data['dx'])
    west, north = float(data['xmin']), float(data['ymin'])  # row 0 is the northern edge
    directory = [1, 1, 0, len(GEOGRAPHIC_AREA_KEYS)]
    for key, value in GEOGRAPHIC_AREA_KEYS:
        directory += [key, 0, 1, value]
    cuts = [np.linspace(0, n, k + 1).round().astype(int)
            for n, k in zip(elevation.shape, TILES)]
    paths = []
    for i in range(TILES[0]):
        for j in range(TILES[1]):
            (r0, r1), (c0, c1) = cuts[0][i:i + 2], cuts[1][j:j + 2]
            path = Path(out_dir) / f'jacksboro_tile_{i}_{j}.tif'
            tags = [(34735, 'H', len(directory), directory, True),
                    (33550, 'd', 3, (step, step, 0.0), True),
                    (33922, 'd', 6, (0.0, 0.0, 0.0, west + c0 * step, north - r0 * step, 0.0),
                     True)]
            tifffile.imwrite(path, np.ascontiguousarray(elevation[r0:r1, c0:c1]),
                             extratags=tags, photometric='minisblack')
            paths.append(path)
    return paths


def make_all(out_dir=HERE):
    """Write every input file into ``out_dir``; returns their paths. The EXRs are written
    with at least two Dr.Jit threads (:mod:`mi_heightfield.exr_threads`): in a process
    allowed one core, Dr.Jit's pool has one and the first write hung for good."""
    import mi_heightfield  # noqa: F401
    import mitsuba as mi
    from mi_heightfield.exr_threads import exr_safe_threads
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    dem = jacksboro_heights()
    paths = {name: out_dir / name for name in ('jacksboro.exr', 'jacksboro_color.png',
                                               'jacksboro_glow.exr', 'waves.exr',
                                               'seafloor.exr', 'seafloor_color.png',
                                               'room_floor.exr')}
    with exr_safe_threads():
        _write_exr(paths['jacksboro.exr'], dem)
        mi.Bitmap(jacksboro_colors(dem), mi.Bitmap.PixelFormat.RGB).write(
            str(paths['jacksboro_color.png']))
        mi.Bitmap(jacksboro_glow(dem), mi.Bitmap.PixelFormat.RGB).write(
            str(paths['jacksboro_glow.exr']))
        _write_exr(paths['waves.exr'], wave_heights())
        _write_exr(paths['seafloor.exr'], seafloor_heights())
        mi.Bitmap(seafloor_colors(), mi.Bitmap.PixelFormat.RGB).write(
            str(paths['seafloor_color.png']))
        _write_exr(paths['room_floor.exr'], room_floor_heights())
    return list(paths.values()) + jacksboro_tiles(out_dir)


if __name__ == '__main__':
    for path in make_all(sys.argv[1] if len(sys.argv) > 1 else HERE):
        print(f'{path}  {path.stat().st_size / 1024:.0f} KiB')
