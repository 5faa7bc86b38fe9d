"""The benchmark harness runs (tiny sizes): its numbers are well-formed, not its speed."""

import numpy as np
import pytest

import drjit as dr
import mitsuba as mi

from mi_heightfield import bench, runtime
from mi_heightfield.bench import __main__ as bench_command
from mi_heightfield.bench import (RELIEF, WORKLOADS, depths, frames, gradients, markdown_table,
                                  pareto, profile, scaling, secondary, target_stem, tiles,
                                  workload)
from mi_heightfield.counters import OUTCOMES


def test_the_benchmarks_refuse_to_run_outside_a_clone(monkeypatch, tmp_path):
    """Run from an installed package, with no scenes/ beside it, the benchmarks are refused
    before any runs or makes a folder: ``scenes`` had written an empty table into
    site-packages/figures/."""
    ran = []
    monkeypatch.setattr(bench, 'SCENES', tmp_path / 'site-packages' / 'scenes')
    monkeypatch.setattr(bench_command, 'FIGURES', tmp_path / 'figures')
    monkeypatch.setattr(bench_command, 'run', lambda *args: ran.append(args))
    monkeypatch.setattr('sys.argv', ['python -m mi_heightfield.bench', 'scenes', '--quick'])
    with pytest.raises(SystemExit, match=r"read the repository's scenes/ .* no scenes/ beside "
                                         r"it; run them from a clone of the repository"):
        bench_command.main()
    assert ran == [] and not (tmp_path / 'figures').exists()


@pytest.mark.parametrize('name', WORKLOADS)
def test_workloads_share_the_relief(name):
    heights = workload(name, 64)
    assert heights.shape == (65, 65) and heights.dtype == np.float32
    assert heights.min() == 0 and abs(heights.max() - RELIEF) < 1e-6


def test_scaling_measure_reports_every_column(tmp_path):
    row = scaling.measure('fbm', 32, rays=32, repeats=1, output=tmp_path)
    assert row['N'] == 32 and row['update_ms'] > 0 and row['mesh_build_s'] > 0
    # 33 x 33 samples padded to whole tiles of 8 x 8 (40 x 40) take more than the 4.5-4.7
    # bytes per sample of large fields (test_mipmap)
    assert 4.0 < row['mmm_bytes'] < 8.0 < row['mesh_bytes']
    assert row['mmm_rss'] > 0 and row['mesh_rss'] > 0
    assert row['mmm_steady'] <= row['mmm_rss'] and row['mesh_steady'] <= row['mesh_rss']
    assert row['mmm_process_peak'] * 2 ** 30 > row['mmm_rss'] * 33 ** 2
    for view in scaling.VIEWS:
        assert row['mmm'][view] > 0 and row['embree'][view] > 0
        counts = row['iterations'][view]
        assert 0 < counts['mean'] <= counts['p99'] <= counts['max']
        # from the camera's horizon table: timed, and fewer iterations than from the box
        assert row['mmm_table'][view] > 0
        assert 0 < row['iterations_table'][view]['mean'] < counts['mean']
        milliseconds, nbytes = row['table'][view]
        assert milliseconds > 0 and nbytes > 0
    text = scaling.table([row], 32, 1)
    assert '(mesh not built)' not in text and 'low from the table' in text


def test_secondary_rays_are_measured_per_kind():
    """Every kind of ray is measured on both sides; the shadow rays go the more often
    unblocked the higher the sun, and both sides agree on hit or miss."""
    rows = secondary.measure('dem', 64, rays=64, repeats=1)
    kinds = [r['kind'] for r in rows]
    assert kinds == (['primary', 'bounce'] + [f'shadow {e}°' for e in secondary.SUN_ELEVATIONS]
                     + [secondary.GROUPED_BOUNCE])
    for row in rows:
        assert row['mmm'] > 0 and row['embree'] > 0 and row['packet_ns'] > 0
        assert 0 < row['mean'] <= row['packet'] <= row['max'] and row['agreement'] > 0.99
    # The grouped bounce rays are the bounce rays, in another order: the same hits.
    bounce, grouped = rows[1], rows[-1]
    for key in ('rays', 'mean', 'p99', 'max', 'hit_fraction', 'agreement'):
        assert grouped[key] == bounce[key]
    blocked = [r['hit_fraction'] for r in rows[2:-1]]
    assert blocked == sorted(blocked, reverse=True) and blocked[0] > blocked[-1]
    text = secondary.table(rows, 64, 1)
    assert 'shadow 15°' in text and 'lanes' in text


def test_lit_side_shadow_rays_are_those_facing_the_sun():
    """The lit side's shadow rays are the share of the surface points that face the sun,
    more of them the higher the sun, each measured on both sides."""
    rows = secondary.measure_lit_side('dem', 64, rays=64, repeats=1)
    assert [r['kind'] for r in rows] == [f'shadow {e}°' for e in secondary.SUN_ELEVATIONS]
    shares = [r['lit'] for r in rows]
    assert 0 < shares[0] < shares[-1] < 1 and shares == sorted(shares)
    for row in rows:
        assert row['mmm'] > 0 and row['embree'] > 0 and row['packet'] > 0
    assert 'facing the sun' in secondary.lit_side_table(rows)


@pytest.fixture(scope='module')
def dem_rays():
    """The secondary benchmark's field, mesh and ray sets for the 64² DEM."""
    return secondary.field_and_rays('dem', 64, 64)


def test_secondary_timed_calls_trace_every_ray(dem_rays):
    """The calls the benchmark times answer for every ray what the untimed queries do,
    on the field and on the mesh (a call that traced nothing would look fast)."""
    field, scene, sets = dem_rays
    for kind, (ray, any_hit) in sets.items():
        for target in (field, scene):
            timed = secondary.timed_query(target, ray, any_hit, secondary.coherent(kind))()
            expected = secondary.hits(target, ray, any_hit)
            assert np.array_equal(timed.numpy(), expected), (kind, type(target).__name__)
            assert expected.any(), kind


def test_timed_calls_with_inactive_lanes_trace_only_the_active_rays(dem_rays):
    """The sparse-packet measurement's calls answer for the active rays as the full query
    does and report nothing for the others, on the field and on the mesh."""
    field, scene, sets = dem_rays
    ray, _ = sets['bounce']
    chosen = np.random.default_rng(3).random(dr.width(ray.o)) < 0.4
    for target in (field, scene):
        timed = secondary.timed_query(target, ray, False, active=mi.Bool(chosen))().numpy()
        expected = secondary.hits(target, ray, False)
        assert np.array_equal(timed[chosen], expected[chosen]) and not timed[~chosen].any()
        assert expected[chosen].any()


def test_occupancy_rows_thin_out_the_packets():
    """Each further bounce traces a smaller share of the lanes (the bounce rays' hit
    fraction to the power of the bounce), and both sides trace them."""
    rows = secondary.measure_occupancy('dem', 64, rays=64, repeats=1, vertices=3)
    assert [r['bounce'] for r in rows] == [1, 2, 3] and rows[0]['active'] == 1.0
    shares = [r['active'] for r in rows]
    assert shares == sorted(shares, reverse=True) and shares[-1] < 0.5
    assert all(r['mmm'] > 0 and r['embree'] > 0 and r['packet'] > 0 for r in rows)
    assert 'lanes active' in secondary.occupancy_table(rows)


def test_profile_accounts_for_every_iteration():
    """The profile's outcomes add up to the iterations each ray took; camera rays descend
    (refine) and never climb, rising shadow rays climb; packets run at least as many
    iterations as their mean lane, and a branch no more often than they iterate."""
    rows = profile.measure('dem', 128, rays=128)
    for row in rows:
        total = sum(row[outcome] for outcome in OUTCOMES if not outcome.startswith('cell'))
        total += row['cell hits'] + row['cell misses']
        assert abs(total - row['iterations']) < 1e-6 * row['iterations'], row['kind']
        assert row['packet_iterations'] >= row['iterations']
        assert 0 < row['solve_share'] <= row['cell_share'] <= 1
        assert 1 <= row['solve_lanes'] <= row['cell_lanes'] <= 16
    by_kind = {row['kind']: row for row in rows}
    assert by_kind['primary']['refine'] > 1 and by_kind['primary']['climb'] == 0
    assert by_kind['shadow 30°']['climb'] > 0
    assert 'refine / sibling / up / climb' in profile.table(rows, 128)


def test_pareto_errors_rank_the_methods(tmp_path):
    """On a small field the exact leaves agree with the float64 reference, the coarse
    search errs most, and more search steps err less."""
    heights = workload('fbm', 32)
    cameras = [pareto.camera_view(heights, 'oblique', 64, 4)]
    rows = {r['label']: r for r in pareto.run('fbm', cameras, pareto.methods(heights, 64), 1)}
    exact, triangles = rows['MMM bilinear (exact)'], rows['Embree mesh k=1']
    assert exact['median'] < 1e-6 and exact['disagree'] < 0.01
    # Against the anti-aliased frame the exact leaf errs by its aliasing alone; the
    # triangles' facets add the error of their normals.
    assert 0 < exact['rmse'] < rows['MMM triangles (exact)']['rmse']
    assert rows['Embree mesh k=1']['rmse'] == pytest.approx(
        rows['MMM triangles (exact)']['rmse'], rel=0.05)
    assert rows['MMM triangles (exact)']['median'] == pytest.approx(triangles['median'], rel=0.05)
    assert rows['MMM search 2+1']['median'] > rows['MMM search 16+8']['median']
    assert rows['Embree mesh k=8']['median'] < rows['Embree mesh k=1']['median']


@pytest.mark.parametrize('cpu, features, stem', [
    ('rocketlake', '+avx2,+avx512f,+fma', 'secondary'),
    ('znver5', '+avx2,+avx512f,+fma', 'secondary_znver5'),
    ('znver3', '+avx2,-avx512f,+fma', 'secondary_avx2'),
    ('znver5', '+avx2,-avx512f,+fma', 'secondary_avx2'),
    ('haswell', '+avx2,+fma', 'secondary_avx2')])
def test_figures_are_named_by_the_kernels_instruction_set(monkeypatch, cpu, features, stem):
    # AVX2 kernels, native (an AMD Zen) or compiled for AVX2 on an AVX-512 CPU, write their
    # own figures beside the AVX-512 ones rather than over them; so do AVX-512 kernels on
    # AMD Zen, whose ratios to Embree differ from Intel's.
    monkeypatch.setattr(runtime, 'llvm_target', lambda: (cpu, features, 8))
    assert target_stem('secondary') == stem


def test_scaling_run_names_its_figures_by_the_instruction_set(monkeypatch, tmp_path):
    # The parent process names the files (each N is measured in a child of its own).
    monkeypatch.setattr(runtime, 'llvm_target', lambda: ('any', '+avx2,+fma', 8))
    scaling.main(sizes=(32,), rays=32, repeats=1, output=tmp_path)
    assert sorted(path.name for path in tmp_path.glob('scaling*')) == [
        'scaling_avx2.json', 'scaling_avx2.md', 'scaling_avx2.png']


def test_markdown_table():
    assert markdown_table(['a', 'b'], [[1, 2]]) == '| a | b |\n|---|---|\n| 1 | 2 |\n'


# Relative RMSE between the height field's and the mesh's frame in the quick run. Same
# surface and same seeds: measured 0.0005-0.0021. For scale, at these settings (160 x 90,
# 8 spp) renders with independent seeds differ by 0.20-0.22, and the height field against
# the mesh differs by 0.11-0.13 when its heights are raised by 1% of their range and by
# 0.16-0.20 when they are 3% too high: 0.02 is 10x the agreement and 5x below the smallest
# of those errors.
FRAME_RMSE = 0.02


def test_frames_quick_run_writes_table_and_matching_images(tmp_path):
    rows = frames.main(quick=True, output=tmp_path)
    assert [(r['workload'], r['N']) for r in rows] == [
        ('fbm', 256), ('dem', 256), ('fbm', 512), ('dem', 512)]
    table = (tmp_path / f"{target_stem('frames')}.md").read_text()
    # One row per frame, and the first-vertex rays of the smallest N's frames.
    assert table.count('\n| fbm |') == 2 + 6 and table.count('\n| dem |') == 2 + 6
    assert '\n| dem | 256 | shadow (sunsky sample) |' in table
    # The camera rays from the horizon table: fewer iterations, a table made and sized.
    for name in frames.WORKLOADS:
        lines = {line.split(' | ')[2]: line.split(' | ') for line in table.splitlines()
                 if line.startswith(f'| {name} | 256 | camera')}
        plain, tabled = lines['camera'], lines['camera, horizon table']
        assert float(tabled[6]) < 0.8 * float(plain[6])
        assert tabled[7].endswith('MB |') and float(tabled[7].split(' ms')[0]) > 0
    for r in rows:
        assert (tmp_path / f"frames_{r['workload']}_{r['N']}.png").stat().st_size > 1000
        for renderer in frames.RENDERERS:
            m = r[renderer]
            assert 0 < m['first_pass'] <= m['render'] < m['total'] and m['bytes'] > 0
            # A pass of its own (no comparison of timings: under load one pass may take
            # as long as the two of the frame).
            assert m['paired_pass'] > 0
        assert r['mesh_hf_path']['paired_pass'] > 0
        assert r['heightfield']['bytes'] < r['mesh']['bytes']
        assert r['rmse'] < FRAME_RMSE
    assert '| mesh with hf_path: paired pass (s) | MMM / mesh with hf_path |' in table
    # The low-sun frames: one row per (N, elevation), each with three positive timings.
    for n, elevation in frames.LOW_SUN_QUICK:
        line = next(line for line in table.splitlines()
                    if line.startswith(f'| {n} | {elevation:.0f}° |'))
        seconds = [float(x) for cell in line.split('|')[3:6:2] for x in cell.split('/')]
        assert len(seconds) == 3 and min(seconds) > 0


def test_depths_quick_run_splits_each_frame_into_its_stages(tmp_path):
    rows = depths.main(64, (48, 27), 2, output=tmp_path, workloads=('dem',))
    table = (tmp_path / f"{target_stem('depths')}.md").read_text()
    assert [r['workload'] for r in rows] == ['dem']
    for r in rows:
        assert sorted(r['passes']) == sorted(depths.DEPTHS)
        for depth in depths.DEPTHS:
            assert all(r['passes'][depth][side] > 0 for side, _, _ in depths.SIDES)
            assert f"| {r['workload']} | {r['N']} | {depth} |" in table
        # The stages add up to the full-depth pass of either hf_path side.
        for side in ('heightfield', 'mesh_hf_path'):
            assert sum(depths.stages(r, side)) == pytest.approx(
                r['passes'][depths.DEPTHS[-1]][side])
        assert r['sky'] > 0
        # The kernels of the two hf_path passes pair up, and their parts add up to the pass.
        assert sum(mmm for mmm, _ in r['kernels'].values()) == pytest.approx(
            r['kernel_totals'][0])
        assert sum(mesh for _, mesh in r['kernels'].values()) == pytest.approx(
            r['kernel_totals'][2])
    for stage in depths.STAGES:
        assert f"| {stage} |" in table
    assert '| the whole pass (its kernels) |' in table


def test_a_pass_kernels_are_put_in_their_parts_by_the_fields_kernels():
    from mi_heightfield.bench import kernels
    any_hit, nearest = {'heightfield_any_hit'}, {'heightfield_traversal'}
    # (ms, lanes, loops) of a pass with one packed wavefront: first kernel, grouping,
    # shadow and bounce rays, shading; the same packed; the last loop; the splat.
    field = [(100, 64, nearest), (1, 64, set()), (40, 64, any_hit), (1, 64, set()),
             (50, 64, nearest), (20, 64, set()), (8, 16, set()), (7, 16, any_hit),
             (9, 16, nearest), (3, 4, {'hf_path', *any_hit, *nearest}), (10, 64, set())]
    mesh = [(ms * 2, lanes, set()) for ms, lanes, _ in field]
    parts = kernels.parts(field, mesh)
    assert list(parts) == list(kernels.PARTS)
    assert [mmm for mmm, _ in parts.values()] == [100, 40, 50, 7, 9, 3, 40]
    assert all(mesh == 2 * mmm for mmm, mesh in parts.values())
    assert kernels.parts(field, mesh[:-1]) is None  # passes that cannot be paired


def test_sun_elevation_is_the_sunsky_direction_angle():
    for elevation in (17.0, 30.0, 60.0):
        direction = np.array(frames.sun_sky(elevation)['sun_direction'])
        assert np.linalg.norm(direction) == pytest.approx(1.0)
        assert np.degrees(np.arcsin(direction[2])) == pytest.approx(elevation)
        assert direction[0] == pytest.approx(direction[1]) and direction[0] < 0  # south-west


def test_frame_rays_are_the_first_vertex_of_the_frame():
    """A camera ray per sample of every pixel, a bounce ray from each camera ray's hit and
    a shadow ray from those whose emitter sample lies above the tangent plane (as `hf_path`
    traces them), traced on both sides."""
    rows = frames.measure_frame_rays('fbm', 64, (32, 18), 4, repeats=1)
    kinds = {r['kind']: r for r in rows}
    assert list(kinds) == ['camera', 'camera, horizon table', 'bounce', 'bounce, grouped',
                           'shadow (sunsky sample)', 'shadow (sunsky sample), grouped']
    camera, bounce, shadow = kinds['camera'], kinds['bounce'], kinds['shadow (sunsky sample)']
    assert camera['rays'] == kinds['camera, horizon table']['rays'] == 32 * 18 * 4
    assert 0 < shadow['rays'] < bounce['rays'] <= camera['rays']
    assert kinds['bounce, grouped']['rays'] == bounce['rays']
    assert kinds['shadow (sunsky sample), grouped']['rays'] == shadow['rays']
    assert all(r['mmm'] > 0 and r['embree'] > 0 and r['packet'] > 0 for r in rows)
    # Only the camera rays from the table carry its making.
    assert [kind for kind, r in kinds.items() if 'table_ms' in r] == ['camera, horizon table']
    assert kinds['camera, horizon table']['table_bytes'] > 0


def test_lod_study_measures_against_the_exact_leaf():
    rows = {(r['label'], r['view']): r for r in pareto.lod_study(64, 64, repeats=1)}
    for view in pareto.VIEWS:
        exact = rows[('MMM bilinear (exact)', view)]
        assert exact['disagree'] == 0 and exact['median'] == 0 and exact['rmse'] > 0
        coarse = rows[('MMM bilinear, LOD 4 px', view)]
        assert coarse['iterations'] <= exact['iterations']


def test_gradients_quick_run_recovers_detail_and_compares_a_step_with_the_mesh(tmp_path):
    summary = gradients.main(quick=True, output=tmp_path)
    assert summary['final_error'] < 0.8 * summary['start_error']
    # The field's gradients are the mesh's but where a sample's rays differ (an edge).
    assert len(summary['differences']) == len(gradients.QUICK_COST_SIZES)
    assert max(whole for whole, _ in summary['differences']) < 0.1
    assert max(without for _, without in summary['differences']) < 1e-2
    table = (tmp_path / f"{target_stem('gradients')}.md").read_text()
    for n in gradients.QUICK_COST_SIZES:
        assert f'\n| {n} | ' in table
    assert (tmp_path / 'gradients.png').stat().st_size > 10000


def test_tiles_quick_run_renders_each_split_as_its_meshes(tmp_path):
    rows = tiles.main(quick=True, output=tmp_path)
    assert [(r['k'], r['cells'], r['water'], r['traced']) for r in rows] == [
        (1, [256], False, 'one field'), (2, [128], False, 'merged'),
        (2, [128], True, 'merged'), (2, [96, 160], False, 'merged'),
        (3, [85, 86], False, 'walked')]
    table = (tmp_path / f"{target_stem('tiles')}.md").read_text()
    assert table.count('\n| 2 x 2 | 128 | merged |') == 1
    assert table.count('\n| 2 x 2 under water | 128 | merged |') == 1
    assert table.count('\n| 2 x 2 | 96 and 160 | merged |') == 1
    assert table.count('\n| 3 x 3 | 85 and 86 | walked |') == 1
    # No table at 1 x 1; a merged grid's levels alone (its samples are the tiles'); pooled.
    bytes_per_sample = [r['table_bytes'] for r in rows]
    assert bytes_per_sample[0] == bytes_per_sample[4] == 0
    assert all(0 < b < 1 for b in bytes_per_sample[1:4])
    for r in rows:
        assert r['rmse'] < FRAME_RMSE  # the tiles' fields render as the tiles' meshes
        for side in ('heightfield', 'mesh'):
            assert r[side]['first_pass'] > 0 and r[side]['paired_pass'] > 0
