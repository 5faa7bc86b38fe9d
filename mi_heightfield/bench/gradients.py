"""Differentiating the heights: a real DEM's detail recovered from its images by gradient
descent, and what a step of gradient descent costs on a field against its tessellated mesh.

*Recovery* (``gradients.png``, the first table of ``gradients.md``): a 129 x 129 crop of the
Jacksboro DEM (real elevations in metres, 2x vertical exaggeration) is the truth; its images
under three suns 50 degrees up, 120 degrees apart in azimuth, each alone, seen from straight
above by an orthographic camera (photometric stereo), are the targets. The start is the
truth blurred by a Gaussian of :data:`BLUR` samples, a coarse DEM of the same ground. Adam
on the heights (``hf_path``, direct light only) minimises the images' mean squared
difference from the targets; the table reports the loss and the heights' RMS error in
metres (inside a border of 3 samples) along the way. One field object is shared by the
three scenes, so one update of its heights serves every view.

*Cost* (the second table): one step of gradient descent on fBm fields of N = 256, 512 and
1024 cells, against the same step on the tessellated mesh (k = 1, the field with the
``triangles`` leaf and flat normals: the same surface, so the same image and gradients):
the update of new heights (the mipmap's rebuild against Mitsuba's update of the vertices
and Embree's new BVH), the render with gradients tracked, and the backward pass through it
(naive AD, as ``mi.render`` does for the package's integrators and Mitsuba's ``path``
alike); 128 x 128 pixels at 4 spp, a sun and a dim sky, ``hf_path`` to depth 3 on both
sides; the sides take turns, medians of :data:`REPEATS` steps after a first one. The
gradients' relative difference (L2) tells they agree; the peak memory is the process's
growth over a step of each side.
"""

import time

import numpy as np
import drjit as dr
import mitsuba as mi

from . import FIGURES, MemoryGrowth, markdown_table, prose, pyplot, target_stem
from ..loading import load_dict
from ..shape import tensor
from ..terrain import fbm, jacksboro_dem
from ..tessellate import tessellate

#: The DEM's crop (rows, columns) and its ground spacing in metres (the DEM's 92 m
#: north-south and 74 m east-west, taken as one square spacing).
CROP, SPACING = (slice(100, 229), slice(150, 279)), 83.0
EXAGGERATION = 2.0
BLUR = 2.0  # the start's Gaussian blur, in samples
SUN_ELEVATION, SUN_AZIMUTHS = 50.0, (0.0, 120.0, 240.0)
ITERATIONS, LEARNING_RATE = 120, 2.0  # metres per step (Adam's steps are about lr)
FILM, SPP, TARGET_SPP = 128, 4, 64
COST_SIZES, QUICK_COST_SIZES = (256, 512, 1024), (64, 128)
REPEATS = 3
#: Heights within this many samples of the crop's border are left out of its error: the
#: camera sees them at a slant of a pixel or less.
BORDER = 3


def blurred(heights, sigma):
    """``heights`` convolved with a Gaussian of ``sigma`` samples (edges extended)."""
    reach = int(np.ceil(3 * sigma))
    offsets = np.arange(-reach, reach + 1)
    kernel = np.exp(-offsets ** 2 / (2 * sigma ** 2))
    kernel /= kernel.sum()
    padded = np.pad(np.asarray(heights, np.float64), reach, mode='edge')
    for axis in (0, 1):
        padded = np.apply_along_axis(np.convolve, axis, padded, kernel, 'valid')
    return padded.astype(np.float32)


def _sun(azimuth, elevation, irradiance=3.0):
    """A ``directional`` light from ``azimuth`` (degrees from +x towards +y), ``elevation``
    degrees up."""
    a, e = np.radians(azimuth), np.radians(elevation)
    return {'type': 'directional', 'irradiance': irradiance,
            'direction': [-np.cos(a) * np.cos(e), -np.sin(a) * np.cos(e), -np.sin(e)]}


def _diffuse_field(heights, scale):
    """A ``heightfield`` of ``heights`` (NumPy) times ``scale``, with a diffuse BSDF."""
    return mi.load_dict({'type': 'heightfield', 'data': tensor(heights), 'scale': scale,
                         'bsdf': {'type': 'diffuse'}})


def _seen_from_above(field, sun, film, rfilter='box', view=0.98):
    """``field`` under the light ``sun`` alone, seen from straight above by an orthographic
    camera covering ``view`` of its width (``film`` pixels square); ``hf_path``, direct
    light only."""
    top = mi.ScalarTransform4f().look_at(origin=[0, 0, 3], target=[0, 0, 0], up=[0, 1, 0])
    sensor = {'type': 'orthographic', 'to_world': top @ mi.ScalarTransform4f().scale(view),
              'film': {'type': 'hdrfilm', 'width': film, 'height': film,
                       'rfilter': {'type': rfilter}}}
    return load_dict({'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 2},
                      'sensor': sensor, 'sun': sun, 'field': field})


def photometric_scenes(field, film=FILM):
    """One scene per sun of :data:`SUN_AZIMUTHS`, each holding ``field`` (the same object)
    under that sun alone, seen from straight above (:func:`_seen_from_above`)."""
    return [_seen_from_above(field, _sun(azimuth, SUN_ELEVATION), film)
            for azimuth in SUN_AZIMUTHS]


def recover(truth, start, scale, iterations, film=FILM, spp=SPP, report=None):
    """Adam on the heights of a field that starts as ``start``, towards the images of
    ``truth`` (:func:`photometric_scenes`): ``(recovered heights, losses)``; ``report(i,
    loss, heights)`` after every step."""
    targets = [mi.render(scene, spp=TARGET_SPP, seed=0)
               for scene in photometric_scenes(_diffuse_field(truth, scale), film)]
    scenes = photometric_scenes(_diffuse_field(start, scale), film)
    params = mi.traverse(scenes[0])  # the field, shared by every scene
    optimizer = mi.ad.Adam(lr=LEARNING_RATE)
    optimizer['field.data'] = params['field.data']
    params.update(optimizer)
    losses = []
    for iteration in range(iterations):
        loss = 0
        for scene, target in zip(scenes, targets):
            image = mi.render(scene, params, spp=spp, seed=iteration + 1)
            loss += dr.mean(dr.square(image - target), axis=None)
        dr.backward(loss)
        optimizer.step()
        params.update(optimizer)
        losses.append(loss.numpy().item())
        if report:
            report(iteration, losses[-1], params['field.data'].numpy())
    return params['field.data'].numpy(), losses


def _inner_rms(heights, truth):
    inner = (slice(BORDER, -BORDER),) * 2
    return float(np.sqrt(np.mean((heights - truth)[inner] ** 2)))


def _recovery(quick, output):
    """The recovery's table rows, and its figure written."""
    truth = jacksboro_dem()[CROP].astype(np.float32)
    if quick:
        truth = truth[::4, ::4].copy()
    start = blurred(truth, BLUR / (4 if quick else 1))
    spacing = SPACING * (4 if quick else 1)
    scale = EXAGGERATION * 2 / (spacing * (truth.shape[1] - 1))  # metres to object units
    iterations = 12 if quick else ITERATIONS
    checkpoints = sorted({0, 9, 19, 39, 79, iterations - 1} & set(range(iterations)))
    errors, rows = [], []
    began = time.perf_counter()

    def report(iteration, loss, heights):
        errors.append(_inner_rms(heights, truth))
        if iteration in checkpoints:
            rows.append([iteration + 1, f'{loss:.2e}', f'{errors[-1]:.2f}',
                         f'{time.perf_counter() - began:.1f}'])
    recovered, losses = recover(truth, start, scale, iterations,
                                film=32 if quick else FILM, report=report)
    rows.insert(0, [0, '', f'{_inner_rms(start, truth):.2f}', ''])
    _plot_recovery(output / 'gradients.png', truth, start, recovered, scale, losses, errors,
                   _inner_rms(start, truth))
    return rows, truth.shape, _inner_rms(start, truth), errors[-1]


def _shaded(heights, scale):
    """A grey image of ``heights`` lit from the north-west, 30 degrees up (not one of the
    suns the recovery saw)."""
    scene = _seen_from_above(_diffuse_field(heights, scale), _sun(135.0, 30.0), 256,
                             rfilter='gaussian', view=1.0)
    return np.clip(np.array(mi.render(scene, spp=16))[..., 0], 0, 1) ** (1 / 2.2)


def _plot_recovery(path, truth, start, recovered, scale, losses, errors, start_error):
    plt = pyplot()
    figure, axes = plt.subplots(1, 4, figsize=(13, 3.4))
    for axis, heights, title in zip(axes, (start, recovered, truth),
                                    (f'start: blurred, RMS {start_error:.1f} m',
                                     f'recovered, RMS {errors[-1]:.1f} m', 'truth (DEM)')):
        axis.imshow(_shaded(heights, scale), cmap='gray', origin='lower', vmin=0, vmax=1)
        axis.set_title(title, fontsize=9)
        axis.set_axis_off()
    steps = np.arange(1, len(errors) + 1)
    lines = axes[3].plot(steps, errors, label='heights: RMS error (m)')
    axes[3].set_xlabel('Adam step')
    axes[3].set_ylabel('RMS error (m)')
    axes[3].grid(alpha=0.3)
    loss_axis = axes[3].twinx()
    lines += loss_axis.semilogy(steps, losses, color='tab:orange', label='images: loss')
    loss_axis.set_ylabel('image loss (MSE)')
    axes[3].legend(handles=lines, loc='upper right', fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _oblique_scene(shape):
    """``shape`` under a sun and a dim sky, seen obliquely, ``hf_path`` to depth 3."""
    camera = mi.ScalarTransform4f().look_at(origin=[0, -2.6, 2.2], target=[0, 0, 0],
                                            up=[0, 0, 1])
    return load_dict({'type': 'scene', 'integrator': {'type': 'hf_path', 'max_depth': 3},
                      'sensor': {'type': 'perspective', 'to_world': camera,
                                 'film': {'type': 'hdrfilm', 'width': FILM, 'height': FILM,
                                          'rfilter': {'type': 'box'}}},
                      'sun': _sun(30.0, 40.0), 'sky': {'type': 'constant', 'radiance': 0.2},
                      'field': shape})


class _Side:
    """One side of the cost comparison: a scene whose geometry parameter ``key`` takes new
    heights at every step (``to_value`` makes the parameter's value of heights)."""

    def __init__(self, scene, key, to_value):
        self.scene, self.key, self.to_value = scene, key, to_value
        self.params = mi.traverse(scene)
        self.timings = {'update': [], 'render': [], 'backward': []}

    def step(self, heights, seed=1, weights=1.0):
        """One step: the update, the render and the backward pass, each timed; returns
        the gradient of the image's mean (``weights`` per pixel and channel)."""
        began = time.perf_counter()
        value = self.to_value(heights)
        dr.enable_grad(value)
        self.params[self.key] = value
        self.params.update()
        dr.sync_thread()
        updated = time.perf_counter()
        image = mi.render(self.scene, self.params, spp=SPP, seed=seed)
        loss = dr.mean(image * weights, axis=None)
        dr.eval(loss)
        dr.sync_thread()
        rendered = time.perf_counter()
        dr.backward(loss)
        gradient = dr.grad(self.params[self.key])
        dr.eval(gradient)
        dr.sync_thread()
        done = time.perf_counter()
        for name, seconds in zip(self.timings, (updated - began, rendered - updated,
                                                done - rendered)):
            self.timings[name].append(seconds)
        return np.array(gradient)

    def medians(self):
        """Median seconds of each stage over the steps after the first."""
        return {name: float(np.median(times[1:])) for name, times in self.timings.items()}


def _cost(n):
    """The cost row of fBm ``N = n``: per side its stages' seconds and peak memory."""
    heights = fbm(n + 1, seed=n, amplitude=0.3)
    field = mi.load_dict({'type': 'heightfield', 'data': tensor(heights), 'leaf': 'triangles',
                          'normals': 'flat', 'bsdf': {'type': 'diffuse'}})
    mesh = tessellate(heights, bsdf=mi.load_dict({'type': 'diffuse'}))
    positions = np.array(mi.traverse(mesh)['vertex_positions']).reshape(-1, 3)

    def vertices(h):  # the mesh's vertices with the heights h (identity placement, scale 1)
        moved = positions.copy()
        moved[:, 2] = h.ravel()
        return mi.Float(moved.ravel())
    sides = [_Side(_oblique_scene(field), 'field.data', tensor),
             _Side(_oblique_scene(mesh), 'field.vertex_positions', vertices)]
    rng = np.random.default_rng(n)
    gradients, peaks = [], []
    for side in sides:  # the first step of each: kernels compiled, memory measured
        growth = MemoryGrowth()
        gradients.append(side.step(heights))
        peaks.append(growth.peak())
    agreement = [_difference(*gradients)]
    # The pixels where a sample's rays differ between the sides (a ray along an edge,
    # decided differently by the float64 leaf and Embree's float32 test), seen in the
    # images that mi.render's differential phase renders (its seed), left out.
    seed = mi.sample_tea_32(1, 1)[0]
    images = [mi.render(side.scene, spp=SPP, seed=seed).numpy() for side in sides]
    differ = np.abs(images[0] - images[1]).max(axis=2) > 1e-4
    weights = mi.TensorXf(np.broadcast_to(~differ[..., None], images[0].shape)
                          .astype(np.float32))
    agreement += [_difference(*(side.step(heights, weights=weights) for side in sides)),
                  int(differ.sum())]
    steps = [heights + rng.normal(0, 1e-3, heights.shape).astype(np.float32)
             for _ in range(REPEATS + 1)]
    for index in range(len(steps)):
        for side in sides:
            side.step(steps[index], seed=index + 2)
    field_times, mesh_times = (side.medians() for side in sides)
    return field_times, mesh_times, peaks, agreement


def _difference(field_gradient, mesh_gradient):
    """The relative L2 difference of the field's height gradients from the mesh's (the z
    components of its vertices' gradients)."""
    mesh_gradient = mesh_gradient.reshape(-1, 3)[:, 2]
    return float(np.linalg.norm(field_gradient.ravel() - mesh_gradient)
                 / np.linalg.norm(mesh_gradient))


def main(quick=False, output=FIGURES):
    output.mkdir(parents=True, exist_ok=True)
    recovery_rows, shape, start_error, final_error = _recovery(quick, output)
    cost_rows, differences = [], []
    for n in QUICK_COST_SIZES if quick else COST_SIZES:
        field, mesh, peaks, (difference, masked, differing) = _cost(n)
        differences.append((difference, masked))
        field_total, mesh_total = sum(field.values()), sum(mesh.values())
        cost_rows.append([n] + [f"{field[name]:.3f} / {mesh[name]:.3f}" for name in field]
                         + [f'{field_total:.3f} / {mesh_total:.3f}',
                            f'{field_total / mesh_total:.2f}x',
                            f'{peaks[0] / 2 ** 20:.0f} / {peaks[1] / 2 ** 20:.0f}',
                            f'{difference:.1e}', differing, f'{masked:.1e}'])
        print(f"cost N={n} done", flush=True)
    text = prose("""
        # Gradients with respect to the heights ({stem})

        Recovery of a {rows} x {cols} crop of the Jacksboro DEM from its images under three
        suns ({elevation:.0f} degrees up; photometric stereo, {film} x {film} pixels, {spp}
        spp per view and step, targets at {target_spp} spp), starting from the DEM blurred by
        a Gaussian of {blur} samples: RMS error of the heights {start:.2f} m at the start,
        {final:.2f} m after {iterations} Adam steps (learning rate {lr} m).
        """, stem=target_stem('gradients'), rows=shape[0], cols=shape[1],
        elevation=SUN_ELEVATION, film=32 if quick else FILM, spp=SPP, target_spp=TARGET_SPP,
        blur=BLUR, start=start_error, final=final_error,
        iterations=12 if quick else ITERATIONS, lr=LEARNING_RATE)
    text += '\n' + markdown_table(['step', 'loss', 'heights RMS error (m)', 'seconds'],
                                  recovery_rows)
    text += '\n' + prose("""
        One step of gradient descent on an fBm field of N x N cells (height field /
        tessellated mesh, both rendered by hf_path; seconds, medians of {repeats} steps
        after a first one, the sides in turns; {film} x {film} pixels, {spp} spp, depth
        3): the update of the heights, the render with gradients tracked and the backward
        pass; the peak memory of a step (MiB); the gradients' relative difference (L2),
        over the whole image and without the pixels where a sample's rays differ between
        the sides (a ray along an edge, which the float64 leaf and Embree's float32 test
        decide differently; the primal images at the differential phase's seed differ
        there, by more than 1e-4).
        """, repeats=REPEATS, film=FILM, spp=SPP)
    text += '\n' + markdown_table(['N', 'update (s)', 'render (s)', 'backward (s)',
                                   'step (s)', 'step ratio', 'peak memory (MiB)',
                                   'gradient difference', 'pixels differing',
                                   'difference without them'], cost_rows)
    (output / f"{target_stem('gradients')}.md").write_text(text)
    print(text)
    return {'start_error': start_error, 'final_error': final_error,
            'differences': differences}
