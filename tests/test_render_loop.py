"""The integrators' render loop (:mod:`mi_heightfield.integrators.render`) against Mitsuba's own
C++ ``SamplingIntegrator.render`` running the same ``sample()``: the same samples, so the same
image up to the rounding of the sums, for every film and sensor feature the loop handles."""

import numpy as np
import pytest
import tqdm.std
import drjit as dr

import mitsuba as mi
from mi_heightfield import tensor
from mi_heightfield.integrators.hf_aov import HeightFieldAOVIntegrator
from mi_heightfield.integrators.hf_path import HeightFieldPathIntegrator
from mi_heightfield.integrators.render import pass_layout
from mi_heightfield.loading import load_dict
from mi_heightfield.progress import rendered_spp, reporting
from mi_heightfield.terrain import fbm


class MitsubaLoopPath(HeightFieldPathIntegrator):
    """``hf_path`` rendered by Mitsuba's C++ loop (the binding of the base class's method)."""
    render = mi.SamplingIntegrator.render


class MitsubaLoopAOV(HeightFieldAOVIntegrator):
    """``hf_aov``'s samples rendered by Mitsuba's C++ loop (all channels, RGB first)."""
    render = mi.SamplingIntegrator.render


mi.register_integrator('hf_path_mitsuba_loop', lambda props: MitsubaLoopPath(props))
mi.register_integrator('hf_aov_mitsuba_loop', lambda props: MitsubaLoopAOV(props))

HEIGHTS = fbm(33, 41, seed=5, amplitude=0.35)


def scene(integrator, film=None, sensor=None, spp=8):
    sensor = {'type': 'perspective', 'fov': 50,
              'to_world': mi.ScalarTransform4f().look_at(origin=[1.4, -1.7, 1.1],
                                                         target=[0, 0, 0.1], up=[0, 0, 1]),
              'film': {'type': 'hdrfilm', 'width': 40, 'height': 30, **(film or {})},
              'sampler': {'type': 'independent', 'sample_count': spp}, **(sensor or {})}
    return load_dict({
        'type': 'scene', 'integrator': integrator, 'sensor': sensor,
        'field': {'type': 'heightfield', 'data': tensor(HEIGHTS), 'leaf': 'triangles',
                  'bsdf': {'type': 'diffuse'}},
        'sun': {'type': 'directional', 'direction': [-0.5, 0.6, -0.6], 'irradiance': 3.0},
        'sky': {'type': 'constant', 'radiance': 0.3}})


def both_loops(kind, seed=7, **options):
    """The image of ``kind`` (``'path'`` or ``'aov'``) from the package's loop and from
    Mitsuba's, the scene built by :func:`scene` with ``options``."""
    integrator = options.pop('integrator', {})
    images = []
    for name in (f'hf_{kind}', f'hf_{kind}_mitsuba_loop'):
        rendered = scene({'type': name, **integrator}, **options)
        images.append(np.array(mi.render(rendered, seed=seed)))
    return images


def assert_same_image(ours, theirs):
    assert ours.shape == theirs.shape
    assert np.isfinite(ours).all()
    assert theirs.mean() > 1e-3  # a lit image, not two black ones
    np.testing.assert_allclose(ours, theirs, rtol=2e-5, atol=2e-6)


@pytest.mark.parametrize('film', [
    {},  # Gaussian filter: Mitsuba coalesces the splat, the package does not
    {'rfilter': {'type': 'box'}, 'pixel_format': 'rgba'},
    {'crop_offset_x': 7, 'crop_offset_y': 5, 'crop_width': 21, 'crop_height': 17},
    {'sample_border': True, 'rfilter': {'type': 'tent'}},
], ids=['gaussian', 'box-rgba', 'crop', 'border'])
def test_the_image_is_mitsubas_for_every_film(film):
    assert_same_image(*both_loops('path', film=film))


def test_thin_lens_and_shutter_draw_the_same_samples():
    """The aperture sample and the time come after the pixel position, in Mitsuba's order."""
    sensor = {'type': 'thinlens', 'aperture_radius': 0.05, 'focus_distance': 2.5,
              'shutter_open': 0.0, 'shutter_close': 1.0}
    assert_same_image(*both_loops('path', sensor=sensor))


def test_passes_and_alpha_of_hidden_emitters():
    integrator = {'samples_per_pass': 2, 'hide_emitters': True}
    ours, theirs = both_loops('path', integrator=integrator, film={'pixel_format': 'rgba'})
    assert_same_image(ours, theirs)
    assert 0 < ours[..., 3].mean() < 1  # the sky is transparent, the ground opaque


def test_aov_channels_follow_mitsubas():
    ours, theirs = both_loops('aov', integrator={'aovs': 'dd.y:depth,nn:sh_normal'}, spp=2)
    # hf_aov keeps only its AOV channels; Mitsuba's loop returns RGB first.
    assert_same_image(ours, theirs[..., theirs.shape[2] - ours.shape[2]:])


def test_develop_false_leaves_the_samples_in_the_film():
    # With the box filter a pixel's sums have one order, so two renders have the same bits.
    rendered = scene({'type': 'hf_path'}, film={'rfilter': {'type': 'box'}})
    image = np.array(mi.render(rendered, seed=3))
    integrator, sensor = rendered.integrator(), rendered.sensors()[0]
    assert dr.width(integrator.render(rendered, sensor, 3, 0, develop=False).array) == 0
    np.testing.assert_array_equal(np.array(sensor.film().develop()), image)


def test_a_renders_spp_holds_for_that_render_alone():
    """Mitsuba's C++ loop sets a render's spp on the sensor's sampler, for later renders
    too; the package's loop, as Mitsuba's Python integrators, renders with a fork of it."""
    rendered = scene({'type': 'hf_path'}, film={'rfilter': {'type': 'box'}}, spp=4)
    mi.render(rendered, spp=1)
    assert rendered.sensors()[0].sampler().sample_count() == 4
    np.testing.assert_array_equal(np.array(mi.render(rendered, seed=2)),
                                  np.array(mi.render(rendered, seed=2, spp=4)))


def test_a_render_has_the_spp_its_sampler_rounds_it_to():
    """A sampler that takes only some sample counts rounds a render's spp, as in Mitsuba's
    loop (stratified: 10 to 16, a square). The package's loop had made its passes of the
    spp asked for, which the rounded count is no multiple of, and failed ("sample_count
    should be a multiple of samples_per_wavefront")."""
    stratified = {'sampler': {'type': 'stratified', 'sample_count': 4}}
    assert_same_image(*(np.array(mi.render(scene({'type': name}, sensor=stratified), spp=10,
                                           seed=3))
                        for name in ('hf_path', 'hf_path_mitsuba_loop')))


@pytest.mark.parametrize('sampler, counts', [
    ('independent', {3: 3, 5: 5, 10: 10}),
    ('stratified', {3: 4, 5: 9, 10: 16}),
    ('multijitter', {3: 3, 5: 6, 10: 12}),
    ('orthogonal', {3: 4, 5: 9, 10: 25}),
    ('ldsampler', {3: 4, 5: 16, 10: 16})])
def test_rendered_spp_is_the_weight_a_render_puts_in_each_pixel(sampler, counts):
    """:func:`~mi_heightfield.progress.rendered_spp`, a pass's weight in a render in
    passes, is the count the render loop renders: with a box filter each sample adds its
    weight 1 to its own pixel, so the film's weight channel holds the spp rendered."""
    rendered = scene({'type': 'hf_aov', 'aovs': 'dd.y:depth'},
                     film={'width': 4, 'height': 3, 'rfilter': {'type': 'box'}},
                     sensor={'sampler': {'type': sampler, 'sample_count': 4}})
    sensor = rendered.sensors()[0]
    for asked, count in counts.items():
        rendered.integrator().render(rendered, sensor, seed=0, spp=asked, develop=False)
        weights = np.array(sensor.film().bitmap(raw=True))[..., 3]  # R, G, B, W, depth
        assert rendered_spp(rendered, asked) == count and np.all(weights == count)
    assert sensor.sampler().sample_count() == 4  # the scene's own count, kept


def test_pass_layout_divides_like_mitsuba():
    assert pass_layout(1200, 16) == (16, 1)
    assert pass_layout(1200, 16, 4) == (4, 4)
    assert pass_layout(1200, 2, 4) == (2, 1)
    # More than 2^32 samples in one wavefront: the largest pass that fits and divides spp.
    assert pass_layout(8192 * 8192, 128) == (32, 4)
    assert pass_layout(8192 * 8192, 96) == (48, 2)
    # An integrator's own bound on a pass, unless the passes are given.
    assert pass_layout(1920 * 1080, 64, wavefront=1 << 23) == (4, 16)
    assert pass_layout(1920 * 1080, 64, 32, wavefront=1 << 23) == (32, 2)
    assert pass_layout(8192 * 8192, 3, wavefront=1 << 23) == (1, 3)
    assert pass_layout(640 * 360, 16, wavefront=1 << 23) == (16, 1)
    with pytest.raises(ValueError, match='too large'):
        pass_layout(2 ** 33, 1)
    with pytest.raises(ValueError, match="multiple of 'samples_per_pass'"):
        pass_layout(1200, 16, 3)


@pytest.mark.parametrize('value', [0, -2])
def test_bad_samples_per_pass_is_refused(value):
    with pytest.raises(Exception, match='samples_per_pass'):
        scene({'type': 'hf_path', 'samples_per_pass': value})


def test_a_resumed_render_s_bar_rates_only_the_passes_it_renders(monkeypatch):
    # The passes resumed from a checkpoint had counted as rendered in the bar's first
    # moment: resumed at 50 of 100 passes of 1 s, the first pass said 51 passes/s and no
    # time remaining, 49 s from the end.
    clock = [1000.0]
    monkeypatch.setattr(tqdm.std, 'time', lambda: clock[0])
    with reporting(None, 100, 'pass', done=50) as report:
        clock[0] += 0.001
        report(50, 100, 0.0)
        for done in range(51, 54):  # a pass a second
            clock[0] += 1.0
            report(done, 100, done - 50.0)
        rate = report.bar.format_dict['rate']
        assert report.bar.n == 53 and rate == pytest.approx(1.0, rel=0.01)
