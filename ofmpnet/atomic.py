"""Atomic file output: write to a temporary file beside the target, then rename it into place."""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, *, durable: bool = False) -> Iterator[Path]:
    """Yields a temporary path in the target's folder; renames it to `path` only if the block succeeds,
    so readers never see a half-written file, and a failure leaves nothing behind.

    `durable` flushes the file to disk before the rename (and the folder after it), so that a power loss
    cannot leave `path` pointing at data that never reached the disk; it costs an fsync, worth it for
    checkpoints, not for many small outputs."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    handle, temp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(handle)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(temp, 0o666 & ~umask)  # mkstemp's 0600 would hide the result from other users
    try:
        yield Path(temp)
        if durable:
            _fsync(temp)
        os.replace(temp, target)
        if durable and os.name == "posix":  # folders cannot be opened for fsync on Windows
            _fsync(target.parent)
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temp)


def _fsync(path: str | os.PathLike) -> None:
    """Flushes a file's or folder's data and metadata to disk."""
    handle = os.open(path, os.O_RDONLY)
    try:
        os.fsync(handle)
    finally:
        os.close(handle)
