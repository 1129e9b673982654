"""Atomic file output: write to a temporary file beside the target, then rename it into place.

A write that fails for want of room (disk full, `ulimit -f`, quota) is a `WriteError` naming the file; an
interrupt (`ofmpnet.signals`) on the way removes the temporary file like any other failure.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from ofmpnet.errors import WriteError

# What a write fails with when there is no room for it.
NO_ROOM = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


def no_room_error(path: str | os.PathLike, error: BaseException) -> WriteError | None:
    """The WriteError naming `path` when a full disk or a file-size limit is behind `error` (itself, or what
    it was raised from or while handling: torch's writers wrap the OSError of a failed write in a
    RuntimeError), else None."""
    seen: set[int] = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, OSError) and error.errno in NO_ROOM:
            return WriteError(f"cannot write {path}: {error.strerror}")
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return None


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, durable: bool = False) -> Iterator[Path]:
    """Yields a temporary path in the target's folder; renames it to `path` only if the block succeeds,
    so readers never see a half-written file, and a failure (an interrupt too) leaves nothing behind. A
    write that finds no room is a WriteError naming `path`.

    `durable` flushes the file to disk before the rename (and the folder after it), so that a power loss
    cannot leave `path` pointing at data that never reached the disk; it costs an fsync, worth it for
    checkpoints, not for many small outputs."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    temp = None
    try:  # from the temporary file's creation on, so that an interrupt at any point removes it
        handle, temp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        os.close(handle)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(temp, 0o666 & ~umask)  # mkstemp's 0600 would hide the result from other users
        yield Path(temp)
        if durable:
            _fsync(temp)
        os.replace(temp, target)
        if durable and os.name == "posix":  # folders cannot be opened for fsync on Windows
            _fsync(target.parent)
    except Exception as error:
        full = no_room_error(target, error)
        if full is None:
            raise
        raise full from error
    finally:
        if temp is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(temp)


def _fsync(path: str | os.PathLike) -> None:
    """Flushes a file's or folder's data and metadata to disk."""
    handle = os.open(path, os.O_RDONLY)
    try:
        os.fsync(handle)
    finally:
        os.close(handle)
