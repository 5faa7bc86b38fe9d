"""Tiles that will not meet: the cracks between tiles that do not share border samples."""

import numpy as np
import pytest

import mitsuba as mi
from mi_heightfield import tensor
from mi_heightfield.loading import load_dict
from mi_heightfield.scene import SceneGeometry, height_fields
from mi_heightfield.terrain import fbm
from mi_heightfield.tile_checks import cracks

from conftest import logged_warnings
from test_field_table import tiles_of


def blocks(heights, k, spacing=1.0, turn=0.0):
    """``heights`` cut into ``k x k`` blocks that do *not* share their border samples (as a
    DEM's tiles of N x N pixels), each placed where its samples lie on a grid of
    ``spacing`` (world units per sample) turned by ``turn`` degrees about z, as shape dicts
    ``block_{row}{column}``."""
    rows, cols = (n // k for n in heights.shape)
    fields = {}
    for i in range(k):
        for j in range(k):
            block = heights[i * rows:(i + 1) * rows, j * cols:(j + 1) * cols]
            centre = [spacing * (j * cols + (cols - 1) / 2),
                      spacing * (i * rows + (rows - 1) / 2), 0]
            to_world = (mi.ScalarTransform4f().rotate([0, 0, 1], turn).translate(centre)
                        .scale([spacing * (cols - 1) / 2, spacing * (rows - 1) / 2, 1]))
            fields[f'block_{i}{j}'] = {'type': 'heightfield', 'data': tensor(block),
                                       'to_world': to_world}
    return fields


@pytest.mark.parametrize('turn', [0.0, 90.0])
def test_blocks_without_shared_borders_are_cracked_and_rays_fall_through(turn):
    """2 x 2 blocks that do not share their borders: every neighbouring pair is one cell
    apart, the warning names them, and a vertical ray into the crack meets nothing."""
    heights = fbm(16, 16, seed=3, amplitude=0.5) + 1.0
    scene_dict = {'type': 'scene', **blocks(heights, 2, spacing=0.5, turn=turn)}
    with logged_warnings() as warnings:
        scene = load_dict(scene_dict)
    found = cracks(height_fields(scene))
    assert sorted((a, b) for a, b, _ in found) == [('block_00', 'block_01'),
                                                   ('block_00', 'block_10'),
                                                   ('block_01', 'block_11'),
                                                   ('block_10', 'block_11')]
    assert all(gap == pytest.approx(0.5) for _, _, gap in found)
    named = [warning for warning in warnings if 'one cell apart' in warning]
    assert len(named) == 1 and '4 pairs of fields lie side by side' in named[0] \
        and 'block_00 and block_01 (0.5 apart)' in named[0] and 'and 1 more' in named[0]
    # Between the blocks' samples 7 and 8 along x (3.5 and 4 world units), in the first row.
    crack = mi.ScalarTransform4f().rotate([0, 0, 1], turn) @ mi.ScalarPoint3f(3.75, 1.0, 10.0)
    ray = mi.Ray3f(mi.Point3f(*crack), mi.Vector3f(0, 0, -1))
    beside = mi.Ray3f(mi.Point3f(*(mi.ScalarTransform4f().rotate([0, 0, 1], turn)
                                   @ mi.ScalarPoint3f(3.25, 1.0, 10.0))), mi.Vector3f(0, 0, -1))
    geometry = SceneGeometry(scene)
    assert not geometry.ray_test(ray).numpy()[0]
    assert geometry.ray_test(beside).numpy()[0]


def test_tiles_that_share_their_borders_or_lie_apart_are_not_cracked():
    heights = fbm(33, 33, seed=4, amplitude=0.5)
    assert cracks(height_fields(load_dict({'type': 'scene', **tiles_of(heights, 4)}))) == []
    # Blocks three cells apart, or one cell apart but of different cell sizes.
    apart = blocks(fbm(16, 16, seed=5), 2, spacing=1.0)
    for name in ('block_01', 'block_11'):
        apart[name]['to_world'] = mi.ScalarTransform4f().translate([2.0, 0, 0]) \
            @ apart[name]['to_world']
    apart['block_10']['to_world'] = mi.ScalarTransform4f().translate([0, 2.0, 0]) \
        @ apart['block_10']['to_world']
    apart['block_11']['to_world'] = mi.ScalarTransform4f().translate([0, 2.0, 0]) \
        @ apart['block_11']['to_world']
    with logged_warnings() as warnings:
        scene = load_dict({'type': 'scene', **apart})
    assert cracks(height_fields(scene)) == []
    assert not any('one cell apart' in warning for warning in warnings)
    coarse = blocks(fbm(16, 16, seed=5), 2, spacing=1.0)
    coarse['block_01']['data'] = tensor(np.asarray(coarse['block_01']['data'])[::2, ::2].copy())
    coarse_fields = height_fields(load_dict({'type': 'scene', 'a': coarse['block_00'],
                                             'b': coarse['block_01']}))
    assert cracks(coarse_fields) == []


@pytest.mark.parametrize('turn', [0.0, 90.0])
def test_tiles_whose_shared_border_differs_are_stepped_and_named(turn):
    """4 x 4 tiles of one field, one of them raised by 0.01 (a tile scaled on its own): it
    and its four neighbours share a border whose samples differ, the warning names them
    with the step's height, and the tiles are not merged; the field's own tiles (and
    blocks one cell apart) have no step."""
    from mi_heightfield.tile_checks import steps
    heights = fbm(33, 33, seed=4, amplitude=0.5)
    spin = mi.ScalarTransform4f().rotate([0, 0, 1], turn)
    tiles = {name: {**shape, 'to_world': spin @ shape['to_world']}
             for name, shape in tiles_of(heights, 4).items()}
    assert steps(height_fields(load_dict({'type': 'scene', **tiles}))) == []
    tiles['tile_11']['data'] = tensor(np.asarray(tiles['tile_11']['data']) + 0.01)
    with logged_warnings() as warnings:
        scene = load_dict({'type': 'scene', **tiles})
    found = steps(height_fields(scene))
    assert sorted((a, b) for a, b, _ in found) == [('tile_01', 'tile_11'), ('tile_10', 'tile_11'),
                                                   ('tile_11', 'tile_12'), ('tile_11', 'tile_21')]
    assert all(step == pytest.approx(0.01, rel=1e-3) for _, _, step in found)
    named = [warning for warning in warnings if 'share a border' in warning]
    assert len(named) == 1 and '4 pairs of fields' in named[0] and 'and 1 more' in named[0] \
        and 'tile_01 and tile_11 (by up to 0.01)' in named[0]
    assert SceneGeometry(scene).tables[0].merged is None
    blocked = {'type': 'scene', **blocks(fbm(16, 16, seed=3), 2, spacing=0.5)}
    assert steps(height_fields(load_dict(blocked))) == []


def test_the_sorted_search_finds_what_comparing_every_pair_finds():
    """Random rectangles of two cell sizes on a lattice of tenths of a cell, many of them
    side by side, a cell apart, overlapping or on the windows' very edges: the search over
    grids sorted by their edges (:func:`tile_checks._side_by_side`) finds exactly the
    pairs that comparing every pair with every other finds."""
    from mi_heightfield import tile_checks
    rng = np.random.default_rng(7)
    windows = (tile_checks.CRACK_GAP, tile_checks.SHARED_BORDER_GAP)
    seen = [0, 0]
    for _ in range(20):
        grids = []
        for _ in range(int(rng.integers(2, 60))):
            pitch = np.array([rng.choice([0.5, 1.0])] * 2)
            lo = rng.integers(0, 40, 2) * pitch / 10 * rng.choice([1, 10], 2)
            grids.append((None, lo, lo + rng.integers(1, 6, 2) * pitch, pitch))
        tile_checks_pairs = tile_checks._side_by_side(grids, windows)
        for window, (found, (least, most)) in enumerate(zip(tile_checks_pairs, windows)):
            every = []
            for i, (_, lo_a, hi_a, pitch_a) in enumerate(grids):
                for j, (_, lo_b, hi_b, pitch_b) in enumerate(grids):
                    for axis in (0, 1):
                        other = 1 - axis
                        gap = lo_b[axis] - hi_a[axis]
                        facing = min(hi_a[other], hi_b[other]) - max(lo_a[other], lo_b[other])
                        if (i != j and np.all(np.abs(pitch_a - pitch_b) <= 1e-3 * pitch_a)
                                and facing > pitch_a[other]
                                and least * pitch_a[axis] < gap < most * pitch_a[axis]):
                            every.append((i, j, axis, gap))
            assert sorted(found) == sorted(every)
            seen[window] += len(every)
    assert min(seen) > 20, seen
