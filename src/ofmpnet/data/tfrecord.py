"""TFRecord files without TensorFlow: reading and atomic writing, plain or GZIP-compressed.

A TFRecord file is a sequence of records, each framed as

    uint64 length | uint32 masked_crc32c(length bytes) | payload | uint32 masked_crc32c(payload)

(little-endian), where masked_crc32c(x) = ((crc >> 15) | (crc << 17)) + 0xa282ead8 mod 2**32 of the
CRC-32C (Castagnoli) of x. A GZIP-compressed file is the same stream inside one or more gzip members.
"""

from __future__ import annotations

import dataclasses
import gzip
import logging
import os
import struct
import uuid
import zlib
from collections.abc import Generator, Iterable
from typing import BinaryIO, Literal

import crc32c

from ofmpnet.atomic import no_room_error
from ofmpnet.data.errors import ErrorPolicy, RecordError

logger = logging.getLogger(__name__)

Compression = Literal["auto", "gzip", "none"]
OnError = Literal["raise", "skip"]

_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_MASK_DELTA = 0xA282EAD8
_GZIP_MAGIC = b"\x1f\x8b"
_GZIP_SUFFIXES = (".gz", ".gzip")
# Payloads are read in pieces of at most this size, so a corrupt but CRC-consistent length in a gzip
# stream (whose uncompressed size is unknown in advance) cannot make us allocate its full value.
_READ_CHUNK = 1 << 24


def masked_crc32c(data: bytes) -> int:
    """TFRecord's masked CRC-32C of `data` (the mask keeps a CRC of CRC-bearing data well distributed)."""
    crc = crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def frame_record(payload: bytes) -> bytes:
    """One record as it lies in a plain TFRecord file: header, payload, footer."""
    length = struct.pack("<Q", len(payload))
    return length + _FOOTER.pack(masked_crc32c(length)) + payload + _FOOTER.pack(masked_crc32c(payload))


@dataclasses.dataclass(frozen=True, slots=True)
class Record:
    """One record's payload with where it lies: its index in the file and the byte offset of its header
    (in the uncompressed stream for GZIP files)."""

    index: int
    offset: int
    data: bytes


class TFRecordReader:
    """Iterates over the records of one TFRecord file, yielding `Record`s.

    The file is opened at construction, so a bad path fails at once. `compression="auto"` recognizes GZIP
    by its magic bytes (unless those bytes are also a valid plain record header), whatever the extension.
    A truncated or corrupt record raises `RecordError` naming the file, record index and byte offset;
    with `on_error="skip"` it is logged and counted in `skipped` instead (an `ErrorPolicy` given as on_error
    is used, and counts, as is: readers of several files share one). A bad payload CRC skips just that
    record; a bad length, a truncation or a corrupt gzip stream leaves no way to find the next record, so
    the rest of the file is skipped (and counted as one record).
    """

    def __init__(
        self, path: str | os.PathLike, *, compression: Compression = "auto", on_error: OnError | ErrorPolicy = "raise"
    ):
        self._policy = on_error if isinstance(on_error, ErrorPolicy) else ErrorPolicy(on_error, logger)
        if compression not in ("auto", "gzip", "none"):
            raise ValueError(f"compression must be 'auto', 'gzip' or 'none', got {compression!r}")
        self.path = os.fspath(path)
        self._file = _open_for_reading(self.path)
        try:
            self.compressed = compression == "gzip" or (compression == "auto" and _looks_gzipped(self._file))
        except OSError as error:
            self._file.close()
            raise RecordError(f"cannot read: {error}", path=self.path) from error
        self._records = _iterate(self._file, self.path, self.compressed, self._policy)

    @property
    def skipped(self) -> int:
        """Records skipped so far (skip mode; for a shared ErrorPolicy, by all its readers)."""
        return self._policy.skipped

    def __iter__(self) -> TFRecordReader:
        return self

    def __next__(self) -> Record:
        return next(self._records)

    def __enter__(self) -> TFRecordReader:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._records.close()
        self._file.close()


def _iterate(file: BinaryIO, path: str, compressed: bool, policy: ErrorPolicy) -> Generator[Record, None, None]:
    stream: BinaryIO | gzip.GzipFile = gzip.GzipFile(fileobj=file, mode="rb") if compressed else file
    # A plain file's size bounds every record, so a corrupt length is caught before any read.
    size = None if compressed else os.fstat(file.fileno()).st_size
    index = offset = 0
    try:
        while True:
            try:
                frame = _read_frame(stream, offset, size)
            except RecordError as error:
                policy.handle(error.locate(path, index, offset), "; the rest of the file is skipped too")
                return
            if frame is None:
                return
            payload, intact = frame
            if intact:
                yield Record(index, offset, payload)
            else:
                policy.handle(
                    RecordError("corrupt record payload (CRC mismatch)", path=path, index=index, offset=offset)
                )
            index += 1
            offset += _HEADER.size + len(payload) + _FOOTER.size
    finally:
        stream.close()
        file.close()


def _read_frame(stream: BinaryIO | gzip.GzipFile, offset: int, size: int | None) -> tuple[bytes, bool] | None:
    """Reads the record at `offset`: (payload, whether its CRC matches), or None at a clean end of file.

    Raises RecordError (located by the caller) where the framing itself is broken.
    """
    length = _read_length(stream, offset, size)
    if length is None:
        return None
    payload, footer = _read_checked(stream, length), _read_checked(stream, _FOOTER.size)
    if len(payload) < length or len(footer) < _FOOTER.size:
        raise RecordError(f"truncated record: it holds {length} payload bytes and a 4-byte CRC, the stream ends first")
    return payload, masked_crc32c(payload) == _FOOTER.unpack(footer)[0]


def _read_length(stream: BinaryIO | gzip.GzipFile, offset: int, size: int | None) -> int | None:
    """The payload length in the header of the record at `offset` (checked against its CRC and, for a plain
    file of `size` bytes, against the file's end), or None at a clean end of file; RecordError otherwise."""
    header = _read_checked(stream, _HEADER.size)
    if not header:
        return None
    if len(header) < _HEADER.size:
        raise RecordError(f"truncated record header ({len(header)} of {_HEADER.size} bytes)")
    length, length_crc = _HEADER.unpack(header)
    if masked_crc32c(header[:8]) != length_crc:
        raise RecordError("corrupt record length (length CRC mismatch)")
    if size is not None and offset + _HEADER.size + length + _FOOTER.size > size:
        raise RecordError(
            f"truncated record: it holds {length} payload bytes and a 4-byte CRC, "
            f"the file ends {size - offset - _HEADER.size} bytes after its header"
        )
    return length


def _read_checked(stream: BinaryIO | gzip.GzipFile, count: int) -> bytes:
    """`_read_up_to`, with a broken compressed stream reported as a RecordError."""
    try:
        return _read_up_to(stream, count)
    except (OSError, EOFError, zlib.error) as error:
        raise RecordError(f"unreadable or corrupt compressed stream: {error}") from error


def count_records(path: str | os.PathLike, *, compression: Compression = "auto") -> int:
    """The number of records in a TFRecord file, from its framing alone: a plain file's payloads are
    seeked past, not read (a gzip file is decompressed). Broken framing raises RecordError naming the
    file, record and offset."""
    path = os.fspath(path)
    with _open_for_reading(path) as file:
        compressed = compression == "gzip" or (compression == "auto" and _looks_gzipped(file))
        stream: BinaryIO | gzip.GzipFile = gzip.GzipFile(fileobj=file, mode="rb") if compressed else file
        size = None if compressed else os.fstat(file.fileno()).st_size
        count = offset = 0
        try:
            while (length := _read_length(stream, offset, size)) is not None:
                rest = length + _FOOTER.size
                if size is not None:  # checked against the file's end already
                    stream.seek(offset + _HEADER.size + rest)
                elif len(_read_checked(stream, rest)) < rest:  # a gzip stream's end is found by reading
                    raise RecordError(f"truncated record: it holds {length} payload bytes and a 4-byte CRC, "
                                      f"the stream ends first")
                offset += _HEADER.size + rest
                count += 1
        except RecordError as error:
            error.locate(path, count, offset)
            raise
        return count


def _read_up_to(stream: BinaryIO | gzip.GzipFile, count: int) -> bytes:
    """Reads `count` bytes, fewer only at end of file, in bounded pieces."""
    if count <= _READ_CHUNK:
        return stream.read(count)
    pieces = []
    while count > 0:
        piece = stream.read(min(count, _READ_CHUNK))
        if not piece:
            break
        pieces.append(piece)
        count -= len(piece)
    return b"".join(pieces)


def _open_for_reading(path: str) -> BinaryIO:
    try:
        return open(path, "rb")
    except OSError as error:
        raise RecordError(f"cannot open: {error.strerror or error}", path=path) from error


def _looks_gzipped(file: BinaryIO) -> bool:
    """True for a gzip stream: the magic bytes, which a plain file could only show by chance, and not a
    valid plain record header (a length CRC that matches by chance is a 1 in 2**32 event)."""
    head = file.read(_HEADER.size)
    file.seek(0)
    if not head.startswith(_GZIP_MAGIC):
        return False
    if len(head) == _HEADER.size:
        length, length_crc = _HEADER.unpack(head)
        return masked_crc32c(head[:8]) != length_crc
    return True


class TFRecordWriter:
    """Writes records to a TFRecord file atomically: into a temporary file beside it, moved into place by
    `os.replace` only when `close()` succeeds, so a crash or an error never leaves a half-written shard. A
    write that finds no room is a WriteError naming the file, as `atomic_path`'s are.

    Use it as a context manager: leaving the block through an exception discards the temporary file.
    `compression="auto"` compresses with GZIP when the path ends in .gz or .gzip.
    """

    def __init__(self, path: str | os.PathLike, *, compression: Compression = "auto"):
        if compression not in ("auto", "gzip", "none"):
            raise ValueError(f"compression must be 'auto', 'gzip' or 'none', got {compression!r}")
        self.path = os.fspath(path)
        self.compressed = compression == "gzip" or (
            compression == "auto" and self.path.lower().endswith(_GZIP_SUFFIXES)
        )
        self.count = 0
        directory, name = os.path.split(os.path.abspath(self.path))
        self._temp_path = os.path.join(directory, f".{name}.{uuid.uuid4().hex}.tmp")
        try:
            self._file: BinaryIO | None = open(self._temp_path, "xb")
        except OSError as error:
            raise RecordError(f"cannot create: {error.strerror or error}", path=self.path) from error
        try:
            # No file name and a zero mtime in the gzip header: the same records give the same bytes.
            self._stream: BinaryIO | gzip.GzipFile = (
                gzip.GzipFile(filename="", mode="wb", fileobj=self._file, mtime=0) if self.compressed else self._file
            )
        except BaseException:  # an interrupt before the `with` block holds the writer: nothing may stay
            self.abort()
            raise

    def write(self, payload: bytes) -> None:
        """Appends one record."""
        if self._file is None:
            raise ValueError(f"{self.path}: writer is closed")
        try:
            self._stream.write(frame_record(payload))
        except OSError as error:
            self.abort()
            raise no_room_error(self.path, error) or RecordError(
                f"cannot write: {error.strerror or error}", path=self.path) from error
        self.count += 1

    def close(self) -> None:
        """Finishes the file and moves it into place (flushed to disk first)."""
        if self._file is None:
            return
        try:
            if self._stream is not self._file:
                self._stream.close()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self._temp_path, self.path)
        except BaseException as error:  # an interrupt too (fsync is slow): no temporary file stays behind
            self.abort()
            if not isinstance(error, OSError):
                raise
            raise no_room_error(self.path, error) or RecordError(
                f"cannot write: {error.strerror or error}", path=self.path) from error
        self._file = None

    def abort(self) -> None:
        """Discards everything written; the destination is left as it was."""
        if self._file is None:
            return
        file, self._file = self._file, None
        try:
            file.close()
        finally:
            if os.path.exists(self._temp_path):
                os.unlink(self._temp_path)

    def __enter__(self) -> TFRecordWriter:
        return self

    def __exit__(self, exc_type: type | None, *exc_info: object) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def write_records(path: str | os.PathLike, payloads: Iterable[bytes], *, compression: Compression = "auto") -> int:
    """Writes `payloads` as one TFRecord file, atomically; returns the number of records."""
    with TFRecordWriter(path, compression=compression) as writer:
        for payload in payloads:
            writer.write(payload)
    return writer.count


__all__ = [
    "Compression", "OnError", "Record", "TFRecordReader", "TFRecordWriter",
    "frame_record", "masked_crc32c", "write_records",
]
