"""TFRecord framing: round trips, compression detection, corruption and truncation, skip mode, atomic writes."""

from __future__ import annotations

import gzip
import logging
import os
import struct

import pytest

from ofmpnet.data import (
    RecordError,
    TFRecordReader,
    TFRecordWriter,
    tfrecord,
    write_records,
)
from ofmpnet.data.tfrecord import frame_record, masked_crc32c

PAYLOADS = [b"", b"a", b"hello world" * 50, bytes(range(256)) * 40]


def read_all(path, **options) -> list[bytes]:
    return [record.data for record in TFRecordReader(path, **options)]


def offsets(payloads: list[bytes]) -> list[int]:
    starts, position = [], 0
    for payload in payloads:
        starts.append(position)
        position += 16 + len(payload)
    return starts


def test_masked_crc_and_framing_follow_the_tfrecord_layout():
    assert masked_crc32c(b"") == 0xA282EAD8  # crc32c("") is 0, so only the mask's delta remains
    crc = 0xE3069283  # crc32c(b"123456789"), the Castagnoli check value
    assert masked_crc32c(b"123456789") == ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF
    framed = frame_record(b"abc")
    assert struct.unpack("<Q", framed[:8]) == (3,)
    assert struct.unpack("<I", framed[8:12]) == (masked_crc32c(framed[:8]),)
    assert framed[12:15] == b"abc"
    assert struct.unpack("<I", framed[15:]) == (masked_crc32c(b"abc"),)


@pytest.mark.parametrize("name, compression", [("a.tfrecord", "auto"), ("a.tfrecord.gz", "auto"), ("a.bin", "gzip")])
def test_round_trip(tmp_path, name, compression):
    path = tmp_path / name
    assert write_records(path, PAYLOADS, compression=compression) == len(PAYLOADS)
    records = list(TFRecordReader(path))
    assert [r.data for r in records] == PAYLOADS
    assert [r.index for r in records] == list(range(len(PAYLOADS)))
    assert [r.offset for r in records] == offsets(PAYLOADS)
    is_gzip = path.read_bytes()[:2] == b"\x1f\x8b"
    assert is_gzip == (name.endswith(".gz") or compression == "gzip")


def test_compression_is_detected_by_content_not_name(tmp_path):
    plain_named_gz = tmp_path / "plain.gz"
    write_records(plain_named_gz, PAYLOADS, compression="none")
    gzip_named_plain = tmp_path / "gzipped.tfrecord"
    write_records(gzip_named_plain, PAYLOADS, compression="gzip")
    assert read_all(plain_named_gz) == PAYLOADS
    assert read_all(gzip_named_plain) == PAYLOADS
    assert read_all(gzip_named_plain, compression="gzip") == PAYLOADS


def test_plain_file_starting_with_the_gzip_magic_is_read_as_plain(tmp_path):
    payload = b"x" * 0x8B1F  # the length's first two bytes are 1f 8b
    path = tmp_path / "magic.tfrecord"
    write_records(path, [payload])
    assert path.read_bytes()[:2] == b"\x1f\x8b"
    assert read_all(path) == [payload]


def test_gzip_writes_are_reproducible(tmp_path):
    write_records(tmp_path / "a.gz", PAYLOADS)
    write_records(tmp_path / "b.gz", PAYLOADS)
    assert (tmp_path / "a.gz").read_bytes() == (tmp_path / "b.gz").read_bytes()


def test_large_payloads_are_read_in_pieces(tmp_path, monkeypatch):
    monkeypatch.setattr(tfrecord, "_READ_CHUNK", 7)
    for name in ("p.tfrecord", "p.tfrecord.gz"):
        write_records(tmp_path / name, PAYLOADS)
        assert read_all(tmp_path / name) == PAYLOADS


def test_empty_file_has_no_records(tmp_path):
    (tmp_path / "empty.tfrecord").write_bytes(b"")
    assert read_all(tmp_path / "empty.tfrecord") == []


def corrupt(tmp_path, position: int, name: str = "bad.tfrecord"):
    """PAYLOADS written plainly with one byte flipped at `position`."""
    data = bytearray(b"".join(frame_record(p) for p in PAYLOADS))
    data[position] ^= 0x40
    path = tmp_path / name
    path.write_bytes(bytes(data))
    return path


# Byte positions inside record 2 (offset 30): its length, its length CRC, its payload, its payload CRC.
RECORD2 = offsets(PAYLOADS)[2]


@pytest.mark.parametrize(
    "position, reason",
    [
        (RECORD2 + 1, "corrupt record length"),
        (RECORD2 + 9, "corrupt record length"),
        (RECORD2 + 12 + 100, "corrupt record payload"),
        (RECORD2 + 12 + len(PAYLOADS[2]) + 2, "corrupt record payload"),
    ],
    ids=["length", "length-crc", "payload", "payload-crc"],
)
def test_corruption_raises_with_file_index_and_offset(tmp_path, position, reason):
    path = corrupt(tmp_path, position)
    reader = TFRecordReader(path)
    assert next(reader).data == PAYLOADS[0]
    assert next(reader).data == PAYLOADS[1]
    with pytest.raises(RecordError, match=reason) as caught:
        next(reader)
    message = str(caught.value)
    assert str(path) in message and "record 2" in message and f"byte offset {RECORD2}" in message
    assert (caught.value.path, caught.value.index, caught.value.offset) == (str(path), 2, RECORD2)


@pytest.mark.parametrize("keep", [RECORD2 + 5, RECORD2 + 12, RECORD2 + 12 + 100, RECORD2 + 12 + len(PAYLOADS[2]) + 1])
def test_truncation_raises_with_file_index_and_offset(tmp_path, keep):
    data = b"".join(frame_record(p) for p in PAYLOADS)
    path = tmp_path / "cut.tfrecord"
    path.write_bytes(data[:keep])
    with pytest.raises(RecordError, match="truncated") as caught:
        read_all(path)
    assert f"{path}, record 2, byte offset {RECORD2}" in str(caught.value)


def test_truncated_gzip_raises(tmp_path):
    path = tmp_path / "cut.tfrecord.gz"
    write_records(path, PAYLOADS)
    path.write_bytes(path.read_bytes()[:-30])
    with pytest.raises(RecordError, match=str(path)):
        read_all(path)


def test_corrupt_gzip_stream_raises(tmp_path):
    path = tmp_path / "bad.tfrecord.gz"
    data = bytearray(gzip.compress(b"".join(frame_record(p) for p in PAYLOADS)))
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(RecordError, match=str(path)):
        read_all(path)


def test_skip_mode_skips_a_bad_payload_and_continues(tmp_path, caplog):
    path = corrupt(tmp_path, RECORD2 + 12 + 100)
    with caplog.at_level(logging.WARNING, logger="ofmpnet.data.tfrecord"):
        reader = TFRecordReader(path, on_error="skip")
        records = list(reader)
    assert [r.data for r in records] == [PAYLOADS[0], PAYLOADS[1], PAYLOADS[3]]
    assert [r.index for r in records] == [0, 1, 3]
    assert reader.skipped == 1
    assert "record 2" in caplog.text and "corrupt record payload" in caplog.text


def test_skip_mode_stops_at_a_bad_length(tmp_path, caplog):
    path = corrupt(tmp_path, RECORD2 + 1)
    with caplog.at_level(logging.WARNING):
        reader = TFRecordReader(path, on_error="skip")
        assert [r.data for r in reader] == PAYLOADS[:2]
    assert reader.skipped == 1
    assert "rest of the file" in caplog.text


def test_bad_paths_raise_record_errors_naming_them(tmp_path):
    with pytest.raises(RecordError, match="missing.tfrecord"):
        TFRecordReader(tmp_path / "missing.tfrecord")
    with pytest.raises(RecordError, match=str(tmp_path)):
        TFRecordReader(tmp_path)
    with pytest.raises(RecordError, match="no-such-dir"):
        TFRecordWriter(tmp_path / "no-such-dir" / "out.tfrecord")


def test_invalid_options_are_rejected(tmp_path):
    write_records(tmp_path / "a.tfrecord", PAYLOADS)
    with pytest.raises(ValueError, match="on_error"):
        TFRecordReader(tmp_path / "a.tfrecord", on_error="ignore")
    with pytest.raises(ValueError, match="compression"):
        TFRecordWriter(tmp_path / "b.tfrecord", compression="zlib")


def test_writer_is_atomic(tmp_path):
    path = tmp_path / "shard.tfrecord"
    write_records(path, [b"old"])
    with pytest.raises(RuntimeError):
        with TFRecordWriter(path) as writer:
            writer.write(b"new")
            raise RuntimeError("crash mid-write")
    assert read_all(path) == [b"old"]
    fresh = tmp_path / "fresh.tfrecord"
    with pytest.raises(RuntimeError):
        with TFRecordWriter(fresh) as writer:
            writer.write(b"new")
            assert not fresh.exists()  # nothing at the destination while writing
            raise RuntimeError("crash mid-write")
    assert not fresh.exists()
    assert sorted(os.listdir(tmp_path)) == ["shard.tfrecord"]  # no temporary file left behind


@pytest.mark.parametrize("where", ["fsync", "gzip header"])
def test_an_interrupt_while_the_writer_finishes_or_starts_leaves_no_temporary_file(tmp_path, monkeypatch, where):
    """A stop signal lands where the process is slow: in close()'s fsync (SIGTERM to a pool worker, Ctrl-C), or
    as the writer is made, before the `with` block holds it. Either way the destination is left as it was."""
    path = tmp_path / "shard.tfrecord.gz"
    write_records(path, [b"old"])

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    if where == "fsync":
        monkeypatch.setattr(os, "fsync", interrupted)
    else:
        monkeypatch.setattr("ofmpnet.data.tfrecord.gzip.GzipFile", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with TFRecordWriter(path) as writer:
            writer.write(b"new")
    monkeypatch.undo()
    assert read_all(path) == [b"old"]
    assert sorted(os.listdir(tmp_path)) == ["shard.tfrecord.gz"]


def test_an_interrupt_anywhere_in_atomic_path_leaves_no_temporary_file(tmp_path, monkeypatch):
    from ofmpnet.atomic import atomic_path

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "chmod", interrupted)  # between the temporary file's creation and the block
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(tmp_path / "out.txt") as temp:
            temp.write_text("never")
    monkeypatch.undo()
    assert os.listdir(tmp_path) == []


def test_writer_rejects_writes_after_close(tmp_path):
    writer = TFRecordWriter(tmp_path / "a.tfrecord")
    writer.close()
    with pytest.raises(ValueError, match="closed"):
        writer.write(b"x")
