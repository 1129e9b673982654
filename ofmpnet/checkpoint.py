"""Training checkpoints: atomic saving, safe loading (`torch.load(weights_only=True)` only) and exact resume.

A checkpoint holds the model, optimizer and scheduler state dicts, step, epoch, metrics, free-form `extra`
and the RNG states (torch CPU, CUDA when available, numpy's global generator, Python's `random`), all as
tensors, plain containers and primitives, so that loading it never executes code from the file and a resumed
run draws the same random numbers (dropout, shuffling, augmentation) as one that never stopped.
"""

from __future__ import annotations

import math
import os
import pickle
import random
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ofmpnet.atomic import atomic_path

FORMAT = "ofmpnet-checkpoint"
VERSION = 1
_REQUIRED_KEYS = ("format", "version", "model", "step", "epoch", "metrics", "extra", "rng")
_PLAIN_TYPES = (type(None), bool, int, float, str, bytes, torch.Tensor)


class CheckpointError(RuntimeError):
    """A checkpoint file that cannot be read or does not fit the objects it is loaded into."""


@dataclass
class CheckpointState:
    """What a checkpoint restores besides the objects' state dicts."""

    step: int
    epoch: int
    metrics: dict[str, float] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def save_checkpoint(
    path: str | os.PathLike,
    *,
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    step: int,
    epoch: int,
    metrics: dict[str, float] | None = None,
    extra: dict[str, Any] | None = None,
) -> None:
    """Writes a checkpoint to `path` atomically and durably: a crash or SIGKILL mid-write leaves the previous
    file intact. `extra` must hold only tensors, plain containers and primitives (checked before writing, so
    that no checkpoint is written that `weights_only` loading would refuse)."""
    extra = dict(extra or {})
    _check_plain(extra, "extra")
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "model": model.state_dict(),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "scheduler": None if scheduler is None else scheduler.state_dict(),
        "step": int(step),
        "epoch": int(epoch),
        "metrics": {str(name): float(value) for name, value in (metrics or {}).items()},
        "extra": extra,
        "rng": _rng_state(),
    }
    with atomic_path(path, durable=True) as temp:
        torch.save(payload, temp)


def load_checkpoint(
    path: str | os.PathLike,
    *,
    model: nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    scheduler: Any | None = None,
    map_location: str | torch.device = "cpu",
    restore_rng: bool = True,
) -> CheckpointState:
    """Loads a checkpoint into `model` (strictly), `optimizer` and `scheduler`, and restores the RNG states.
    The model's fit is checked before anything is changed; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as error:
        detail = next((line for line in str(error).splitlines() if "GLOBAL" in line), str(error))
        raise CheckpointError(f"refusing to load {path}: it holds objects other than tensors and plain "
                              f"containers, which could run code ({detail})") from error
    except Exception as error:  # torch reports truncation and corruption through many exception types
        raise CheckpointError(f"cannot read checkpoint {path} (truncated or corrupt?): {error}") from error
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an ofmpnet checkpoint")
    missing = [key for key in _REQUIRED_KEYS if key not in payload]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {', '.join(missing)}")
    if payload["version"] > VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {payload['version']}, newer than {VERSION}")
    _check_model_fit(path, model, payload["model"])
    for name, target in (("optimizer", optimizer), ("scheduler", scheduler)):
        if target is not None and payload[name] is None:
            raise CheckpointError(f"checkpoint {path} holds no {name} state")
    model.load_state_dict(payload["model"])
    try:
        if optimizer is not None:
            optimizer.load_state_dict(payload["optimizer"])
        if scheduler is not None:
            scheduler.load_state_dict(payload["scheduler"])
    except (ValueError, KeyError, RuntimeError) as error:
        raise CheckpointError(f"optimizer or scheduler state in {path} does not fit: {error}") from error
    if restore_rng:
        _set_rng_state(payload["rng"])
    return CheckpointState(step=payload["step"], epoch=payload["epoch"], metrics=dict(payload["metrics"]),
                           extra=dict(payload["extra"]))


class CheckpointManager:
    """Keeps `last.ckpt` (every save) and `best.ckpt` (whenever `monitor` improves) in `folder`.

    The best value is stored inside the checkpoints, so a manager that resumes knows it. Assumes one writer
    per folder: on creation it removes temporary files that a killed save left behind."""

    LAST = "last.ckpt"
    BEST = "best.ckpt"
    _KEY = "checkpoint_manager"  # the manager's entry in a checkpoint's `extra`

    def __init__(self, folder: str | os.PathLike, monitor: str = "vehicles_flow_warped_occupancy_auc",
                 mode: str = "max") -> None:
        if mode not in ("max", "min"):
            raise ValueError(f"mode must be 'max' or 'min', not {mode!r}")
        self.folder = Path(folder)
        self.monitor = monitor
        self.mode = mode
        self.best: float | None = None
        for name in (self.LAST, self.BEST):
            for stale in self.folder.glob(f".{name}.*.tmp"):
                stale.unlink(missing_ok=True)

    @property
    def last_path(self) -> Path:
        return self.folder / self.LAST

    @property
    def best_path(self) -> Path:
        return self.folder / self.BEST

    def save(self, *, model: nn.Module, optimizer: torch.optim.Optimizer | None = None, scheduler: Any | None = None,
             step: int, epoch: int, metrics: dict[str, float], extra: dict[str, Any] | None = None) -> bool:
        """Saves `last.ckpt`, and `best.ckpt` too when the monitored metric improved; returns whether it did.
        The best checkpoint is written first and copied to `last.ckpt`, so a crash between the two leaves an
        older `last.ckpt` whose stored best is the older one: resuming repeats the steps, nothing is lost."""
        if self.monitor not in metrics:
            raise KeyError(f"monitored metric {self.monitor!r} missing from metrics {sorted(metrics)}")
        extra = dict(extra or {})
        if self._KEY in extra:
            raise ValueError(f"extra key {self._KEY!r} is reserved for the checkpoint manager")
        value = float(metrics[self.monitor])
        improved = self._improves(value)
        best = value if improved else self.best
        extra[self._KEY] = {"monitor": self.monitor, "mode": self.mode, "best": best}
        kwargs = dict(model=model, optimizer=optimizer, scheduler=scheduler, step=step, epoch=epoch,
                      metrics=metrics, extra=extra)
        if improved:
            save_checkpoint(self.best_path, **kwargs)
            with atomic_path(self.last_path, durable=True) as temp:
                shutil.copyfile(self.best_path, temp)
        else:
            save_checkpoint(self.last_path, **kwargs)
        self.best = best
        return improved

    def resume(self, model: nn.Module, optimizer: torch.optim.Optimizer | None = None, scheduler: Any | None = None,
               map_location: str | torch.device = "cpu") -> CheckpointState | None:
        """Loads `last.ckpt` when present and adopts its best value (unless it was tracking another metric or
        mode); returns its state without the manager's entry in `extra`, or None when there is nothing to resume."""
        if not self.last_path.exists():
            return None
        state = load_checkpoint(self.last_path, model=model, optimizer=optimizer, scheduler=scheduler,
                                map_location=map_location)
        stored = state.extra.pop(self._KEY, None)
        if stored and stored.get("monitor") == self.monitor and stored.get("mode") == self.mode:
            self.best = stored.get("best")
        return state

    def _improves(self, value: float) -> bool:
        """Whether `value` beats the best so far; NaN never does."""
        if math.isnan(value):
            return False
        if self.best is None:
            return True
        return value > self.best if self.mode == "max" else value < self.best


def _check_plain(value: Any, where: str) -> None:
    """Raises TypeError unless `value` holds only tensors, plain containers and primitives."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, (str, int)):
                raise TypeError(f"{where} has a key of type {type(key).__name__}; use str or int")
            _check_plain(item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            _check_plain(item, f"{where}[{index}]")
    elif not isinstance(value, _PLAIN_TYPES):
        raise TypeError(f"{where} is a {type(value).__name__}; checkpoints hold only tensors, plain "
                        f"containers and primitives (so they load with weights_only=True)")


def _check_model_fit(path: Path, model: nn.Module, saved: dict[str, torch.Tensor]) -> None:
    """Raises CheckpointError listing missing, unexpected and mis-shaped keys, before the model is touched."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(saved))
    unexpected = sorted(set(saved) - set(expected))
    shapes = sorted(f"{key} {tuple(saved[key].shape)} vs {tuple(expected[key].shape)}"
                    for key in set(expected) & set(saved)
                    if isinstance(saved[key], torch.Tensor) and saved[key].shape != expected[key].shape)
    problems = [f"{label}: {', '.join(keys)}" for label, keys in
                (("missing keys", missing), ("unexpected keys", unexpected), ("shape mismatches", shapes)) if keys]
    if problems:
        raise CheckpointError(f"model state in {path} does not fit {type(model).__name__}: " + "; ".join(problems))


def _rng_state() -> dict[str, Any]:
    """The global RNG states as tensors and plain containers."""
    name, keys, position, has_gauss, cached_gaussian = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": {"name": name, "keys": keys.tolist(), "position": int(position), "has_gauss": int(has_gauss),
                  "cached_gaussian": float(cached_gaussian)},
        "python": {"version": version, "internal": list(internal), "gauss_next": gauss_next},
    }


def _set_rng_state(state: dict[str, Any]) -> None:
    """Restores what `_rng_state` captured; CUDA states only for the devices present on both sides."""
    torch.set_rng_state(state["torch"].cpu())
    if torch.cuda.is_available():
        for device, cuda_state in enumerate(state["cuda"][:torch.cuda.device_count()]):
            torch.cuda.set_rng_state(cuda_state.cpu(), device)
    numpy = state["numpy"]
    np.random.set_state((numpy["name"], np.array(numpy["keys"], dtype=np.uint32), numpy["position"],
                         numpy["has_gauss"], numpy["cached_gaussian"]))
    python = state["python"]
    random.setstate((python["version"], tuple(python["internal"]), python["gauss_next"]))
