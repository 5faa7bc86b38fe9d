"""The integrators' ``render()``: Mitsuba's JIT-variant ``SamplingIntegrator.render``, with
samples put into the film without coalescing.

Mitsuba 3.9.1 renders a sampling integrator's image as one wavefront of ``pixels x spp``
samples (in passes when ``samples_per_pass`` asks for them, or when the wavefront would
exceed 2^32 samples), with a pixel's samples side by side, and splats every sample into
one image block. It turns on the block's *coalescing* when there are at least 4 spp: each
sample then writes the ``(2n + 1)^2`` pixels around its own (25 for the default Gaussian
filter, radius 2), a fixed pattern that lets the CUDA backend merge a warp's writes. On the
LLVM backend it only makes more writes than the plain splat, which touches the
``ceil(2 r)^2`` pixels (16) the filter can reach: in a 640x360, 16-spp pass of the
``frames`` benchmark's 1024² terrains (fBm and DEM), the plain splat makes ``hf_path``
1.07-1.10x faster than Mitsuba's own render loop calling the same ``sample()``, with the
same samples (the image differs by float rounding of the sums, at most 5e-7).

This is that render loop, with the same samples in the same order (pixel position,
aperture, time, wavelength; see :func:`render_pass`), the same channels (RGB, alpha where
the film has one, the weight, then the integrator's AOVs; in spectral variants the sample's
sRGB, in monochrome ones its one value three times, and a film with its own sample format,
such as ``specfilm``, fills them itself) and the same passes, and the plain splat. Before
it renders, every height field drops the row-major copy of its heights that a
``SceneParameters.update`` may have evaluated
(:meth:`mi_heightfield.shape.HeightField.release_data_copy`).
"""

import drjit as dr
import mitsuba as mi

from ..horizon import PinholeView
from ..scene import height_fields

#: The largest wavefront of one pass (Mitsuba's limit: 32-bit sample indices).
WAVEFRONT_LIMIT = 0xffffffff


def pass_layout(pixels, spp, samples_per_pass=None, wavefront=WAVEFRONT_LIMIT):
    """``(spp per pass, passes)`` for ``pixels`` (film pixels, border included) at ``spp``
    samples per pixel: ``samples_per_pass`` (``None``: all in one pass) must divide
    ``spp``; where a pass would exceed 2^32 samples, the largest divisor of ``spp`` that
    fits. (Mitsuba 3.9.1 divides the pass by the excess instead and drops the remainder:
    3 passes of 42 for 128 spp of 8192² pixels, where this renders 4 of 32.)

    ``wavefront`` is the integrator's own bound on a pass's samples (memory it keeps per
    sample, see ``hf_path``), applied the same way where ``samples_per_pass`` is not
    given; a pass holds at least one sample per pixel."""
    per_pass = spp if samples_per_pass is None else min(samples_per_pass, spp)
    if per_pass < 1 or spp % per_pass != 0:
        raise ValueError(f"render(): the sample count ({spp}) must be a multiple of "
                         f"'samples_per_pass' ({samples_per_pass})")
    if pixels > WAVEFRONT_LIMIT:
        raise ValueError(f"render(): a film of {pixels} pixels is too large for one "
                         f"wavefront of at most 2^32 samples; render it in crops")
    if pixels * per_pass > WAVEFRONT_LIMIT:
        per_pass = _largest_divisor(spp, WAVEFRONT_LIMIT // pixels)
        mi.Log(mi.LogLevel.Warn, f"render(): {pixels * spp} samples exceed the 2^32 of one "
                                 f"wavefront; rendering {spp // per_pass} passes")
    elif samples_per_pass is None and pixels * per_pass > wavefront:
        per_pass = _largest_divisor(spp, max(wavefront // pixels, 1))
        mi.Log(mi.LogLevel.Info, f"render(): {spp // per_pass} passes of {per_pass} spp, "
                                 f"at most {wavefront} samples per pass")
    return per_pass, spp // per_pass


def _largest_divisor(spp, bound):
    """The largest divisor of ``spp`` that is at most ``bound`` (>= 1)."""
    return next(d for d in range(min(bound, spp), 0, -1) if spp % d == 0)


def _seeded_passes(integrator, scene, sensor, seed, spp, samples_per_pass, bound=None):
    """Prepare a render of ``spp`` samples per pixel in passes: drop every height field's
    row-major copy of its heights, prepare the film, and fork the sensor's sampler with the
    count it rounds ``spp`` to (stratified ones to a square, as in Mitsuba's loop), seeded
    with ``seed`` for wavefronts of one pass (:func:`pass_layout`; ``bound``, where given,
    lowers the integrator's own bound on a pass's samples). Returns ``(sensor, sampler,
    spp, spp per pass, passes, size, view)``, ``size`` the pixels sampled (the crop window,
    and the filter's border where the film samples it), ``view`` the sensor's
    :func:`camera_view`."""
    if isinstance(sensor, int):
        sensor = scene.sensors()[sensor]
    for field in height_fields(scene):
        field.release_data_copy()
    view = camera_view(integrator, scene, sensor)
    film = sensor.film()
    size = film.crop_size()
    if film.sample_border():
        size += 2 * film.rfilter().border_size()
    pixels = dr.prod(size)
    sampler = sensor.sampler().fork()
    if spp:
        sampler.set_sample_count(spp)
    spp = sampler.sample_count()
    wavefront = integrator.wavefront(scene, sampler)
    per_pass, passes = pass_layout(pixels, spp, samples_per_pass,
                                   wavefront if bound is None else min(wavefront, bound))
    film.prepare(integrator.aov_names())
    sampler.set_samples_per_wavefront(per_pass)
    sampler.seed(seed, pixels * per_pass)
    return sensor, sampler, spp, per_pass, passes, size, view


def camera_view(integrator, scene, sensor):
    """The :class:`~mi_heightfield.horizon.PinholeView` of ``sensor``'s rays, or ``None``
    where they have no common origin, with the horizon tables of the scene's fields made
    for it: the fields start the camera rays at the tables' bounds. Both are made before
    anything of the render is traced: evaluated in the middle of a pass, they would split
    its kernel, and start a new scope of Dr.Jit's common subexpressions (the sampler's
    seeding, traced before them, would then be traced twice)."""
    view = PinholeView.of(sensor)
    if view is not None:
        integrator.geometry(scene).prepare_view(view)
    return view


def _new_block(film):
    """An image block of ``film`` for the plain splat (no coalescing)."""
    block = film.create_block()
    block.set_offset(film.crop_offset())
    block.set_coalesce(False)
    return block


def pixel_positions(film, size, spp):
    """Integer film position of each sample of a wavefront of ``size`` pixels (the crop
    window, plus the filter's border where the film samples it) and ``spp`` samples each,
    the samples of a pixel side by side."""
    index = dr.arange(mi.UInt32, dr.prod(size) * spp)
    index = index >> dr.opaque(mi.UInt32, dr.log2i(spp)) if spp & (spp - 1) == 0 \
        else index // dr.opaque(mi.UInt32, spp)
    row = index // size[0]
    position = mi.Vector2i(mi.Int32(index - row * size[0]), mi.Int32(row))
    if film.sample_border():
        position -= film.rfilter().border_size()
    return position + mi.Vector2i(film.crop_offset())


def sample_channels(film, block, spectrum, wavelengths, valid, aovs):
    """The values a sample of radiance ``spectrum`` (at ``wavelengths``, in spectral
    variants) puts into the film's ``block``: RGB (the unpolarized spectrum's, as sRGB in
    spectral variants), alpha (where the film has an alpha channel), the weight 1, then the
    AOVs; or, for a film with its own sample format (``FilmFlags.Special``, e.g. a
    ``specfilm``), the channels it prepares, as Mitsuba's render loops do."""
    alpha = dr.select(valid, mi.Float(1), mi.Float(0))
    value = mi.unpolarized_spectrum(spectrum)  # the intensity of a polarized one
    if mi.has_flag(film.flags(), mi.FilmFlags.Special):
        check_film_holds(film, aovs)
        return film.prepare_sample(value, wavelengths, block.channel_count(),
                                   weight=mi.Float(1), alpha=alpha)
    if mi.is_spectral:
        rgb = mi.spectrum_to_srgb(value, wavelengths)
    elif mi.is_monochromatic:
        rgb = mi.Color3f(value.x)
    else:
        rgb = value
    alpha = [alpha] if mi.has_flag(film.flags(), mi.FilmFlags.Alpha) else []
    return [rgb.x, rgb.y, rgb.z, *alpha, mi.Float(1), *aovs]


def check_film_holds(film, aovs, where=''):
    """Refuse AOV channels (``aovs``, any sequence) for ``film`` if it has its own sample
    format (``FilmFlags.Special``, a ``specfilm``), which holds none; ``where`` begins the
    message (the integrator and sensor, where the scene is loaded)."""
    if aovs and mi.has_flag(film.flags(), mi.FilmFlags.Special):
        raise ValueError(f"{where}{str(film).split('[')[0]} has its own sample format and "
                         f"holds no AOVs; render AOVs into an 'hdrfilm'")


def render_pass(integrator, scene, sensor, sampler, block, position, spp, view=None):
    """Trace one wavefront and splat it into ``block``: per sample, a position in its pixel,
    an aperture sample (thin lenses), a time (an open shutter) and a wavelength sample
    (spectral variants), in that order (Mitsuba's), then ``integrator.sample``, which
    sees ``view`` (see :func:`camera_view`) as its ``camera_view`` for this pass."""
    integrator.camera_view = view
    film = sensor.film()
    scale = dr.rcp(mi.ScalarVector2f(film.crop_size()))
    offset = -mi.ScalarVector2f(film.crop_offset()) * scale
    sample_position = mi.Vector2f(position) + sampler.next_2d()
    aperture = sampler.next_2d() if sensor.needs_aperture_sample() else mi.Point2f(0.5)
    time = mi.Float(sensor.shutter_open())
    if sensor.shutter_open_time() > 0:
        time += sampler.next_1d() * sensor.shutter_open_time()
    wavelength_sample = sampler.next_1d() if mi.is_spectral else mi.Float(0)
    ray, weight = sensor.sample_ray_differential(time, wavelength_sample,
                                                 dr.fma(sample_position, scale, offset),
                                                 aperture)
    if ray.has_differentials:
        ray.scale_differential(spp ** -0.5)
    try:
        spectrum, valid, aovs = integrator.sample(scene, sampler, ray, sensor.get_medium(),
                                                  True)
    finally:
        integrator.camera_view = None
    channels = sample_channels(film, block, weight * spectrum, ray.wavelengths, valid, aovs)
    # With the box filter the sample lands in its pixel exactly (as in Mitsuba).
    block.put(mi.Vector2f(position) if film.rfilter().is_box_filter() else sample_position,
              channels)


def render(integrator, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True,
           samples_per_pass=None):
    """``mi.SamplingIntegrator.render`` for ``integrator`` (see the module docstring):
    the developed image (a tensor), or an empty tensor with ``develop=False`` (the film
    keeps the samples)."""
    sensor, sampler, spp, per_pass, passes, size, view = _seeded_passes(
        integrator, scene, sensor, seed, spp, samples_per_pass)
    film = sensor.film()
    evaluate = evaluate or passes > 1
    block = _new_block(film)
    position = pixel_positions(film, size, per_pass)
    for index in range(passes):
        render_pass(integrator, scene, sensor, sampler, block, position, spp, view)
        if index + 1 < passes:
            sampler.advance()
            sampler.schedule_state()
            dr.eval(block.tensor())
    film.put_block(block)
    image = mi.TensorXf()
    if develop:
        image = film.develop()
        dr.schedule(image)
    else:
        film.schedule_storage()
    if evaluate:
        dr.eval()
        dr.sync_thread()
    return image


#: The most samples one pass of a differentiated render holds: naive AD keeps the graph of
#: every sample until its backward (or forward) pass, about 200 bytes each (a backward pass
#: of a 512 x 512 film at 16 spp of a 257^2 field under a sun and a sky, 4.2 M samples in
#: one pass: 804 MiB; 1024 x 1024 at 64 spp would need 13 GiB), so larger renders are
#: differentiated a pass at a time: passes of 2^21 samples, 416 MiB for the 512 x 512 film,
#: whose backward pass then takes 0.66 s instead of 0.49 s (each pass traces its kernels
#: again; passes of 2^20 samples had needed 301 MiB and 0.86 s in another such scene).
GRADIENT_WAVEFRONT = 1 << 21


def differentiated_passes(integrator, scene, sensor, seed, spp, samples_per_pass=None):
    """The passes of a render of ``scene`` whose gradients are wanted: ``(image, weight)``
    pairs, each image rendered with gradients tracked in one pass alone (the channels the
    integrator's render returns), so that the AD graph of one pass at a time is kept; the
    weighted images' derivatives add up to the render's. A pass holds at most
    :data:`GRADIENT_WAVEFRONT` samples (or ``samples_per_pass`` per pixel).

    The passes are the wavefronts of one sampler seeded with ``seed``, as :func:`render`
    renders passes: the samples of ``render(..., samples_per_pass=...)`` of as many spp per
    pass, the count as the sampler rounds it once (passes asked for one by one would each
    round theirs: 5 passes of 9 spp for an ``orthogonal`` sampler's 25, 2 of 16 in passes
    of 8 for ``ldsampler``'s 16). With a box filter every pixel weighs each pass alike,
    and the render's image is the passes' mean (weight ``1 / passes``). Other filters
    weigh a pass by its samples' filter weights, which vary from pixel to pixel (0.44-1.8
    times their mean at 1 spp a pass with the Gaussian): the passes are first rendered
    without gradients, and each pass's image is then developed with the others' detached
    samples in the film, so that it is the render's image, derivatives of that pass's
    samples alone (weight 1). That costs one render without gradients more.

    Differentiate them with symbolic loops off, as :func:`render_forward` and
    :func:`render_backward` do (and Mitsuba's ``render_backward``): their iterations are
    recorded for AD one by one (the traversal's own loops, on detached rays, stay
    symbolic)."""
    sensor, sampler, spp, per_pass, passes, size, view = _seeded_passes(
        integrator, scene, sensor, seed, spp, samples_per_pass, GRADIENT_WAVEFRONT)
    film = sensor.film()
    position = pixel_positions(film, size, per_pass)

    def developed(pass_sampler, others=()):
        # The film holds this pass's samples and the detached blocks of ``others``.
        film.prepare(integrator.aov_names())
        block = _new_block(film)
        render_pass(integrator, scene, sensor, pass_sampler, block, position, spp, view)
        for part in (block, *others):
            film.put_block(part)
        return integrator.image_channels(film.develop())

    def pass_samplers():
        # The sampler at the start of each pass (the same object, advanced).
        for index in range(passes):
            if index:
                sampler.advance()
                sampler.schedule_state()
                dr.eval()
            yield sampler

    if passes == 1 or film.rfilter().is_box_filter():
        for pass_sampler in pass_samplers():
            yield developed(pass_sampler), 1 / passes
        return
    starts, blocks = [], []
    # Without gradients, symbolic loops are as fast as in any render.
    with dr.suspend_grad(), dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, True):
        for pass_sampler in pass_samplers():
            starts.append(pass_sampler.clone())
            blocks.append(_new_block(film))
            render_pass(integrator, scene, sensor, pass_sampler, blocks[-1], position, spp,
                        view)
            dr.eval(blocks[-1].tensor())
    for index, start in enumerate(starts):
        yield developed(start, blocks[:index] + blocks[index + 1:]), 1.0


def render_forward(integrator, scene, sensor=0, seed=0, spp=0, samples_per_pass=None):
    """``mi.Integrator.render_forward`` by naive AD a pass at a time
    (:func:`differentiated_passes`): the image's derivative along the gradients set on
    the scene's parameters."""
    gradient = None
    with dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, False):
        for image, weight in differentiated_passes(integrator, scene, sensor, seed, spp,
                                                   samples_per_pass):
            # The inputs keep their gradients for the next pass (forward_to clears them),
            # and so do parameters computed from other variables (heights as base +
            # offset, say), interior to the graph: cleared, they had left every pass after
            # the first without their derivative.
            dr.forward_to(image, flags=dr.ADFlag.ClearEdges)
            part = dr.grad(image) * weight
            gradient = part if gradient is None else gradient + part
            dr.eval(gradient)
    return gradient


def render_backward(integrator, scene, grad_in, sensor=0, seed=0, spp=0,
                    samples_per_pass=None):
    """``mi.Integrator.render_backward`` by naive AD a pass at a time
    (:func:`differentiated_passes`): ``grad_in``, the gradient of a loss with respect to
    the image, propagated to the scene's parameters."""
    with dr.scoped_set_flag(dr.JitFlag.SymbolicLoops, False):
        for image, weight in differentiated_passes(integrator, scene, sensor, seed, spp,
                                                   samples_per_pass):
            dr.backward_from(image * (grad_in * weight))
