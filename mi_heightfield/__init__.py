"""Mitsuba 3 height fields ray traced directly with maximum mipmaps (Tevs et al. 2008).

Importing the package selects a JIT variant (``llvm_ad_rgb`` unless one is set), checks
the LLVM that Dr.Jit loaded, and registers the ``heightfield`` shape plugin and the
``hf_path``, ``hf_volpath`` and ``hf_aov`` integrators.
"""

import sys
from pathlib import Path


def _run_as_command():
    """Whether this process is the package's command line: ``mi-heightfield``, or
    ``python -m mi_heightfield[.cli]``, whose ``argv[0]`` is ``-m`` while the package loads
    (as it is for any module run so; the interpreter's own arguments tell which, from
    Python 3.10: another program run with ``-m`` that imports the package is no command)."""
    name = Path(sys.argv[0]).name
    if name != '-m':
        return name in ('mi-heightfield', 'cli.py')
    given = getattr(sys, 'orig_argv', None)
    if given is None:  # Python 3.9
        return True
    option = next((i for i, argument in enumerate(given) if argument.startswith('-m')), None)
    if option is None:
        return False
    module = given[option][2:] or (given[option + 1] if option + 1 < len(given) else '')
    return module.split('.')[0] == __name__


try:
    from .runtime import VARIANT  # noqa: F401  (first: variant and LLVM check)
except ImportError as error:
    # runtime.RuntimeSetupError (its module did not load, so by name): the command line
    # says what is wrong in one line, as for any other error; a program that imports the
    # package gets the exception.
    if type(error).__name__ == 'RuntimeSetupError' and _run_as_command():
        sys.exit(f"mi-heightfield: {error}")
    raise

from .shape import HeightField, HeightFieldError, tensor, register
from .heightmap import HeightMapError
from .geotiff import GeoReference, georeference
from . import integrators
from .loading import load_dict, load_file

register()
integrators.register()

__all__ = ['GeoReference', 'HeightField', 'HeightFieldError', 'HeightMapError', 'georeference',
           'load_dict', 'load_file', 'tensor', 'VARIANT']
