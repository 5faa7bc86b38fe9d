"""Files replaced atomically: a reader (or a resumed render) sees the old file or the new
one, never a half-written one, whatever interrupts the writer; and the messages that say why
a file cannot be read, worded alike by every reader."""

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


def file_problem(path):
    """Why ``path`` cannot be opened as a file, as a sentence naming it (missing, a directory
    or not a regular file: a pipe or a device, which a reader would wait on), or None."""
    path = Path(path)
    if path.is_file():
        return None
    if path.is_dir():
        return f"{path} is a directory, not a file; check the path"
    if path.exists():
        return f"{path} is not a regular file (a pipe, socket or device); check the path"
    return f"{path} does not exist; check the path"


def unreadable(path, error):
    """The message for a file ``path`` whose reader failed with ``error``."""
    return (f"cannot read {path}: {error}; the file may be corrupt or not a valid "
            f"{Path(path).suffix.lower()} file")
