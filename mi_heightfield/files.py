"""Files replaced atomically: a reader (or a resumed render) sees the old file or the new
one, never a half-written one, whatever interrupts the writer; files one process at a time
may write (a lock the system releases when its holder ends, however it ends); and the
messages that say why a file cannot be read, worded alike by every reader."""

import fcntl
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


class InUse(RuntimeError):
    """Another process holds the lock a writer asked for."""


@contextmanager
def exclusive_lock(path, busy):
    """Hold an exclusive lock on the file ``path`` (created if missing) for the block, and
    remove the file at its end; raise :class:`InUse` with the message ``busy`` at once if
    another process holds it.
    A lock file left by a process that was killed is no obstacle: the lock (``flock``) ends
    with the process, and the file is taken over."""
    path = Path(path)
    while True:
        descriptor = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(descriptor)
            raise InUse(busy) from None
        try:  # the holder before may have removed the file after this one opened it
            if os.path.samestat(os.fstat(descriptor), os.stat(path)):
                break
        except FileNotFoundError:
            pass
        os.close(descriptor)
    try:
        yield path
    finally:
        path.unlink(missing_ok=True)
        os.close(descriptor)


@contextmanager
def folder_for(path):
    """Make the folders ``path`` needs for the block, and remove again those it made that
    are still empty at its end (a render that failed, say, before it wrote anything)."""
    missing = [folder for folder in Path(path).parents if not folder.exists()]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    try:
        yield
    finally:
        for folder in missing:  # the deepest first
            try:
                folder.rmdir()
            except OSError:  # it holds files: the output, a checkpoint
                break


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
