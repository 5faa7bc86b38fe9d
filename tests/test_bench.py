"""The benchmark harness runs (tiny sizes): its numbers are well-formed, not its speed."""

from mi_heightfield.bench import markdown_table, scaling


def test_scaling_measure_reports_every_column():
    row = scaling.measure(32, rays=32, repeats=1)
    assert row['N'] == 32 and row['update_ms'] > 0 and row['mesh_build_s'] > 0
    assert 5.0 < row['mmm_bytes'] < 6.0 < row['mesh_bytes']
    for view in scaling.VIEWS:
        stats = row[view]
        assert stats['mmm'] > 0 and stats['embree'] > 0
        assert 0 < stats['mean'] <= stats['p99'] <= stats['max']


def test_markdown_table():
    assert markdown_table(['a', 'b'], [[1, 2]]) == '| a | b |\n|---|---|\n| 1 | 2 |\n'
