"""Files replaced atomically: a reader (or a resumed render) sees the old file or the new
one, never a half-written one, whatever interrupts the writer."""

import os
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path):
    """A temporary name beside ``path`` (same folder, same suffix, so that writers that
    choose the format by suffix work) to write to; moved onto ``path`` when the block
    ends without an exception, removed otherwise."""
    path = Path(path)
    temporary = path.with_name(f'.{path.stem}.{os.getpid()}.partial{path.suffix}')
    try:
        yield temporary
        os.replace(temporary, path)
    finally:
        temporary.unlink(missing_ok=True)
