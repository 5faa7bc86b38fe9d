"""Gradients with respect to a field's heights and scale: of the hit's geometry against
finite differences, of rendered images against the tessellated mesh's and against finite
differences of the render itself."""

import numpy as np
import pytest
import drjit as dr

import mitsuba as mi
from mi_heightfield import tensor
from mi_heightfield.loading import load_dict
from mi_heightfield.shape import HeightFieldError
from mi_heightfield.terrain import fbm
from mi_heightfield.tessellate import tessellate

from conftest import heightfield, image_gradient, weighted_sum

#: Keep the gradients of outputs that other outputs derive from (``p`` from ``uv``).
KEEP_INTERIOR = dr.ADFlag.ClearEdges
DIFFUSE = {'type': 'diffuse', 'reflectance': {'type': 'rgb', 'value': [0.5, 0.5, 0.5]}}


def _rays(count, seed):
    """Rays from above towards random points of the field, tilted up to about 30 degrees."""
    rng = np.random.default_rng(seed)
    target = np.column_stack([rng.uniform(-0.8, 0.8, (count, 2)), np.zeros(count)])
    origin = target + np.column_stack([rng.uniform(-1.5, 1.5, (count, 2)), np.full(count, 3)])
    direction = target - origin
    return mi.Ray3f(mi.Point3f(*origin.T.astype(np.float32)),
                    mi.Vector3f(*(direction / np.linalg.norm(direction, axis=1)[:, None])
                                .T.astype(np.float32)))


def _geometry(field, ray):
    """The hit's ``t``, ``p``, geometric and shading normals and ``uv`` as one flat list."""
    si = field.compute_surface_interaction(ray, field.ray_intersect_preliminary(ray))
    return [si.t, *si.p, *si.n, *si.sh_frame.n, *si.uv]


def _away_from_edges(field, ray, margin):
    """Lanes whose hit lies ``margin`` inside its cell and away from the triangles'
    diagonal: a small change of the heights keeps them in the same triangle."""
    pi = field.ray_intersect_preliminary(ray)
    u, v = pi.prim_uv.x.numpy(), pi.prim_uv.y.numpy()
    return (np.isfinite(pi.t.numpy()) & (np.minimum(u, v) > margin)
            & (np.maximum(u, v) < 1 - margin) & (np.abs(u - v) > margin))


@pytest.mark.parametrize('leaf, normals', [('bilinear', 'smooth'), ('bilinear', 'flat'),
                                           ('triangles', 'flat'), ('triangles', 'smooth')])
def test_hit_geometry_follows_the_heights_as_finite_differences_say(leaf, normals):
    heights = fbm(17, 13, seed=4, amplitude=0.4)
    direction = np.random.default_rng(5).normal(size=heights.shape).astype(np.float32)
    ray = _rays(256, seed=6)
    field = heightfield(heights, leaf=leaf, normals=normals)
    keep = _away_from_edges(field, ray, 0.02)
    assert keep.mean() > 0.7
    params = mi.traverse(field)
    dr.enable_grad(params['data'])
    params.update()
    outputs = _geometry(field, ray)
    dr.set_grad(params['data'], tensor(direction))
    derivatives = [value.numpy() for value in dr.forward_to(*outputs, flags=KEEP_INTERIOR)]
    step = 1e-3

    def shifted(sign):
        moved = heightfield(heights + sign * step * direction, leaf=leaf, normals=normals)
        return [value.numpy() for value in _geometry(moved, ray)]
    finite = [(a - b) / (2 * step) for a, b in zip(shifted(1), shifted(-1))]
    for name, ad, fd in zip(['t', 'px', 'py', 'pz', 'nx', 'ny', 'nz', 'sx', 'sy', 'sz', 'u',
                             'v'], derivatives, finite):
        scale = np.abs(fd[keep]).max()
        assert scale > 1e-3 or name in ('u', 'v', 'px', 'py')  # the derivatives are there
        np.testing.assert_allclose(ad[keep], fd[keep], atol=2e-3 * max(scale, 1) + 1e-3,
                                   err_msg=name)


def test_hit_follows_the_scale_and_the_ray_as_finite_differences_say():
    heights = fbm(17, 17, seed=7, amplitude=0.4)
    ray = _rays(256, seed=8)
    field = heightfield(heights, scale=1.5)
    keep = _away_from_edges(field, ray, 0.02)
    params = mi.traverse(field)
    dr.enable_grad(params['scale'])
    params.update()
    outputs = _geometry(field, ray)
    dr.forward_from(params['scale'], flags=KEEP_INTERIOR)
    ad = [dr.grad(value).numpy() for value in outputs]
    step = 1e-3
    up, down = ([value.numpy() for value in _geometry(heightfield(heights, scale=1.5 + s), ray)]
                for s in (step, -step))
    for derivative, a, b in zip(ad, up, down):
        np.testing.assert_allclose(derivative[keep], ((a - b) / (2 * step))[keep], atol=5e-3)
    assert np.abs(ad[3][keep]).max() > 0.05  # the hit's height moves with the scale

    # A ray whose origin moves (a bounce from a moving surface point) carries its hit along.
    field = heightfield(heights)
    keep = _away_from_edges(field, ray, 0.02)
    moving = mi.Ray3f(ray)
    dr.enable_grad(moving.o)
    outputs = _geometry(field, moving)
    dr.set_grad(moving.o, mi.Vector3f(0.3, -0.2, 0.1))
    ad = [value.numpy() for value in dr.forward_to(*outputs, flags=KEEP_INTERIOR)]
    shift = mi.Vector3f(0.3, -0.2, 0.1) * step
    up, down = ([value.numpy() for value in _geometry(field, mi.Ray3f(ray.o + s, ray.d))]
                for s in (shift, -shift))
    for derivative, a, b in zip(ad, up, down):
        np.testing.assert_allclose(derivative[keep], ((a - b) / (2 * step))[keep], atol=5e-3)


@pytest.mark.parametrize('leaf', ['bilinear', 'triangles'])
def test_hits_a_rounding_outside_their_cell_slide_along_the_ray(leaf):
    # The traversal puts some hits up to 2e-5 outside their cell's (u, v) square; clamped
    # with their derivative, those points had stood still while their t moved (dp off by
    # up to 5.7, where every other hit's dp is d dt to 2e-5).
    heights = fbm(65, 65, seed=4, amplitude=0.3)
    rng = np.random.default_rng(1)
    count = 1 << 18
    target = np.column_stack([rng.uniform(-0.9, 0.9, (count, 2)), np.zeros(count)])
    origin = target + np.column_stack([rng.uniform(-3, 3, (count, 2)), np.full(count, 0.8)])
    direction = target - origin
    direction /= np.linalg.norm(direction, axis=1)[:, None]
    ray = mi.Ray3f(mi.Point3f(*origin.T.astype(np.float32)),
                   mi.Vector3f(*direction.T.astype(np.float32)))
    field = heightfield(heights, leaf=leaf)
    pi = field.ray_intersect_preliminary(ray)
    u, v = pi.prim_uv.x.numpy(), pi.prim_uv.y.numpy()
    hit = np.isfinite(pi.t.numpy())
    outside = hit & ((np.minimum(u, v) < 0) | (np.maximum(u, v) > 1))
    assert outside.sum() >= 5
    params = mi.traverse(field)
    dr.enable_grad(params['data'])
    params.update()
    si = field.compute_surface_interaction(ray, pi)
    dr.set_grad(params['data'], tensor(rng.normal(size=heights.shape).astype(np.float32)))
    dt, *dp = [value.numpy() for value in dr.forward_to(si.t, *si.p, flags=KEEP_INTERIOR)]
    for axis in range(3):
        np.testing.assert_allclose(dp[axis][hit], (direction[:, axis] * dt)[hit], atol=1e-4)


#: A sun 27 degrees up (the fields cast shadows), and one 58 degrees up (they cast none).
LOW_SUN, HIGH_SUN = [-1, 0.5, -0.6], [-0.5, 0.3, -0.8]
#: A camera looking straight down on the field (no silhouettes).
TOP_VIEW = {'type': 'orthographic',
            'to_world': mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0],
                                                       up=[0, 1, 0])}


def _sunlit_scene(shape, integrator='hf_path', film=32, camera=None, sun=LOW_SUN,
                  max_depth=3, sky=True, rfilter='box', medium=None, others=None):
    """``shape`` under a sun and (with ``sky``) a dim sky, seen obliquely (or through
    ``camera``, in ``medium``, a medium's dictionary, where given), with the objects of the
    dictionary ``others``."""
    sensor = camera or {
        'type': 'perspective',
        'to_world': mi.ScalarTransform4f().look_at(origin=[0, -3, 3], target=[0, 0, 0],
                                                   up=[0, 0, 1])}
    sensor = {**sensor, 'film': {'type': 'hdrfilm', 'width': film, 'height': film,
                                 'rfilter': {'type': rfilter}},
              **({'medium': medium} if medium else {})}
    return load_dict({'type': 'scene',
                      'integrator': {'type': integrator, 'max_depth': max_depth},
                      'sensor': sensor,
                      'sun': {'type': 'directional', 'direction': sun, 'irradiance': 3.0},
                      **({'sky': {'type': 'constant', 'radiance': 0.2}} if sky else {}),
                      'field': shape, **(others or {})})


#: Fog around the camera (hf_volpath's loop through media: free flights, phase functions).
FOG = {'type': 'homogeneous', 'sigma_t': 0.4, 'albedo': 0.8}


@pytest.mark.parametrize('integrator, medium', [('hf_path', None), ('hf_volpath', FOG)])
def test_render_gradients_of_the_heights_and_scale_are_the_tessellated_meshes(integrator,
                                                                              medium):
    # The same triangles, flat normals: the field's hit points and normals move with its
    # heights as Mitsuba's mesh's move with its vertices (both attached to the ray).
    heights = fbm(17, 17, seed=4, amplitude=0.3)
    scale = 0.8
    field = heightfield(heights, scale=scale, leaf='triangles', normals='flat', bsdf=DIFFUSE)
    mesh = tessellate(heights, scale, bsdf=mi.load_dict(DIFFUSE))
    field_gradient = image_gradient(
        _sunlit_scene(field, integrator, sun=HIGH_SUN, medium=medium), 'field.data').ravel()
    vertices = image_gradient(_sunlit_scene(mesh, integrator, sun=HIGH_SUN, medium=medium),
                              'field.vertex_positions')
    mesh_gradient = vertices.reshape(-1, 3)[:, 2] * scale  # z = scale * h
    assert np.count_nonzero(mesh_gradient) > 0.8 * heights.size
    # Equal but where a sample's rays differ (one pixel of 1,024 at this seed, 0.55
    # against 0.51 in the primal render too: a ray along an edge, which the float64 leaf
    # and Embree's float32 test may decide differently), which moves the gradients of
    # three vertices.
    close = np.abs(field_gradient - mesh_gradient) <= 1e-4 * np.abs(mesh_gradient).max()
    assert close.mean() > 0.98
    assert (np.linalg.norm(field_gradient - mesh_gradient)
            < 0.03 * np.linalg.norm(mesh_gradient))
    field_scale = image_gradient(
        _sunlit_scene(field, integrator, sun=HIGH_SUN, medium=medium), 'field.scale')
    mesh_scale = np.dot(vertices.reshape(-1, 3)[:, 2], heights.ravel())  # dz/dscale = h
    np.testing.assert_allclose(field_scale, mesh_scale, rtol=3e-3)


def test_render_gradient_of_smooth_bilinear_heights_matches_finite_differences():
    # A smooth surface seen from straight above (no silhouettes) and lit by a sun high up
    # (no shadows; a sky would cast soft ones): the image is a smooth function of the
    # heights, and the derivative along a random direction of the heights is the finite
    # difference of renders with the seed mi.render gives its differential phase. Direct
    # light only: a differentiated bounce ray is detached (as in Mitsuba's path), so
    # beyond it the gradient is not the derivative of the estimate itself.
    heights = fbm(17, 17, seed=4, amplitude=0.05)
    direction = np.random.default_rng(9).normal(size=heights.shape).astype(np.float32)
    top = {**TOP_VIEW, 'to_world': TOP_VIEW['to_world'] @ mi.ScalarTransform4f().scale(0.9)}
    scene = _sunlit_scene(heightfield(heights, bsdf=DIFFUSE), film=24, camera=top,
                          sun=HIGH_SUN, sky=False, max_depth=2)
    gradient = image_gradient(scene, 'field.data', spp=4, seed=3)
    seed = mi.sample_tea_32(3, 1)[0]
    params = mi.traverse(scene)
    step = 1e-3

    def loss(sign):
        params['field.data'] = tensor(heights + sign * step * direction)
        params.update()
        return weighted_sum(mi.render(scene, spp=4, seed=seed)).numpy().item()
    finite = (loss(1) - loss(-1)) / (2 * step)
    assert abs(finite) > 1
    np.testing.assert_allclose(np.sum(gradient * direction), finite, rtol=5e-3)


def test_tracked_heights_update_the_field_and_stay_tracked_through_renders():
    first, second = fbm(17, 17, seed=1), fbm(17, 17, seed=2, amplitude=0.5)
    scene = _sunlit_scene(heightfield(first, bsdf=DIFFUSE), film=16)
    params = mi.traverse(scene)
    new = tensor(second)
    dr.enable_grad(new)
    params['field.data'] = new
    params.update()
    field = scene.shapes()[0]
    assert field.mipmap.height_range == pytest.approx((second.min(), second.max()))
    image = mi.render(scene, spp=4, seed=0)  # a primal render: gradients suspended
    assert dr.grad_enabled(params['field.data'])  # the render kept the caller's heights
    reference = _sunlit_scene(heightfield(second, bsdf=DIFFUSE), film=16)
    np.testing.assert_array_equal(image.numpy(), mi.render(reference, spp=4, seed=0).numpy())
    dr.backward(weighted_sum(mi.render(scene, params, spp=4, seed=0)))
    assert np.count_nonzero(np.array(dr.grad(params['field.data']))) > 0.5 * second.size


def test_gradient_descent_on_the_heights_recovers_a_field_from_its_image():
    # Detail missing from a smoothed field, recovered from a render of the true one.
    truth = fbm(17, 17, seed=11, amplitude=0.3)
    smooth = fbm(17, 17, seed=11, amplitude=0.3, roughness=3.5)
    def scene_of(heights):
        return _sunlit_scene(heightfield(heights, bsdf=DIFFUSE), camera=TOP_VIEW,
                             sun=HIGH_SUN, max_depth=2, sky=False)
    target = mi.render(scene_of(truth), spp=16, seed=0)
    scene = scene_of(smooth)
    params = mi.traverse(scene)
    optimizer = mi.ad.Adam(lr=0.01)
    optimizer['field.data'] = params['field.data']
    params.update(optimizer)
    losses = []
    for iteration in range(12):
        image = mi.render(scene, params, spp=4, seed=iteration + 1)
        loss = dr.mean(dr.square(image - target), axis=None)
        dr.backward(loss)
        optimizer.step()
        params.update(optimizer)
        losses.append(loss.numpy().item())
    assert losses[-1] < 0.25 * losses[0]
    recovered = params['field.data'].numpy()
    assert (np.abs(recovered - truth)[2:-2, 2:-2].mean()
            < 0.7 * np.abs(smooth - truth)[2:-2, 2:-2].mean())


def test_gradients_of_the_bsdf_are_the_tessellated_meshes():
    heights = fbm(17, 17, seed=4, amplitude=0.2)
    field = heightfield(heights, leaf='triangles', normals='flat', bsdf=DIFFUSE)
    mesh = tessellate(heights, bsdf=mi.load_dict(DIFFUSE))
    key = 'field.bsdf.reflectance.value'
    gradient = image_gradient(_sunlit_scene(field, film=16), key, spp=4)
    assert (gradient > 0).all()
    np.testing.assert_allclose(
        gradient, image_gradient(_sunlit_scene(mesh, film=16), key, spp=4), rtol=1e-4)


def test_a_scene_for_mitsubas_prb_renders_and_differentiates_as_prb_on_the_mesh():
    # Mitsuba's prb cannot see a field; the scene is loaded with hf_path instead, whose
    # image and gradients with the same samples are prb's (and path's) on the mesh.
    heights = fbm(17, 17, seed=4, amplitude=0.2)
    field = heightfield(heights, leaf='triangles', normals='flat', bsdf=DIFFUSE)
    mesh = tessellate(heights, bsdf=mi.load_dict(DIFFUSE))
    ours, theirs = _sunlit_scene(field, 'prb', film=16), _sunlit_scene(mesh, 'prb', film=16)
    assert type(ours.integrator()).__name__ == 'HeightFieldPathIntegrator'
    assert type(theirs.integrator()).__name__ == 'PRBIntegrator'
    np.testing.assert_allclose(np.array(mi.render(ours, spp=4)),
                               np.array(mi.render(theirs, spp=4)), atol=1e-5)
    key = 'field.bsdf.reflectance.value'
    gradient = image_gradient(ours, key, spp=4)
    assert (gradient > 0).all()
    np.testing.assert_allclose(gradient, image_gradient(theirs, key, spp=4), rtol=1e-4)


def test_lanes_without_a_hit_keep_finite_values_and_gradients():
    field = heightfield(fbm(9, 9, seed=1))
    params = mi.traverse(field)
    dr.enable_grad(params['data'])
    params.update()
    ray = mi.Ray3f(mi.Point3f([0.1, 5], [0.1, 5], [3, 3]), mi.Vector3f([0, 0], [0, 0], [-1, 1]))
    si = field.compute_surface_interaction(ray, field.ray_intersect_preliminary(ray))
    assert np.isinf(si.t.numpy()[1]) and np.isfinite(si.t.numpy()[0])
    assert np.isfinite(si.uv.numpy()).all() and np.isfinite(si.p.numpy()).all()
    dr.backward(dr.sum(si.p.z + si.uv.x + si.n.x))
    gradient = np.array(dr.grad(params['data']))
    assert np.isfinite(gradient).all() and np.count_nonzero(gradient) == 4  # the hit cell's


@pytest.mark.parametrize('key, value', [
    ('data', tensor(np.full((17, 17), np.nan, np.float32))),
    ('scale', mi.Float(0.0)),
    ('to_world', mi.ScalarTransform4f().scale([1, 0, 1])),
])
def test_a_refused_update_keeps_the_tracked_heights_and_scale(key, value):
    # An optimizer's bad step (NaN heights, say) is refused and rolled back: the heights
    # and the scale go on being differentiated (the rollback had made them the mipmap's
    # detached values, so later renders gave their gradients zero without a word).
    heights = fbm(17, 17, seed=4, amplitude=0.4)
    field = heightfield(heights)
    params = mi.traverse(field)
    dr.enable_grad(params['data'], params['scale'])
    params.update()
    tracked = params['data'].array.index_ad, params['scale'].index_ad
    params[key] = value
    with pytest.raises(HeightFieldError):
        params.update()
    assert (params['data'].array.index_ad, params['scale'].index_ad) == tracked
    np.testing.assert_array_equal(params['data'].numpy(), heights)
    ray = _rays(64, seed=6)
    si = field.compute_surface_interaction(ray, field.ray_intersect_preliminary(ray))
    dr.backward(dr.sum(dr.select(si.is_valid(), si.p.z, 0)))
    assert np.count_nonzero(dr.grad(params['data']).numpy()) > 0
    assert dr.grad(params['scale'])[0] != 0


def _gradient_and_forward(scene, direction, spp):
    """The heights' gradient of the weighted image sum, and the same loss's derivative
    along ``direction`` by forward mode (``mi.render``'s differential phase, seed 1)."""
    params = mi.traverse(scene)
    dr.enable_grad(params['field.data'])
    params.update()
    dr.backward(weighted_sum(mi.render(scene, params, spp=spp, seed=1)))
    gradient = np.array(dr.grad(params['field.data']))
    dr.set_grad(params['field.data'], tensor(direction))
    image = mi.render(scene, params, spp=spp, seed=1)
    dr.forward_to(image)
    weights = weighted_sum(dr.grad(image)).numpy().item()
    return gradient, weights


@pytest.mark.parametrize('rfilter', ['box', 'gaussian'])
def test_large_renders_are_differentiated_a_pass_at_a_time(monkeypatch, rfilter):
    # Naive AD keeps every sample's graph: a pass at a time bounds its memory. The passes
    # are the wavefronts of one sampler, so their gradients add up to those of one graph
    # of the render in passes of as many spp, forward mode as backward; with a Gaussian
    # filter too, whose pixels weigh each pass by its samples' filter weights (the mean
    # of the passes' gradients had differed by 5.5% there).
    from mi_heightfield.integrators import render as render_loop
    heights = fbm(17, 17, seed=4, amplitude=0.3)
    direction = np.random.default_rng(3).normal(size=heights.shape).astype(np.float32)
    def scene():  # a new one for each gradient: gradients accumulate in a parameter
        return _sunlit_scene(heightfield(heights, bsdf=DIFFUSE), film=16, sun=HIGH_SUN,
                             rfilter=rfilter)
    seed = mi.sample_tea_32(1, 1)[0]  # the differential phase's
    single = scene()
    params = mi.traverse(single)
    dr.enable_grad(params['field.data'])
    params.update()
    with dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, False):  # as Mitsuba's
        image = render_loop.render(single.integrator(), single, seed=seed, spp=8,
                                   samples_per_pass=4)
        dr.backward(weighted_sum(image))
    reference = np.array(dr.grad(params['field.data']))
    monkeypatch.setattr(render_loop, 'GRADIENT_WAVEFRONT', 16 * 16 * 4)
    passes = scene()
    assert len(list(render_loop.differentiated_passes(passes.integrator(), passes, 0, 0,
                                                      8))) == 2
    gradient, forward = _gradient_and_forward(passes, direction, spp=8)
    np.testing.assert_allclose(gradient, reference, rtol=1e-5,
                               atol=1e-6 * np.abs(gradient).max())
    np.testing.assert_allclose(forward, np.sum(gradient * direction), rtol=1e-4)


def test_forward_mode_in_passes_follows_heights_computed_from_other_variables(monkeypatch):
    # Heights computed from the optimized variables (here base + offset) are interior
    # variables of the AD graph: forward mode had cleared their derivative after the first
    # pass, so the others' added nothing (5.56 instead of 18.85 in two passes).
    from mi_heightfield.integrators import render as render_loop
    heights = fbm(17, 17, seed=4, amplitude=0.3)
    direction = np.random.default_rng(3).normal(size=heights.shape).astype(np.float32)
    monkeypatch.setattr(render_loop, 'GRADIENT_WAVEFRONT', 16 * 16 * 4)
    scene = _sunlit_scene(heightfield(heights, bsdf=DIFFUSE), film=16, sun=HIGH_SUN)
    params = mi.traverse(scene)
    offset = dr.zeros(mi.TensorXf, heights.shape)
    dr.enable_grad(offset)

    def render():  # a traversal consumes the graph from the offset to the heights
        params['field.data'] = mi.TensorXf(heights) + offset
        params.update()
        return mi.render(scene, params, spp=8, seed=1)
    dr.backward(weighted_sum(render()))
    gradient = np.array(dr.grad(offset))
    dr.set_grad(offset, tensor(direction))
    image = render()
    dr.forward_to(image)
    forward = weighted_sum(dr.grad(image)).numpy().item()
    assert np.count_nonzero(gradient) > 0.5 * heights.size
    np.testing.assert_allclose(forward, np.sum(gradient * direction), rtol=1e-4)


@pytest.mark.parametrize('sampler, counts', [('ldsampler', [8, 8]),
                                             ('orthogonal', [5, 5, 5, 5, 5])])
def test_differentiated_passes_render_the_count_their_sampler_rounds_once(monkeypatch,
                                                                         sampler, counts):
    # 16 spp asked in passes of at most 8: ldsampler keeps 16, orthogonal rounds it to 25
    # (then 5 passes of 5). Each pass had asked its count anew and had it rounded again:
    # 2 passes of 16 (twice the bound), 5 of 9 (45 spp for the render's 25).
    from mi_heightfield.integrators import render as render_loop
    scene = _sunlit_scene(heightfield(fbm(9, 9, seed=1), bsdf=DIFFUSE), film=8,
                          camera={**TOP_VIEW, 'sampler': {'type': sampler, 'sample_count': 4}})
    monkeypatch.setattr(render_loop, 'GRADIENT_WAVEFRONT', 8 * 8 * 8)
    film = scene.sensors()[0].film()
    # The weight channel (R, G, B, W) of a box filter: each sample adds 1 to its pixel.
    passes = render_loop.differentiated_passes(scene.integrator(), scene, 0, 0, 16)
    rendered = [int(np.array(film.bitmap(raw=True))[..., 3].mean().round()) for _ in passes]
    assert rendered == counts


def test_differentiated_passes_leave_symbolic_loops_as_they_were():
    # The flag is the consumer's to set (render_backward's): a generator held it across its
    # yields, and kept it off for whatever ran while a pass was held.
    from mi_heightfield.integrators import render as render_loop
    scene = _sunlit_scene(heightfield(fbm(9, 9, seed=1), bsdf=DIFFUSE), film=8)
    passes = render_loop.differentiated_passes(scene.integrator(), scene, 0, 0, 4)
    next(passes)
    assert dr.flag(dr.JitFlag.SymbolicLoops)
    with pytest.raises(TypeError):
        render_loop.render_backward(scene.integrator(), scene, 'no image', 0, 0, 4)
    assert dr.flag(dr.JitFlag.SymbolicLoops)


def test_hf_aov_differentiates_the_aov_channels_it_renders():
    # hf_aov's image holds its AOVs alone: its differentiated passes had kept the RGB and
    # weight channels too, so the backward pass refused the loss's gradient image (7
    # channels against 4) and forward mode returned a derivative of the wrong shape.
    heights = fbm(9, 9, seed=4, amplitude=0.3)
    direction = np.random.default_rng(2).normal(size=heights.shape).astype(np.float32)
    aovs = {'type': 'hf_aov', 'aovs': 'dd.y:depth,nn:sh_normal'}
    scene = load_dict({'type': 'scene', 'integrator': aovs, 'sensor': {
        **TOP_VIEW, 'film': {'type': 'hdrfilm', 'width': 8, 'height': 8,
                             'rfilter': {'type': 'box'}}},
        'field': heightfield(heights)})
    gradient, forward = _gradient_and_forward(scene, direction, spp=2)
    assert np.count_nonzero(gradient) > 0.5 * heights.size
    np.testing.assert_allclose(forward, np.sum(gradient * direction), rtol=1e-4)


def test_forward_mode_through_packed_paths_is_the_backward_gradients(monkeypatch):
    # hf_path packs the paths still alive after a bounce (passes of PACK_FROM samples and
    # more): their radiance had been scattered back into the wavefront, whose forward
    # derivative aborted the process in Dr.Jit ("dirty variable encountered").
    from mi_heightfield.integrators.hf_path import HeightFieldPathIntegrator
    monkeypatch.setattr(HeightFieldPathIntegrator, 'PACK_FROM', 256)
    heights = fbm(17, 17, seed=4, amplitude=0.3)
    direction = np.random.default_rng(3).normal(size=heights.shape).astype(np.float32)
    scene = _sunlit_scene(heightfield(heights, bsdf=DIFFUSE), film=16, max_depth=5)
    assert scene.integrator().compaction
    gradient, forward = _gradient_and_forward(scene, direction, spp=4)
    assert np.count_nonzero(gradient) > 0.25 * heights.size
    np.testing.assert_allclose(forward, np.sum(gradient * direction), rtol=1e-4)


def test_hf_path_differentiates_as_mitsubas_path_does():
    # The same samples as path (its image at the same seed), and path's conventions for
    # their derivatives (bounce rays and roulette detached, the emitter's point seen from
    # the moving surface point): the same gradient of a tessellated mesh's vertices, with
    # indirect light from a sun and a sky (it had differed by 62%, its bounce rays moving
    # with the surface).
    heights = fbm(17, 17, seed=4, amplitude=0.3)
    gradients = [image_gradient(_sunlit_scene(tessellate(heights, bsdf=mi.load_dict(DIFFUSE)),
                                              integrator, max_depth=4), 'field.vertex_positions')
                 for integrator in ('hf_path', 'path')]
    assert np.count_nonzero(gradients[1]) > 0.25 * gradients[1].size
    np.testing.assert_allclose(gradients[0], gradients[1],
                               atol=1e-5 * np.abs(gradients[1]).max())



def test_the_gradient_of_a_fogs_extinction_is_its_finite_difference():
    # The points where a path scatters in the fog move with sigma_t (their free-flight
    # distances), and the rest of the path moves with them: the ray scattered there keeps
    # the moving point as its origin, only its direction is detached (a detached ray had
    # dropped that derivative: 5.5% below the finite difference at these seeds).
    heights = fbm(17, 17, seed=4, amplitude=0.3)
    light = {'type': 'rectangle', 'emitter': {'type': 'area', 'radiance': 5.0},
             'to_world': mi.ScalarTransform4f().translate([0, 0, 1.5]).scale(0.4)
             @ mi.ScalarTransform4f().rotate([1, 0, 0], 180)}

    def scene(sigma_t):
        return _sunlit_scene(tessellate(heights, bsdf=mi.load_dict(DIFFUSE)), 'hf_volpath',
                             max_depth=4, medium={**FOG, 'sigma_t': sigma_t},
                             others={'light': light})
    key = 'sensor.medium.sigma_t.value.value'
    gradient = np.mean([image_gradient(scene(0.4), key, spp=256, seed=seed) for seed in range(4)])
    step = 0.04

    def loss(sigma_t, seed):
        return weighted_sum(mi.render(scene(sigma_t), spp=256, seed=seed)).numpy().item()
    finite = np.mean([(loss(0.4 + step, seed) - loss(0.4 - step, seed)) / (2 * step)
                      for seed in range(4)])
    assert finite < -100
    np.testing.assert_allclose(gradient, finite, rtol=0.025)


def test_the_gradient_of_an_anisotropic_fogs_phase_function_is_its_finite_difference():
    # Fog in a box with a null boundary, its phase function Henyey-Greenstein's: the
    # derivative with respect to g (the sampled directions detached, the phase function's
    # value carrying it) against central differences, each the mean over seeds. (In an
    # unbounded fog, where a direction sampled from the phase function never reaches an
    # emitter, the detached MIS weights leave out a share of the derivative: 31% there, and
    # Mitsuba's volpath 21%.)
    def scene(g):
        fog = {'type': 'homogeneous', 'sigma_t': 1.5, 'albedo': 0.8,
               'phase': {'type': 'hg', 'g': g}}
        box = {'type': 'cube', 'bsdf': {'type': 'null'}, 'interior': fog,
               'to_world': mi.ScalarTransform4f().scale(0.8)}
        return _sunlit_scene(box, 'hf_volpath', film=16, max_depth=4)
    seeds, spp, step = range(8), 128, 0.02

    def loss(g, seed):
        return weighted_sum(mi.render(scene(g), spp=spp, seed=seed)).numpy().item()
    finite = np.mean([(loss(0.5 + step, s) - loss(0.5 - step, s)) / (2 * step) for s in seeds])
    gradients = [image_gradient(scene(0.5), 'field.interior_medium.phase_function.g', spp=spp,
                                seed=100 + s).item() for s in seeds]
    assert abs(finite) > 10
    np.testing.assert_allclose(np.mean(gradients), finite, rtol=0.04)
