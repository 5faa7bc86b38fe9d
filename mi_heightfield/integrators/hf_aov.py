from __future__ import annotations  # Delayed parsing of type annotations

import drjit as dr
import mitsuba as mi

from .common import HeightFieldIntegrator
from ..parameters import ParameterError, string_parameter

#: AOV type -> channel suffixes, as in Mitsuba's ``aov`` integrator.
AOV_CHANNELS = {
    'albedo': ('R', 'G', 'B'),
    'depth': ('T',),
    'position': ('X', 'Y', 'Z'),
    'uv': ('U', 'V'),
    'geo_normal': ('X', 'Y', 'Z'),
    'sh_normal': ('X', 'Y', 'Z'),
    'dp_du': ('X', 'Y', 'Z'),
    'dp_dv': ('X', 'Y', 'Z'),
    'duv_dx': ('U', 'V'),
    'duv_dy': ('U', 'V'),
    'prim_index': ('I',),
    'shape_index': ('I',),
}


def parse_aovs(spec):
    """``"name:type,..."`` -> list of ``(name, type)``; unknown types are an error."""
    pairs = []
    for token in (t.strip() for t in spec.split(',') if t.strip()):
        name, _, kind = token.partition(':')
        if not name or kind not in AOV_CHANNELS:
            raise ValueError(f"hf_aov: invalid AOV '{token}'; use <name>:<type> with a type among "
                             f"{', '.join(AOV_CHANNELS)}")
        pairs.append((name, kind))
    if not pairs:
        raise ValueError("hf_aov: 'aovs' lists no AOV, e.g. aovs='dd.y:depth,nn:sh_normal'")
    return pairs


def aov_values(kind, si, ray):
    """The channels of AOV ``kind`` at ``si`` (zeros where the ray missed)."""
    if kind == 'albedo':  # as sRGB, converted as Mitsuba's aov converts it
        albedo = mi.unpolarized_spectrum(si.bsdf(ray).eval_diffuse_reflectance(si, si.is_valid()))
        if mi.is_monochromatic:
            rgb = mi.Color3f(albedo[0])
        elif mi.is_spectral:  # over the density the sensor drew the wavelengths with
            pdf = mi.pdf_rgb_spectrum(si.wavelengths)
            rgb = mi.spectrum_to_srgb(albedo * dr.select(pdf != 0, dr.rcp(pdf), 0),
                                      si.wavelengths, si.is_valid())
        else:
            rgb = mi.Color3f(albedo)
        return list(dr.select(si.is_valid(), rgb, 0))
    if kind == 'depth':
        return [dr.select(si.is_valid(), si.t, 0)]
    if kind == 'prim_index':
        return [mi.Float(si.prim_index)]
    if kind == 'shape_index':
        return [mi.Float(dr.reinterpret_array(mi.UInt32, si.shape))]
    field = {'position': si.p, 'uv': si.uv, 'geo_normal': si.n, 'sh_normal': si.sh_frame.n,
             'dp_du': si.dp_du, 'dp_dv': si.dp_dv, 'duv_dx': si.duv_dx,
             'duv_dy': si.duv_dy}[kind]
    return list(field)


class HeightFieldAOVIntegrator(HeightFieldIntegrator):
    r"""
    .. _integrator-hf_aov:

    Arbitrary output variables that see height fields (:monosp:`hf_aov`)
    ----------------------------------------------------------------------

    .. pluginparameters::

     * - aovs
       - |string|
       - Comma-separated ``<name>:<type>`` pairs, as for Mitsuba's ``aov``: types
         ``albedo``, ``depth``, ``position``, ``uv``, ``geo_normal``, ``sh_normal``,
         ``dp_du``, ``dp_dv``, ``duv_dx``, ``duv_dy``, ``prim_index``, ``shape_index``.

    The first surface seen by each camera ray, over Mitsuba's shapes and every
    ``heightfield``, written with the channel names and conventions of Mitsuba's ``aov``
    integrator (``<name>.T`` for depth, ``.X .Y .Z``, ``.U .V``, ``.I``; zeros where the
    ray escapes, and only the AOV channels in the image), so images compare pixel by pixel
    with ``aov`` on a tessellated mesh. ``duv_dx`` and ``duv_dy`` are the uv's partials
    over the film, from the camera ray's differentials (scaled by ``spp^-1/2``, as
    Mitsuba's render loop scales them) and the surface's ``dp_du`` and ``dp_dv``, as
    ``aov`` computes them. ``sh_normal`` is the surface's shading normal: Mitsuba 3.9.1's
    ``aov`` reports the BSDF's shading frame, which a ``normalmap`` or ``bumpmap``
    perturbs, and which its Python bindings do not expose.

    .. tabs::

        .. code-tab:: python

            'type': 'hf_aov',
            'aovs': 'dd.y:depth,nn:sh_normal,uv:uv'
    """

    name = 'hf_aov'

    def __init__(self, props=mi.Properties()):
        super().__init__(props)
        self.aovs = parse_aovs(string_parameter(props, self.name, 'aovs', ''))
        #: Some AOV needs the uv's partials over the film (zeros where rays escape, as
        #: every AOV: Mitsuba's aov computes them from its zeroed misses, as NaN).
        self.uv_partials = any(kind in ('duv_dx', 'duv_dy') for _, kind in self.aovs)
        nested = [key for key in props.keys() if isinstance(props[key], mi.Integrator)]
        if nested:  # Mitsuba's aov can nest one; its "unreferenced property" said nothing
            raise ParameterError(f"{self.name}: renders AOVs alone and takes no nested "
                                 f"integrator (got '{nested[0]}'); render the image with "
                                 f"hf_path and the AOVs with hf_aov, in two renders")


    def sample(self, scene, sampler, ray, medium=None, active=True):
        si = self.geometry(scene).ray_intersect(mi.Ray3f(ray), active)
        valid = si.is_valid()
        if self.uv_partials:  # ``ray`` is the sensor's RayDifferential3f
            si.compute_uv_partials(ray)
        si = dr.select(valid, si, dr.zeros(mi.SurfaceInteraction3f))  # as Mitsuba's aov
        values = [value for _, kind in self.aovs for value in aov_values(kind, si, ray)]
        return mi.Spectrum(0), valid, values

    def render(self, scene, sensor=0, seed=0, spp=0, develop=True, evaluate=True):
        """Render, and keep only the AOV channels (as Mitsuba's ``aov`` returns them)."""
        image = super().render(scene, sensor, seed, spp, develop, evaluate)
        return self.image_channels(image) if develop else image

    def image_channels(self, image):
        """Only the AOV channels, as Mitsuba's ``aov`` returns them (and as a differentiated
        render's gradient image must be shaped)."""
        channels = len(self.aov_names())
        return image[:, :, image.shape[2] - channels:]

    def aov_names(self):
        return [f"{name}.{channel}" for name, kind in self.aovs for channel in AOV_CHANNELS[kind]]

    def to_string(self):
        return f"HeightFieldAOVIntegrator[aovs={self.aov_names()}]"


def register():
    mi.register_integrator('hf_aov', lambda props: HeightFieldAOVIntegrator(props))
