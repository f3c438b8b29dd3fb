"""One process per directory: an advisory lock on ``<directory>/.lock`` (``fcntl.flock``, POSIX).

Examples:
    >>> import tempfile
    >>> with lock_directory(tempfile.mkdtemp(), "run directory") as path:
    ...     path.name
    '.lock'
"""
from __future__ import annotations

import errno
import fcntl
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["lock_directory"]

LOCK_FILE = ".lock"


@contextmanager
def lock_directory(directory: str | Path, what: str = "directory", hint: str = "") -> Iterator[Path]:
    """Holds ``<directory>/.lock`` (creating the directory) for the ``with`` block.

    The lock file records the holder's PID. The kernel releases the lock when its holder exits,
    kill -9 included, so the lock file of a dead process is simply taken over. A process asking
    again for a lock it holds (nested use) goes on. Under ``torchrun`` rank 0 holds it for its
    peers (``RANK`` > 0 goes on without it).

    Args:
        directory: the directory to lock.
        what: what the directory is, for the message (``"run directory"``, ``"dataset directory"``).
        hint: appended to the refusal's message (e.g. how to share the directory instead).

    Raises:
        BlockingIOError: (an ``OSError``) at once if another process holds the lock:
            ``"<what> <directory> in use by PID <pid>"``.
        OSError: if the directory cannot be created or written (a file, a read-only filesystem).
    """
    directory = Path(directory)
    path = directory / LOCK_FILE
    if int(os.environ.get("RANK", "0")) > 0:  # a torchrun peer: rank 0 holds the lock for the group
        yield path
        return
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:  # a file, a read-only filesystem, no permission
        raise OSError(e.errno, f"{what} {directory} cannot be used ({e.strerror}: {e.filename}); "
                      "choose another") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip()
            if holder == str(os.getpid()):  # nested: this process holds it already
                yield path
                return
            raise BlockingIOError(errno.EAGAIN, f"{what} {directory} in use by PID {holder or '?'}: wait for "
                                  "that process to finish (or stop it), or use another directory" + hint) from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        os.close(fd)  # releases the lock if this call took it
