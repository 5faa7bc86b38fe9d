"""``python -m mi_heightfield``: the ``mi-heightfield`` command (:mod:`mi_heightfield.cli`),
where pip's console script is not on the path (a clone on ``PYTHONPATH``, say)."""

import sys

from .cli import main

sys.exit(main())
