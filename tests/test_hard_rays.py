"""Rays that break naive traversals: along grid lines, through vertices, on the border."""

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield import reference
from mi_heightfield.terrain import fbm

from conftest import heightfield, ray_arrays

COUNT = 20000
ROWS, COLS = 17, 23


def trace_against_reference(heights, origins, directions, leaf):
    shape = heightfield(heights, leaf=leaf)
    ray = mi.Ray3f(o=mi.Point3f(np.asarray(origins, np.float32).T),
                   d=mi.Vector3f(np.asarray(directions, np.float32).T))
    result = shape.trace(ray)
    o, d, _ = ray_arrays(ray)
    grid = reference.grid_from_world(*heights.shape)
    t_ref = reference.intersect(heights, *reference.rays_to_grid(grid, o, d), leaf=leaf)[0]
    return result, result.t.numpy(), t_ref


def vertices(rng):
    c, r = rng.integers(0, COLS, COUNT), rng.integers(0, ROWS, COUNT)
    return -1 + 2 * c / (COLS - 1), -1 + 2 * r / (ROWS - 1)


def unit(v):
    return v / np.linalg.norm(v, axis=1)[:, None]


def cases(rng):
    x, y = vertices(rng)
    z_start = np.full(COUNT, 2.0)
    slope = rng.uniform(-0.3, 0.0, COUNT)
    ones, zeros = np.ones(COUNT), np.zeros(COUNT)
    diagonal = unit(np.stack([ones * (COLS - 1), ones * (ROWS - 1), rng.uniform(-3, 0, COUNT) * 8], -1))
    return {
        'down through vertices': (np.stack([x, y, z_start], -1), np.tile([0, 0, -1.0], (COUNT, 1))),
        'down, -0.0 in x and y': (np.stack([x, y, z_start], -1), np.tile([-0.0, -0.0, -1.0], (COUNT, 1))),
        'up from below': (np.stack([x, y, -z_start], -1), np.tile([0, 0, 1.0], (COUNT, 1))),
        'along +x on grid lines': (np.stack([np.full(COUNT, -1.5), y, rng.uniform(0.5, 1, COUNT)], -1),
                                   unit(np.stack([ones, zeros, slope], -1))),
        'along -y on grid lines': (np.stack([x, np.full(COUNT, 1.5), rng.uniform(0.5, 1, COUNT)], -1),
                                   unit(np.stack([-zeros, -ones, slope], -1))),
        'along cell diagonals': (np.stack([x, y, np.full(COUNT, 0.6)], -1) - 0.5 * diagonal, diagonal),
    }


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_no_leaks_on_grid_lines_vertices_and_border(leaf):
    heights = fbm(ROWS, COLS, seed=1, amplitude=0.5)
    for name, (origins, directions) in cases(np.random.default_rng(0)).items():
        result, t, t_ref = trace_against_reference(heights, origins, directions, leaf)
        hit_ref = np.isfinite(t_ref)
        assert hit_ref.sum() > 1000, name
        assert not (hit_ref & ~np.isfinite(t)).any(), f"{name}: leaks"
        assert not np.isnan(t).any() and not result.exhausted.numpy().any(), name
        # The in-cell slack (~2e-5 cells) may turn a ray that skims a convex vertex by
        # less than that into a hit there: allowed on at most 1 in 2000 of these rays.
        both = hit_ref & np.isfinite(t)
        error = np.abs(np.where(both, t, 0) - np.where(both, t_ref, 0))
        wrong = (~hit_ref & np.isfinite(t)) | (error > 1e-5)
        assert wrong.mean() <= 5e-4, f"{name}: {wrong.sum()} rays disagree"


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_extreme_height_ranges(leaf):
    rng = np.random.default_rng(3)
    spike = np.zeros((33, 33), np.float32)
    spike[16, 16] = 1e6
    tiny = fbm(ROWS, COLS, seed=2, amplitude=1e-6)
    for heights, top in ((spike, 1e6), (tiny, 1e-6)):
        target = np.stack([rng.uniform(-0.3, 0.3, COUNT), rng.uniform(-0.3, 0.3, COUNT),
                           rng.uniform(0, top, COUNT)], -1)
        origin = np.stack([rng.uniform(-3, 3, COUNT), rng.uniform(-3, 3, COUNT),
                           rng.uniform(top, 2 * top, COUNT)], -1)
        result, t, t_ref = trace_against_reference(heights, origin, unit(target - origin), leaf)
        hit_ref = np.isfinite(t_ref)
        assert hit_ref.mean() > 0.1
        assert (hit_ref != np.isfinite(t)).mean() < 1e-3
        both = hit_ref & np.isfinite(t)
        assert np.percentile(np.abs(t[both] - t_ref[both]) / t_ref[both], 99) < 1e-5
        assert not result.exhausted.numpy().any()
