"""Integrators that see height fields: ``hf_path`` (path tracing), ``hf_volpath``
(volumetric path tracing) and ``hf_aov``."""

from . import hf_aov, hf_path, hf_volpath


def register():
    hf_path.register()
    hf_volpath.register()
    hf_aov.register()
