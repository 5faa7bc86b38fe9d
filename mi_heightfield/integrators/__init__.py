"""Integrators that see height fields: ``hf_path`` (path tracing) and ``hf_aov``."""

from . import hf_aov, hf_path


def register():
    hf_path.register()
    hf_aov.register()
