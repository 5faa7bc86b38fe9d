"""Termination: the worst rays a fuzzer finds stay within the documented iteration bound."""

from pathlib import Path

import numpy as np

import mitsuba as mi
from mi_heightfield.terrain import fbm
from mi_heightfield.traversal import iteration_bound

from conftest import heightfield

WORST_RAYS = Path(__file__).parent / 'data' / 'worst_rays.npz'


def field_for_fuzzing(leaf='bilinear'):
    """A rough 129 x 129 field whose ridges make skimming rays expensive."""
    return heightfield(fbm(129, 129, seed=50, amplitude=0.4, roughness=1.2), leaf=leaf)


def rays_of(origins, directions):
    return mi.Ray3f(o=mi.Point3f(np.asarray(origins, np.float32).T),
                    d=mi.Vector3f(np.asarray(directions, np.float32).T))


def random_skimming_rays(rng, count):
    """Low rays across the field, the ones that take the most iterations."""
    origin = np.stack([rng.uniform(-1.2, 1.2, count), rng.uniform(-1.2, 1.2, count),
                       rng.uniform(0.0, 0.5, count)], -1)
    angle = rng.uniform(0, 2 * np.pi, count)
    direction = np.stack([np.cos(angle), np.sin(angle), rng.uniform(-0.3, 0.05, count)], -1)
    return origin, direction / np.linalg.norm(direction, axis=1)[:, None]


def fuzz_worst_rays(field, rng, rounds, count=50000, keep=64):
    """Random search plus mutation of the rays with the most iterations."""
    origins, directions = random_skimming_rays(rng, count)
    for _ in range(rounds):
        iterations = field.trace(rays_of(origins, directions)).iterations.numpy()
        best = np.argsort(iterations)[-keep:]
        parents_o, parents_d = origins[best], directions[best]
        pick = rng.integers(0, keep, count)
        origins = parents_o[pick] + rng.normal(scale=1e-3, size=(count, 3))
        directions = parents_d[pick] + rng.normal(scale=1e-3, size=(count, 3))
        directions /= np.linalg.norm(directions, axis=1)[:, None]
        origins[:keep], directions[:keep] = parents_o, parents_d  # elitism
    iterations = field.trace(rays_of(origins, directions)).iterations.numpy()
    best = np.argsort(iterations)[-keep:]
    return origins[best], directions[best], iterations[best]


def test_fuzzed_worst_rays_stay_within_the_bound(scale_factor):
    field = field_for_fuzzing()
    mip = field.mipmap
    bound = iteration_bound(mip.nx, mip.ny, mip.top)
    origins, directions, iterations = fuzz_worst_rays(field, np.random.default_rng(51),
                                                      rounds=4 * scale_factor)
    result = field.trace(rays_of(origins, directions))
    assert not result.exhausted.numpy().any()
    assert result.iterations.numpy().max() <= bound
    # The search does find expensive rays (far above the typical ~20 iterations)...
    assert iterations.max() > 100
    # ...and they are still well within the bound, whatever the leaf.
    for leaf in ('bilinear', 'triangles', 'search'):
        stats = field_for_fuzzing(leaf).trace(rays_of(origins, directions))
        assert not stats.exhausted.numpy().any()
        assert stats.iterations.numpy().max() <= bound


def test_stored_worst_rays_regression():
    """The worst rays found by earlier fuzzing runs (kept in tests/data)."""
    stored = np.load(WORST_RAYS)
    field = field_for_fuzzing()
    mip = field.mipmap
    result = field.trace(rays_of(stored['origins'], stored['directions']))
    assert not result.exhausted.numpy().any()
    assert result.iterations.numpy().max() <= iteration_bound(mip.nx, mip.ny, mip.top)
    # Same iteration counts as when they were found: the traversal did not get worse.
    assert (result.iterations.numpy() <= stored['iterations']).all()
