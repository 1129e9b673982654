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


def test_a_flipped_bit_in_the_weights_fails_its_crc(tmp_path: Path):
    path = tmp_path / "flipped.ckpt"
    write_checkpoint({"state_dict": {"w": torch.ones(10_000)}}, path)
    damaged = bytearray(path.read_bytes())
    damaged[damaged.find(torch.ones(100).numpy().tobytes()) + 5] ^= 0x10  # inside w's storage
    path.write_bytes(bytes(damaged))
    with pytest.raises(CheckpointError, match=r"flipped.ckpt is corrupt: its record '.*data/0' fails its CRC check"):
        read_checkpoint(path)


def small_model_checkpoint(edit) -> dict:
    from ofmpnet import models

    torch.manual_seed(0)
    model = models.create("ofmpnet_unext", preset="small")
    state = {f"model.{key}": value for key, value in model.state_dict().items()}
    checkpoint = {"state_dict": state, "hyper_parameters": {"model": {"name": "ofmpnet_unext", "preset": "small"}}}
    edit(checkpoint)
    return checkpoint


WEIGHT = "model.conv_stages.0.0.weight"
WEIGHT_CASES = {
    "half": (lambda c: c["state_dict"].update({WEIGHT: c["state_dict"][WEIGHT].half()}), None),
    "integers": (lambda c: c["state_dict"].update({WEIGHT: c["state_dict"][WEIGHT].long()}),
                 rf"\['{WEIGHT}'\] is torch.int64; model UNeXt holds torch.float32 there"),
    "nan": (lambda c: c["state_dict"][WEIGHT].view(-1).__setitem__(0, float("nan")),
            rf"\['{WEIGHT}'\] holds NaN or inf \(saved from a run that diverged\?\)"),
    "shape": (lambda c: c["state_dict"].update({WEIGHT: c["state_dict"][WEIGHT][None]}),
              rf"\['{WEIGHT}'\] is \[1, \d+, \d+, 3, 3\]; model UNeXt holds \[\d+, \d+, 3, 3\] there"),
    "not a tensor": (lambda c: c["state_dict"].update({WEIGHT: [1.0]}), rf"\['{WEIGHT}'\] is a list, not a tensor"),
    "missing": (lambda c: c["state_dict"].pop(WEIGHT), r"do not fit model UNeXt: 1 \(conv_stages.0.0.weight\) "
                r"missing, 0 unexpected \(another model's\?\)"),
    "another model's": (lambda c: c["hyper_parameters"]["model"].update(name="ofmpnet_swin_t"),
                        r"do not fit model OFMPNetSwin: \d+ \(.*, \.\.\.\) missing, \d+ \(.*\) unexpected"),
    "overrides": (lambda c: c["hyper_parameters"]["model"].update(overrides="wide"),
                  r"\['overrides'\] must map option names to values \(it is a str\)"),
    "hyper_parameters": (lambda c: c.update(hyper_parameters=[1]), r"does not name its model"),
}


@pytest.mark.parametrize("case", sorted(WEIGHT_CASES))
def test_weights_that_do_not_fit_are_named(tmp_path: Path, case: str):
    from ofmpnet.inference import load_model

    edit, message = WEIGHT_CASES[case]
    path = tmp_path / "edited.ckpt"
    torch.save(small_model_checkpoint(edit), path)
    if message is None:  # a half-precision copy of float weights loads as the model's float32
        assert load_model(path).conv_stages[0][0].weight.dtype == torch.float32
    else:
        with pytest.raises(CheckpointError, match=rf"edited.ckpt.*{message}"):
            load_model(path)
