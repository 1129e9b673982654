"""Checkpoints: round trip, exact resume, weights_only safety, atomicity under SIGKILL, best tracking."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from ofmpnet import checkpoint as ckpt
from ofmpnet.checkpoint import CheckpointError, CheckpointManager, load_checkpoint, save_checkpoint

REPO = Path(__file__).resolve().parents[1]


def tiny_model() -> nn.Module:
    return nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Dropout(0.3), nn.Linear(16, 2))


def make_training(seed: int) -> tuple[nn.Module, torch.optim.Optimizer, torch.optim.lr_scheduler.StepLR]:
    torch.manual_seed(seed)
    model = tiny_model()
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    return model, optimizer, torch.optim.lr_scheduler.StepLR(optimizer, step_size=2, gamma=0.5)


def train(model: nn.Module, optimizer: torch.optim.Optimizer, scheduler, steps: int) -> None:
    """Steps that draw from every global RNG: torch (data, dropout), numpy and Python's `random`."""
    model.train()
    for _ in range(steps):
        inputs = torch.randn(8, 6) * float(np.random.uniform(0.5, 1.5)) + random.random()
        loss = model(inputs).pow(2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        scheduler.step()


def assert_same_training(a: tuple, b: tuple) -> None:
    (model_a, optimizer_a, scheduler_a), (model_b, optimizer_b, scheduler_b) = a, b
    for (name, pa), (_, pb) in zip(model_a.state_dict().items(), model_b.state_dict().items()):
        assert torch.equal(pa, pb), name
    state_a, state_b = optimizer_a.state_dict(), optimizer_b.state_dict()
    assert state_a["param_groups"] == state_b["param_groups"]
    for index, entry in state_a["state"].items():
        for key, value in entry.items():
            assert torch.equal(value, state_b["state"][index][key]), (index, key)
    assert scheduler_a.state_dict() == scheduler_b.state_dict()


def test_round_trip(tmp_path):
    saved = make_training(0)
    train(*saved, steps=3)
    path = tmp_path / "run" / "a.ckpt"
    save_checkpoint(path, model=saved[0], optimizer=saved[1], scheduler=saved[2], step=3, epoch=1,
                    metrics={"loss": np.float32(0.25)}, extra={"config": {"lr": 1e-2, "sizes": [6, 16, 2]}})
    loaded = make_training(1)
    state = load_checkpoint(path, model=loaded[0], optimizer=loaded[1], scheduler=loaded[2])
    assert state == ckpt.CheckpointState(step=3, epoch=1, metrics={"loss": 0.25},
                                         extra={"config": {"lr": 1e-2, "sizes": [6, 16, 2]}})
    assert_same_training(saved, loaded)
    payload = torch.load(path, weights_only=True)  # readable without executing code
    assert payload["rng"]["numpy"]["name"] == "MT19937"


def test_exact_resume(tmp_path):
    path = tmp_path / "last.ckpt"
    straight = make_training(0)
    np.random.seed(0)
    random.seed(0)
    train(*straight, steps=5)
    save_checkpoint(path, model=straight[0], optimizer=straight[1], scheduler=straight[2], step=5, epoch=0)
    train(*straight, steps=4)

    resumed = make_training(123)  # different initial weights
    torch.manual_seed(99)
    np.random.seed(99)
    random.seed(99)
    load_checkpoint(path, model=resumed[0], optimizer=resumed[1], scheduler=resumed[2])
    train(*resumed, steps=4)
    assert_same_training(straight, resumed)

    without_rng = make_training(123)  # the RNG states matter: without them the runs part
    load_checkpoint(path, model=without_rng[0], optimizer=without_rng[1], scheduler=without_rng[2], restore_rng=False)
    train(*without_rng, steps=4)
    assert not torch.equal(without_rng[0][0].weight, straight[0][0].weight)


def test_real_model_round_trip(tmp_path):
    from ofmpnet import models

    torch.manual_seed(0)
    model = models.create("ofmpnet_unext_h", preset="small")
    save_checkpoint(tmp_path / "m.ckpt", model=model, step=0, epoch=0)
    torch.manual_seed(1)
    other = models.create("ofmpnet_unext_h", preset="small")
    load_checkpoint(tmp_path / "m.ckpt", model=other)
    for (name, a), (_, b) in zip(model.state_dict().items(), other.state_dict().items()):
        assert torch.equal(a, b), name


class Exploit:
    """Unpickling this would run os.mkdir, which weights_only loading must refuse."""

    def __init__(self, target: Path) -> None:
        self.target = str(target)

    def __reduce__(self):
        return os.mkdir, (self.target,)


def test_refuses_pickled_objects(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    torch.save({"format": ckpt.FORMAT, "x": Exploit(marker)}, path)
    with pytest.raises(CheckpointError, match="refusing to load .*evil.ckpt.*posix.mkdir"):
        load_checkpoint(path, model=tiny_model())
    assert not marker.exists()


def test_errors_name_the_file(tmp_path):
    model = tiny_model()
    with pytest.raises(FileNotFoundError, match="absent.ckpt"):
        load_checkpoint(tmp_path / "absent.ckpt", model=model)

    path = tmp_path / "good.ckpt"
    save_checkpoint(path, model=model, step=1, epoch=0)
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated.ckpt.*truncated or corrupt"):
        load_checkpoint(truncated, model=model)
    garbage = tmp_path / "garbage.ckpt"
    garbage.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="garbage.ckpt"):
        load_checkpoint(garbage, model=model)

    payload = torch.load(path, weights_only=True)
    del payload["epoch"]
    torch.save(payload, tmp_path / "nokey.ckpt")
    with pytest.raises(CheckpointError, match="nokey.ckpt lacks epoch"):
        load_checkpoint(tmp_path / "nokey.ckpt", model=model)

    other = nn.Sequential(nn.Linear(6, 16), nn.ReLU(), nn.Dropout(0.3), nn.Linear(16, 3), nn.Linear(3, 1))
    before = [p.clone() for p in other.parameters()]
    with pytest.raises(CheckpointError, match=r"good.ckpt.*missing keys: 4\.bias, 4\.weight.*shape mismatches: 3\.bias"):
        load_checkpoint(path, model=other)
    assert all(torch.equal(a, b) for a, b in zip(before, other.parameters()))  # nothing half-loaded
    with pytest.raises(CheckpointError, match="unexpected keys: 3.bias, 3.weight"):
        load_checkpoint(path, model=nn.Sequential(nn.Linear(6, 16)))
    with pytest.raises(CheckpointError, match="no optimizer state"):
        load_checkpoint(path, model=model, optimizer=torch.optim.SGD(model.parameters(), lr=0.1))


def test_rejects_extra_that_weights_only_cannot_load(tmp_path):
    with pytest.raises(TypeError, match=r"extra\['bad'\] is a Exploit"):
        save_checkpoint(tmp_path / "x.ckpt", model=tiny_model(), step=0, epoch=0, extra={"bad": Exploit(tmp_path)})
    assert not (tmp_path / "x.ckpt").exists()


def test_failed_write_keeps_previous(tmp_path, monkeypatch):
    model = tiny_model()
    path = tmp_path / "last.ckpt"
    save_checkpoint(path, model=model, step=1, epoch=0)

    def broken_save(payload, target):
        Path(target).write_bytes(b"half")
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, model=model, step=2, epoch=0)
    monkeypatch.undo()
    assert load_checkpoint(path, model=model).step == 1
    assert os.listdir(tmp_path) == ["last.ckpt"]


KILLED_WRITER = textwrap.dedent("""
    import sys, torch
    from torch import nn
    from ofmpnet.checkpoint import save_checkpoint
    model = nn.Linear(1, 1)
    model.register_buffer("big", torch.ones(int(sys.argv[2])))
    print("ready", flush=True)
    save_checkpoint(sys.argv[1], model=model, step=2, epoch=0)
""")


def test_sigkill_mid_write_keeps_previous(tmp_path):
    """Kills a writer once its temporary file has data but before the rename; retries if it was too fast."""
    path = tmp_path / "last.ckpt"
    small = nn.Linear(1, 1)
    save_checkpoint(path, model=small, step=1, epoch=0)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    for size in (10_000_000, 50_000_000, 200_000_000):  # float32 elements: 40 MB, then more
        writer = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(path), str(size)], env=env,
                                  stdout=subprocess.PIPE, text=True)
        assert writer.stdout.readline().strip() == "ready"
        deadline = time.monotonic() + 20
        while writer.poll() is None and time.monotonic() < deadline:
            try:
                started = any(temp.stat().st_size > 0 for temp in tmp_path.glob(".last.ckpt.*.tmp"))
            except FileNotFoundError:  # renamed into place between the listing and the stat
                started = False
            if started:
                writer.send_signal(signal.SIGKILL)
                break
            time.sleep(0.0005)
        writer.wait()
        writer.stdout.close()
        if writer.returncode == -signal.SIGKILL and list(tmp_path.glob(".last.ckpt.*.tmp")):
            break
        save_checkpoint(path, model=small, step=1, epoch=0)  # it finished first: restore and try bigger
    else:
        pytest.fail("could not kill the writer mid-write")
    assert load_checkpoint(path, model=small).step == 1
    assert [p.name for p in tmp_path.glob("*.ckpt")] == ["last.ckpt"]  # the leftover is not a checkpoint
    CheckpointManager(tmp_path)  # a manager on the folder clears the leftover
    assert os.listdir(tmp_path) == ["last.ckpt"]


def test_manager_tracks_best_across_resume(tmp_path):
    model, optimizer, scheduler = make_training(0)
    manager = CheckpointManager(tmp_path, monitor="auc", mode="max")
    assert manager.resume(model, optimizer, scheduler) is None
    saves = [(0.5, True), (0.4, False), (0.7, True), (float("nan"), False)]
    for step, (auc, improves) in enumerate(saves[:3]):
        assert manager.save(model=model, optimizer=optimizer, scheduler=scheduler, step=step, epoch=0,
                            metrics={"auc": auc}, extra={"note": step}) is improves
    assert load_checkpoint(tmp_path / "best.ckpt", model=model).step == 2
    assert load_checkpoint(tmp_path / "last.ckpt", model=model).step == 2

    resumed = CheckpointManager(tmp_path, monitor="auc", mode="max")
    state = resumed.resume(*make_training(1))
    assert (state.step, state.extra, resumed.best) == (2, {"note": 2}, 0.7)
    for step, (auc, improves) in enumerate([(0.6, False), (float("nan"), False), (0.8, True)], start=3):
        assert resumed.save(model=model, step=step, epoch=1, metrics={"auc": auc}) is improves
    assert load_checkpoint(tmp_path / "best.ckpt", model=model).step == 5
    assert resumed.best == 0.8

    switched = CheckpointManager(tmp_path, monitor="auc", mode="min")  # another mode: stored best is meaningless
    switched.resume(model)
    assert switched.best is None
    with pytest.raises(KeyError, match="'auc' missing"):
        switched.save(model=model, step=6, epoch=1, metrics={"loss": 1.0})


def test_manager_default_monitor(tmp_path):
    manager = CheckpointManager(tmp_path)
    assert manager.save(model=tiny_model(), step=0, epoch=0, metrics={"vehicles_flow_warped_occupancy_auc": 0.1})
    with pytest.raises(ValueError, match="mode"):
        CheckpointManager(tmp_path, mode="maximum")
