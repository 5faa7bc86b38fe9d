"""Dynamic fields through mi.traverse, minimum bounds, normals and area."""

from pathlib import Path

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield import load_dict, tensor
from mi_heightfield.scene import SceneGeometry, height_fields
from mi_heightfield.terrain import fbm
from mi_heightfield.tessellate import tessellate

from conftest import camera_rays, heightfield, launched_kernels, mesh_scene, random_rays


def scene_with(field):
    return mi.load_dict({'type': 'scene', 'field': field})


def test_traverse_updates_heights_scale_and_transform():
    first, second = fbm(40, 30, seed=1), fbm(40, 30, seed=2)
    scene = scene_with(heightfield(first, leaf='triangles'))
    (field,) = scene.shapes()
    params = mi.traverse(scene)
    assert {'field.data', 'field.scale', 'field.to_world'} <= set(params.keys())
    to_world = mi.ScalarTransform4f().translate([0, 0, 0.2]).rotate([0, 0, 1], 15)
    params['field.data'] = tensor(second)
    params['field.scale'] = mi.Float(1.5)
    params['field.to_world'] = to_world
    params.update()
    ray = camera_rays([1.5, -1.5, 1.2], [0, 0, 0], 128)
    t = field.trace(ray).t.numpy()
    t_mesh = mesh_scene(second, 1.5, to_world).ray_intersect_preliminary(ray).t.numpy()
    assert np.isfinite(t_mesh).mean() > 0.3
    assert (np.isfinite(t) != np.isfinite(t_mesh)).mean() < 1e-3
    hit = np.isfinite(t) & np.isfinite(t_mesh)
    np.testing.assert_allclose(t[hit], t_mesh[hit], rtol=1e-4)
    np.testing.assert_allclose(scene.bbox().max, field.bbox().max, atol=1e-5)


def test_a_georeferenced_fields_to_world_is_the_one_after_its_georeference():
    # As in a scene file: an update places the ground as a load with that to_world would
    # (the traversed to_world had held the georeference's mirror too, and an update without
    # it turned the normals down).
    path = str(Path(__file__).parent / 'data' / 'dem_float32_deflate_pred3.tif')
    field = {'type': 'heightfield', 'filename': path, 'georeference': True,
             'nodata_fill': 'min'}
    to_world = mi.ScalarTransform4f().translate([0, 0, -0.2]).scale(1e-3)
    scene = scene_with(field)
    params = mi.traverse(scene)
    assert np.allclose(np.array(params['field.to_world'].matrix), np.eye(4))
    params['field.to_world'] = to_world
    params.update()
    loaded = scene_with({**field, 'to_world': to_world})
    updated_field, loaded_field = scene.shapes()[0], loaded.shapes()[0]
    np.testing.assert_allclose(updated_field.bbox().min, loaded_field.bbox().min, rtol=1e-6)
    np.testing.assert_allclose(updated_field.bbox().max, loaded_field.bbox().max, rtol=1e-6)
    box = loaded_field.bbox()
    x, y = np.meshgrid(np.linspace(box.min.x, box.max.x, 9)[1:-1],
                       np.linspace(box.min.y, box.max.y, 9)[1:-1])
    rays = mi.Ray3f(mi.Point3f(x.ravel(), y.ravel(), box.max.z + 1), mi.Vector3f(0, 0, -1))
    for each in (scene, loaded):
        si = each.shapes()[0].compute_surface_interaction(
            rays, each.shapes()[0].ray_intersect_preliminary(rays))
        assert (si.n.z.numpy() > 0).all()  # up, as the georeference promises


@pytest.mark.parametrize('size', [1e-12, 3e9])
def test_normals_stay_unit_vectors_at_any_scale_of_the_scene(size):
    # The tangents' own cross product under- or overflowed float32 (normals 0 or inf).
    scene = scene_with(heightfield(fbm(17, 17, seed=4), to_world=mi.ScalarTransform4f()
                                   .scale(size)))
    field = scene.shapes()[0]
    rays = mi.Ray3f(mi.Point3f(0.1 * size, 0.2 * size, 2 * size), mi.Vector3f(0, 0, -1))
    si = field.compute_surface_interaction(rays, field.ray_intersect_preliminary(rays))
    assert np.isfinite(si.t.numpy()).all()
    assert np.linalg.norm(si.n.numpy(), axis=0) == pytest.approx(1, abs=1e-6)


def test_a_placement_beyond_float32_is_refused():
    path = str(Path(__file__).parent / 'data' / 'dem_float32_deflate_pred3.tif')
    with pytest.raises(Exception, match="'to_world' .* beyond float32's range"):
        scene_with({'type': 'heightfield', 'filename': path, 'georeference': True,
                    'nodata_fill': 'min', 'to_world': mi.ScalarTransform4f().scale(1e36)})


def test_update_to_another_grid_size():
    scene = scene_with(heightfield(fbm(20, 20, seed=3)))
    params = mi.traverse(scene)
    params['field.data'] = tensor(fbm(33, 17, seed=4))
    params.update()
    (field,) = scene.shapes()
    assert (field.mipmap.rows, field.mipmap.cols) == (33, 17)


def test_only_new_heights_rebuild_the_mipmap():
    """An update of the scale or the placement alone re-derives the field's transforms from
    the mipmap it has (the scale still checked against its heights), one of its BSDF alone
    leaves the field as it is: each had rebuilt the mipmap from its heights."""
    heights = 100 * fbm(33, 40, seed=19)
    scene = scene_with(heightfield(heights))
    (field,) = scene.shapes()
    params = mi.traverse(scene)
    samples = field.mipmap.samples
    params['field.scale'] = 2.0
    params['field.to_world'] = mi.ScalarTransform4f().translate([1, 0, 0])
    params.update()
    assert field.mipmap.samples is samples
    assert list(field.bbox().max) == pytest.approx([2, 1, 2 * heights.max()])
    params['field.bsdf.reflectance.value'] = 0.25
    params.update()
    assert field.mipmap.samples is samples
    params['field.scale'] = 1e18
    with pytest.raises(ValueError, match="heights times 'scale' reach"):
        params.update()
    assert field.scale[0] == 2.0


def test_an_update_keeps_a_placement_read_in_float64():
    """Two tiles side by side far from the origin, placed in float64 (as a scene file's
    transforms are read; here ``mi.ScalarTransform4d``): an update of one tile's scale or
    heights to the same values leaves it where it was, and a new ``to_world`` is taken as
    given. Every update had rounded the placement to its float32 value (the one
    ``mi.traverse`` exposes): the right tile moved by 1.8e-3 and 8.4% of the rays landing
    within 8e-3 of the seam fell through the crack."""
    width, seam, cells = 194.425, 123456.7935, 16
    heights = 50 * fbm(cells + 1, 2 * cells + 1, seed=23)
    tiles = {name: {'type': 'heightfield', 'data': tensor(part),
                    'to_world': mi.ScalarTransform4d().translate([seam + side * width / 2, 0, 0])
                    .scale([width / 2, width / 2, 1])}
             for name, part, side in (('left', heights[:, :cells + 1], -1),
                                      ('right', heights[:, cells:], 1))}
    scene = load_dict({'type': 'scene', **tiles})
    rng = np.random.default_rng(5)
    count = 20000
    y = rng.uniform(-0.9, 0.9, count) * width / 2
    gy = (y / (width / 2) + 1) / 2 * cells
    row = np.minimum(gy.astype(int), cells - 1)
    z = heights[row, cells] + (gy - row) * (heights[row + 1, cells] - heights[row, cells])
    d = np.stack([np.ones(count), rng.uniform(-0.2, 0.2, count), -np.ones(count)])
    d /= np.linalg.norm(d, axis=0)
    target = np.stack([seam + rng.uniform(-8e-3, 8e-3, count), y, z])
    ray = mi.Ray3f(mi.Point3f((target - 30 * d).astype(np.float32)),
                   mi.Vector3f(d.astype(np.float32)))

    def hits():
        return SceneGeometry(scene).ray_intersect_preliminary(ray).t.numpy()
    loaded = hits()
    assert np.isfinite(loaded).all()  # watertight where both tiles are placed in float64
    params = mi.traverse(scene)
    params['right.scale'] = mi.Float(1.0)
    params.update()
    params['right.data'] = tensor(heights[:, cells:])
    params.update()
    assert np.array_equal(hits(), loaded)
    moved = mi.ScalarTransform4f().translate([0, 0, 1]) @ params['right.to_world']
    params['right.to_world'] = moved
    params.update()
    right, = (field for field in height_fields(scene) if field.id() == 'right')
    assert np.array_equal(np.array(right.object_to_world.matrix), np.array(moved.matrix))


def test_an_update_takes_heights_of_one_channel_as_the_load_does():
    # A one-channel mi.Bitmap's tensor is rows x cols x 1: the load took it, an update had
    # refused it as not 2-D.
    heights = fbm(21, 34, seed=20)
    bitmap = mi.TensorXf(mi.Bitmap(heights))
    assert bitmap.shape == (21, 34, 1)
    field = heightfield(fbm(9, 9, seed=21))
    params = mi.traverse(field)
    params['data'] = bitmap
    params.update()
    assert params['data'].shape == (21, 34)
    np.testing.assert_array_equal(params['data'].numpy(), heights)


@pytest.mark.parametrize('key, value, message', [
    ('field.data', np.full((5, 5), np.nan, np.float32), 'NaN or Inf'),
    ('field.data', np.zeros((1, 5), np.float32), 'at least 2x2'),
    ('field.scale', mi.Float(0.0), "'scale' must be finite and non-zero"),
    ('field.to_world', mi.ScalarTransform4f().translate([np.nan, 0, 0]), 'must be finite'),
])
def test_rejected_update_keeps_the_previous_field(key, value, message):
    heights = fbm(24, 24, seed=5)
    scene = scene_with(heightfield(heights))
    (field,) = scene.shapes()
    ray = camera_rays([1.5, -1.5, 1.2], [0, 0, 0], 64)
    before = field.trace(ray).t.numpy()
    params = mi.traverse(scene)
    params[key] = tensor(value) if isinstance(value, np.ndarray) else value
    with pytest.raises(Exception, match=message):
        params.update()
    np.testing.assert_array_equal(field.trace(ray).t.numpy(), before)
    np.testing.assert_array_equal(field.data.numpy(), heights)
    # The rolled-back parameters are still the objects `params` holds: updates go on.
    second = fbm(24, 24, seed=15)
    params['field.data'] = tensor(second)
    params['field.scale'] = mi.Float(2.0)
    params['field.to_world'] = mi.ScalarTransform4f().translate([5, 0, 0])
    params.update()
    np.testing.assert_array_equal(field.mipmap.heights.numpy(), second.ravel())
    assert field.scale[0] == 2.0
    box = field.bbox()
    assert (box.min.x, box.max.x, box.max.z) == (4, 6, pytest.approx(2 * second.max()))

@pytest.mark.parametrize('nodata_fill', ['error', 'nearest'])
def test_an_update_holding_the_fields_nodata_value_is_refused(nodata_fill):
    # An update is not filled: the load's nodata samples had become pits of -500.
    heights = fbm(24, 24, seed=5)
    holes = np.where(np.arange(24)[:, None] + np.arange(24) == 20, -500.0, heights)
    field = heightfield(heights if nodata_fill == 'error' else holes, nodata=-500.0,
                        nodata_fill=nodata_fill)
    before = field.mipmap.heights.numpy()
    params = mi.traverse(field)
    params['data'] = tensor(holes)
    with pytest.raises(ValueError, match=r"'data' holds 21 samples equal to the field's "
                                         r"'nodata' \(-500\); .* fill them first"):
        params.update()
    np.testing.assert_array_equal(field.mipmap.heights.numpy(), before)
    kept = heightfield(heights, nodata_fill='keep')  # heights as they are, -500 included
    params = mi.traverse(kept)
    params['data'] = tensor(holes)
    params.update()
    assert kept.mipmap.height_range[0] == -500


def test_the_field_keeps_one_copy_of_its_heights():
    """The mipmap holds the heights in tiles; 'data' is a row-major view of them that
    holds no memory until it is read, after the build and after every update."""
    first, second = fbm(45, 38, seed=16), fbm(45, 38, seed=17)
    scene = scene_with(heightfield(first))
    (field,) = scene.shapes()
    assert field.data.array.state == dr.VarState.Unevaluated
    params = mi.traverse(scene)
    np.testing.assert_array_equal(params['field.data'].numpy(), first)
    params['field.data'] = tensor(second)
    params.update()
    assert field.data.array.state == dr.VarState.Unevaluated
    assert params['field.data'] is field.data
    np.testing.assert_array_equal(params['field.data'].numpy(), second)
    np.testing.assert_array_equal(field.mipmap.level(0), np.maximum.reduce(
        [second[:-1, :-1], second[:-1, 1:], second[1:, :-1], second[1:, 1:]]))


def test_the_field_does_not_alias_the_array_it_was_built_from():
    """A valid float32 'data' is not copied before the build (the tiles are the copy):
    writing into the caller's tensor afterwards changes nothing in the field."""
    heights = fbm(33, 40, seed=18)
    data = tensor(heights.copy())  # a tensor made from a NumPy array may share its memory
    field = mi.load_dict({'type': 'heightfield', 'data': data})
    dr.scatter(data.array, mi.Float(7.0), mi.UInt32(np.arange(0, heights.size, 5)))
    dr.eval(data.array)
    assert data.numpy().max() == 7.0
    np.testing.assert_array_equal(field.mipmap.heights.numpy().reshape(heights.shape), heights)
    assert field.mipmap.height_range == (float(heights.min()), float(heights.max()))


def test_a_render_drops_the_copies_an_update_evaluated():
    """SceneParameters.update evaluates every parameter it holds: the field that was not
    updated then holds row-major heights, until the next render drops them; heights set
    but not yet applied by an update are kept."""
    heights = fbm(29, 31, seed=18)
    scene = mi.load_dict({'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 2},
                          'sensor': {'type': 'perspective',
                                     'film': {'type': 'hdrfilm', 'width': 8, 'height': 8}},
                          'still': heightfield(heights), 'moving': heightfield(heights)})
    still, moving = sorted(scene.shapes(), key=lambda shape: shape.id() != 'still')
    params = mi.traverse(scene)
    params['moving.data'] = tensor(heights * 2)
    params.update()
    assert still.data.array.state == dr.VarState.Evaluated
    params['moving.data'] = tensor(heights * 3)  # not applied yet
    mi.render(scene, spp=1)
    assert still.data.array.state == dr.VarState.Unevaluated
    assert moving.data.array.state == dr.VarState.Evaluated
    np.testing.assert_array_equal(params['still.data'].numpy(), heights)
    params.update()
    np.testing.assert_array_equal(moving.mipmap.heights.numpy(), 3 * heights.ravel())


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_minimum_bounds_speed_up_rays_below_and_change_nothing(leaf):
    heights = fbm(129, 129, seed=6, amplitude=0.4)
    rng = np.random.default_rng(7)
    # Rays starting under the surface, heading up and sideways (as refracted rays do).
    count = 20000
    origin = np.stack([rng.uniform(-0.9, 0.9, count), rng.uniform(-0.9, 0.9, count),
                       np.full(count, -0.05)], -1)
    direction = np.stack([rng.normal(size=count), rng.normal(size=count),
                          rng.uniform(0.05, 0.6, count)], -1)
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    ray = mi.Ray3f(o=mi.Point3f(origin.T.astype(np.float32)),
                   d=mi.Vector3f(direction.T.astype(np.float32)))
    field = heightfield(heights, leaf=leaf)
    bounded = field.trace(ray)
    minima = field.mipmap.minima  # the same kernel with minima that bound nothing
    field.mipmap.minima = dr.full(mi.Float, -np.inf, dr.width(minima))
    plain = field.trace(ray)
    field.mipmap.minima = minima
    # Same hits; distances differ only by rounding (the leaf starts from another point).
    np.testing.assert_array_equal(np.isfinite(plain.t.numpy()), np.isfinite(bounded.t.numpy()))
    hit = np.isfinite(plain.t.numpy())
    np.testing.assert_allclose(bounded.t.numpy()[hit], plain.t.numpy()[hit], rtol=1e-5)
    assert bounded.iterations.numpy().mean() < 0.5 * plain.iterations.numpy().mean()
    assert not bounded.exhausted.numpy().any()
    # Reflective rays from above are unaffected.
    above = camera_rays([1.5, -1.5, 1.2], [0, 0, 0], 64)
    np.testing.assert_array_equal(heightfield(heights, leaf=leaf).trace(above).t.numpy(),
                                  field.trace(above).t.numpy())


def interaction(field, ray):
    return field.compute_surface_interaction(ray, field.ray_intersect_preliminary(ray))


def test_smooth_normals_are_continuous_and_exact_on_planes():
    rng = np.random.default_rng(8)
    gy, gx = np.mgrid[0:12, 0:15]
    plane = (0.03 * gx - 0.02 * gy).astype(np.float32)
    ray = random_rays(rng, plane, 1.0, mi.ScalarTransform4f(), 5000)
    smooth = interaction(heightfield(plane, normals='smooth'), ray)
    flat = interaction(heightfield(plane, normals='flat'), ray)
    hit = np.isfinite(smooth.t.numpy())
    assert hit.mean() > 0.2
    np.testing.assert_allclose(np.array(smooth.sh_frame.n).T[hit], np.array(flat.n).T[hit],
                               atol=1e-5)
    # On curved terrain: unit length, close to the geometric normal, no jump at cell edges.
    heights = fbm(30, 30, seed=9, amplitude=0.2)
    field = heightfield(heights, normals='smooth')
    ray = random_rays(rng, heights, 1.0, mi.ScalarTransform4f(), 20000)
    si = interaction(field, ray)
    hit = np.isfinite(si.t.numpy())
    n_shading = np.array(si.sh_frame.n).T[hit]
    np.testing.assert_allclose(np.linalg.norm(n_shading, axis=1), 1, atol=1e-5)
    assert (np.sum(n_shading * np.array(si.n).T[hit], axis=1) > 0.5).all()
    from mi_heightfield.surface import smooth_normal
    ix, iy = mi.UInt32(np.arange(3, 20)), mi.UInt32(np.full(17, 11))
    v = mi.Float(rng.uniform(0, 1, 17))
    left = smooth_normal(field.mipmap, 1.0, ix, iy, mi.Float(1.0), v)
    right = smooth_normal(field.mipmap, 1.0, ix + 1, iy, mi.Float(0.0), v)
    np.testing.assert_allclose(np.array(left), np.array(right), atol=1e-6)


def test_flip_normals_and_mirroring_transform():
    heights = fbm(16, 16, seed=10)
    ray = camera_rays([1.2, -1.2, 1.5], [0, 0, 0], 64)
    up = interaction(heightfield(heights), ray)
    down = interaction(heightfield(heights, flip_normals=True), ray)
    hit = np.isfinite(up.t.numpy())
    np.testing.assert_allclose(np.array(down.n).T[hit], -np.array(up.n).T[hit], atol=1e-6)
    np.testing.assert_allclose(np.array(down.sh_frame.n).T[hit],
                               -np.array(up.sh_frame.n).T[hit], atol=1e-6)
    assert (np.array(up.n)[2][hit] > 0).all()
    mirrored = interaction(heightfield(heights, to_world=mi.ScalarTransform4f().scale([-1, 1, 1])),
                           ray)
    both = np.isfinite(mirrored.t.numpy())
    dots = np.sum(np.array(mirrored.n) * np.array(mirrored.sh_frame.n), axis=0)[both]
    assert (dots > 0.5).all()


def test_surface_area_matches_the_mesh():
    heights = fbm(21, 34, seed=11)
    to_world = mi.ScalarTransform4f().rotate([1, 0, 0], 30).scale([2, 1, 3])
    field = heightfield(heights, scale=0.7, to_world=to_world)
    mesh = tessellate(heights, 0.7, to_world)
    assert field.surface_area() == pytest.approx(mesh.surface_area(), rel=1e-5)
    assert dr.width(field.data.array) == heights.size


@pytest.mark.parametrize('packed', [False, True])
def test_animated_field_reuses_the_render_kernel(packed, monkeypatch):
    """Re-rendering after each height update launches the kernels of the frame before (an
    animation loop), also when hf_path packs its paths (10 to 17 of them survive here, from
    frame to frame: never one, whose wavefront is widened by a small kernel of its own, see
    ``compaction.alive_lanes``). By their hashes: a kernel that an earlier process compiled
    comes from Dr.Jit's cache on disk, a cache hit, though this render compiled it anew."""
    from mi_heightfield.integrators.hf_path import HeightFieldPathIntegrator
    from mi_heightfield.loading import load_dict
    if packed:
        monkeypatch.setattr(HeightFieldPathIntegrator, 'PACK_FROM', 1)
    waves = [fbm(48, 48, seed=20 + frame, amplitude=0.1) for frame in range(3)]
    scene = load_dict({
        'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 3},
        'sensor': {'type': 'perspective', 'film': {'type': 'hdrfilm', 'width': 48, 'height': 32},
                   'to_world': mi.ScalarTransform4f().look_at(origin=[1.5, -1.5, 1.2],
                                                               target=[0, 0, 0], up=[0, 0, 1])},
        'sun': {'type': 'directional', 'direction': [-0.4, 0.5, -0.7]},
        'water': heightfield(waves[0])})
    params = mi.traverse(scene)
    images, launched = [], []

    def render():
        images.append(np.array(mi.render(scene, spp=2)))
    for heights in waves:
        params['water.data'] = tensor(heights)
        params.update()
        launched.append(launched_kernels(render))
    assert launched[0] and launched[1] == launched[0] and launched[2] == launched[0]
    assert np.abs(images[1] - images[2]).mean() > 1e-4


def test_tensor_refuses_heights_beyond_float32():
    # They had become inf silently, then reported as voids or filled.
    with pytest.raises(ValueError, match=r"tensor: 1 heights \(e.g. 1e\+39\) lie beyond "
                                         r"float32's range"):
        tensor(np.array([[1e39, 1.0], [2.0, 3.0]]))
    assert np.isinf(np.array(tensor(np.array([[np.inf, 1.0], [2.0, 3.0]])))).sum() == 1


@pytest.mark.parametrize('integrator', [{'type': 'hf_path', 'max_depth': 3},
                                        {'type': 'hf_aov', 'aovs': 'nn:sh_normal,uv:uv'}])
def test_a_field_of_another_size_renders_with_the_same_kernels(integrator):
    # The surface interaction's grid sizes had been literals: a kernel per size.
    from mi_heightfield.loading import load_dict
    scene = load_dict({
        'type': 'scene', 'integrator': integrator,
        'sensor': {'type': 'perspective', 'film': {'type': 'hdrfilm', 'width': 48, 'height': 32},
                   'to_world': mi.ScalarTransform4f().look_at(origin=[1.5, -1.5, 1.2],
                                                               target=[0, 0, 0], up=[0, 0, 1])},
        'sun': {'type': 'directional', 'direction': [-0.4, 0.5, -0.7]},
        'water': heightfield(fbm(48, 48, seed=20, amplitude=0.1))})
    params = mi.traverse(scene)
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        launched = []
        for shape in [(48, 48), (37, 52), (129, 65)]:
            params['water.data'] = tensor(fbm(*shape, seed=3, amplitude=0.1))
            params.update()
            dr.kernel_history_clear()
            dr.eval(mi.render(scene, spp=2))
            launched.append(sorted(kernel['hash'] for kernel in dr.kernel_history()
                                   if kernel['type'] == dr.KernelType.JIT))
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert launched[0] and launched[1] == launched[0] and launched[2] == launched[0]


def test_level_of_detail_traces_an_updated_field_with_the_same_kernel():
    # The cell's width and the height unit it compares nodes with had been literals: with
    # a lod_angle every update of the scale, the placement or the size compiled anew.
    field = heightfield(fbm(33, 33, seed=6), lod_angle=0.01)
    params = mi.traverse(field)
    ray = camera_rays([1.5, -1.5, 1.2], [0, 0, 0], 16)
    before = launched_kernels(lambda: dr.eval(field.trace(ray).t))
    params['data'] = tensor(fbm(41, 29, seed=7))
    params['scale'] = 0.5
    params['to_world'] = mi.ScalarTransform4f().scale([2, 1, 1])
    params.update()
    assert before and launched_kernels(lambda: dr.eval(field.trace(ray).t)) == before




def _ridge_scene(scale):
    """A flat field with a ridge at x = 0.75 of its half-width, scaled ``scale`` times,
    seen from above around its centre, under a sun 18 degrees up beyond the ridge (whose
    shadow covers the centre) and a dim sky."""
    from mi_heightfield import load_dict
    heights = np.zeros((33, 33), np.float32)
    heights[:, 28] = 1.0
    return load_dict({
        'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 2},
        'sensor': {'type': 'orthographic',
                   'to_world': mi.ScalarTransform4f().look_at(origin=[0, 0, 300], target=[0, 0, 0],
                                                              up=[0, 1, 0])
                   @ mi.ScalarTransform4f().scale([20, 20, 1]),
                   'film': {'type': 'hdrfilm', 'width': 16, 'height': 16,
                            'rfilter': {'type': 'box'}}},
        'sun': {'type': 'directional', 'direction': [-0.9, 0.0, -0.3], 'irradiance': 3.0},
        'sky': {'type': 'constant', 'radiance': 0.1},
        'field': {'type': 'heightfield', 'data': tensor(heights), 'leaf': 'triangles',
                  'to_world': mi.ScalarTransform4f().scale(scale)}})


def test_shadow_rays_towards_infinite_emitters_leave_a_field_grown_by_an_update():
    # Mitsuba's directional light keeps the bounds of the load, and its environment those
    # of the update before the last: the shadow rays from the centre of a field scaled
    # 150x by an update had ended 3.0 units away, short of the ridge 112 units off that
    # shades it (the image 4.7x as bright as the same field loaded at that scale).
    loaded, grown = _ridge_scene(150.0), _ridge_scene(1.0)
    params = mi.traverse(grown)
    params['field.to_world'] = mi.ScalarTransform4f().scale(150.0)
    params.update()
    expected = np.array(mi.render(loaded, spp=16, seed=1))
    assert expected.mean() < 0.06  # the centre lies in the ridge's shadow
    np.testing.assert_allclose(np.array(mi.render(grown, spp=16, seed=1)), expected,
                               rtol=1e-6, atol=1e-7)
    # Shrunk again: the longer rays of the stale sphere leave the scene all the same.
    params['field.to_world'] = mi.ScalarTransform4f().scale(1.0)
    params.update()
    np.testing.assert_allclose(np.array(mi.render(grown, spp=16, seed=1)),
                               np.array(mi.render(_ridge_scene(1.0), spp=16, seed=1)),
                               rtol=1e-6, atol=1e-7)


def test_updates_within_the_scenes_bounds_leave_them_and_embrees_bvh_alone():
    """Mitsuba rebuilds Embree's BVH over every mesh of the scene when a shape's bounds
    change; bounds kept while they hold the field (and are not much larger) spare an
    animated field that rebuild on each update (0.26-0.56 s beside 524,288 triangles)."""
    waves = [0.1 + 0.05 * fbm(33, 33, seed=seed) for seed in range(4)]
    scene = mi.load_dict({'type': 'scene', 'ball': {'type': 'sphere', 'radius': 0.2},
                          'field': heightfield(waves[0])})
    field = next(shape for shape in scene.shapes() if shape.id() == 'field')
    params = mi.traverse(scene)

    def triangle():  # the bounds' triangle: its values, and the variable holding them
        buffer = field.vertex_positions_buffer()
        return buffer.numpy().copy(), buffer.index

    def check_bounds():
        exact, held = field.exact_bbox(), field.bbox()
        assert held.contains(exact) and scene.bbox().contains(exact)
        return exact

    loaded, _ = triangle()
    assert np.allclose(loaded.reshape(3, 3)[[0, 1]], [list(check_bounds().min),
                                                      list(check_bounds().max)])
    crests = []
    for heights in waves[1:]:
        params['field.data'] = tensor(heights)
        params.update()
        crests.append(check_bounds().max.z)
    # The crests rose above the load's and fell: the bounds grew to their envelope, once
    # per new crest, and stayed.
    envelope = max(crests + [float(waves[0].max())])
    assert field.bbox().max.z == pytest.approx(envelope)
    held = triangle()
    params['field.data'] = tensor(waves[0])  # within the envelope: nothing changes
    params.update()
    assert triangle()[1] == held[1]  # not set again: the scene rebuilt nothing
    assert field.bbox().max.z == pytest.approx(envelope)
    # Bounds that would be far larger than the field are its own box again.
    params['field.data'] = tensor(100 * waves[1])
    params.update()
    params['field.data'] = tensor(waves[2])
    params.update()
    np.testing.assert_allclose(list(field.bbox().max), list(field.exact_bbox().max))
    # The hits are the field's own, whatever the bounds (against a freshly loaded field).
    ray = camera_rays([1.5, -1.5, 1.2], [0, 0, 0], 64)
    fresh = scene_with(heightfield(waves[2])).shapes()[0]
    np.testing.assert_array_equal(field.trace(ray).t.numpy(), fresh.trace(ray).t.numpy())
