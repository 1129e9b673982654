"""Checkpoint files: written atomically (a failed write keeps the previous file), checked to load with
weights_only before they are written, and read with clear errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from ofmpnet.checkpoint import check_plain, read_checkpoint, write_checkpoint
from ofmpnet.errors import CheckpointError


def test_round_trip_and_failed_write_keeps_the_previous_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    path = tmp_path / "last.ckpt"
    write_checkpoint({"state_dict": {"w": torch.arange(3.0)}, "step": 1}, path)
    assert read_checkpoint(path)["step"] == 1

    def crash(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", crash)
    with pytest.raises(OSError, match="disk full"):
        write_checkpoint({"state_dict": {}, "step": 2}, path)
    monkeypatch.undo()
    assert read_checkpoint(path)["step"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.ckpt"]  # no temporary left behind


def test_only_plain_contents_are_written(tmp_path: Path):
    check_plain({"a": [1, 2.0, "x", None, torch.zeros(1)], "b": {"c": torch.float32}}, "checkpoint")
    with pytest.raises(TypeError, match=r"checkpoint\['a'\]\[1\] is a \w*Path"):
        write_checkpoint({"state_dict": {}, "a": [1, Path("x")]}, tmp_path / "bad.ckpt")
    assert not (tmp_path / "bad.ckpt").exists()


def test_read_errors_name_the_file(tmp_path: Path):
    with pytest.raises(FileNotFoundError, match="missing.ckpt"):
        read_checkpoint(tmp_path / "missing.ckpt")
    truncated = tmp_path / "truncated.ckpt"
    write_checkpoint({"state_dict": {"w": torch.ones(1000)}}, truncated)
    truncated.write_bytes(truncated.read_bytes()[:500])
    with pytest.raises(CheckpointError, match="truncated.ckpt"):
        read_checkpoint(truncated)
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(bytes(range(256)) * 8)
    unreadable = r"garbage.ckpt is unreadable \(truncated, corrupt, or not a checkpoint\)$"
    with pytest.raises(CheckpointError, match=unreadable):
        read_checkpoint(garbage)
    other = tmp_path / "other.ckpt"
    torch.save({"weights": torch.ones(1)}, other)
    with pytest.raises(CheckpointError, match="not a checkpoint"):
        read_checkpoint(other)


def test_a_pickled_object_is_refused_as_code_not_called_corrupt(tmp_path: Path):
    hostile = tmp_path / "hostile.ckpt"
    torch.save({"state_dict": {}, "payload": Path("x")}, hostile)
    refusal = r"refusing to load .*hostile.ckpt: it holds a pickled pathlib\.\w*Path, which could run code"
    with pytest.raises(CheckpointError, match=refusal):
        read_checkpoint(hostile)
