"""Error types of the data layer: one base class, so callers can catch every data problem at once."""

from __future__ import annotations

import logging
import os

from ofmpnet.errors import OfmpnetError


class OfmpnetDataError(OfmpnetError):
    """Base of every error the data layer raises on bad input.

    It carries where the problem is (file, record index, byte offset) when known; readers fill the
    location in as the error passes through them, so a message names the exact record at fault.
    """

    def __init__(
        self,
        message: str,
        *,
        path: str | os.PathLike | None = None,
        index: int | None = None,
        offset: int | None = None,
    ) -> None:
        super().__init__(message)
        self.message = message
        self.path = None if path is None else os.fspath(path)
        self.index = index
        self.offset = offset

    def locate(
        self, path: str | os.PathLike | None = None, index: int | None = None, offset: int | None = None
    ) -> OfmpnetDataError:
        """Fills in the parts of the location that are still unknown; returns self for `raise err.locate(...)`."""
        if self.path is None and path is not None:
            self.path = os.fspath(path)
        if self.index is None:
            self.index = index
        if self.offset is None:
            self.offset = offset
        return self

    def __str__(self) -> str:
        where = []
        if self.path is not None:
            where.append(self.path)
        if self.index is not None:
            where.append(f"record {self.index}")
        if self.offset is not None:
            where.append(f"byte offset {self.offset}")
        return f"{', '.join(where)}: {self.message}" if where else self.message

    def __reduce__(self):  # keeps the location when the error crosses a process boundary (DataLoader workers)
        return (_rebuild, (type(self), self.message, self.path, self.index, self.offset))


def _rebuild(cls: type, message: str, path: str | None, index: int | None, offset: int | None) -> OfmpnetDataError:
    return cls(message, path=path, index=index, offset=offset)


class RecordError(OfmpnetDataError):
    """A TFRecord file cannot be read: missing file, truncated or corrupt record (bad length or CRC)."""


class ErrorPolicy:
    """What a reader does with a bad record: raise its error (on_error="raise"), or log it and count it in
    `skipped` ("skip").

    Readers share one with their record generator instead of handing the generator themselves, so no
    reference cycle keeps an open file alive until the garbage collector runs.
    """

    def __init__(self, on_error: str, logger: logging.Logger):
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        self.on_error = on_error
        self.logger = logger
        self.skipped = 0

    def handle(self, error: OfmpnetDataError, note: str = "", *, count: bool = True) -> None:
        """Raises `error`, or logs it (adding `note`) and counts it unless `count` is False."""
        if self.on_error == "raise":
            raise error
        self.skipped += count
        self.logger.warning("skipped: %s%s", error, note)
