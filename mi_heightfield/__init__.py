"""Mitsuba 3 height fields ray traced directly with maximum mipmaps (Tevs et al. 2008).

Importing the package selects a JIT variant (``llvm_ad_rgb`` unless one is set), checks
the LLVM that Dr.Jit loaded, and registers the ``heightfield`` shape plugin and the
``hf_path``, ``hf_volpath`` and ``hf_aov`` integrators.
"""

from .runtime import VARIANT  # noqa: F401  (first: variant and LLVM check)
from .shape import HeightField, HeightFieldError, tensor, register
from .heightmap import HeightMapError
from .geotiff import GeoReference, georeference
from . import integrators
from .loading import load_dict, load_file

register()
integrators.register()

__all__ = ['GeoReference', 'HeightField', 'HeightFieldError', 'HeightMapError', 'georeference',
           'load_dict', 'load_file', 'tensor', 'VARIANT']
