"""Checkpoint files: atomic, durable writes and safe reads (`torch.load(weights_only=True)` only).

A checkpoint is a dict of tensors, plain containers and primitives (Lightning's layout: `state_dict`,
`optimizer_states`, `lr_schedulers`, `loops`, `hyper_parameters`, ...), so reading one never executes
code from the file: a checkpoint from a stranger is safe to open.
"""

from __future__ import annotations

import os
import pickle
import re
import zipfile
from pathlib import Path
from typing import Any

import torch

from ofmpnet.atomic import atomic_path
from ofmpnet.errors import CheckpointError, WriteError


def write_checkpoint(checkpoint: dict[str, Any], path: str | os.PathLike) -> None:
    """Writes `checkpoint` to `path` atomically and durably: a crash, SIGKILL or full disk mid-write leaves the
    previous file intact (a full disk is a WriteError naming `path`). It is checked first to hold only what
    `weights_only` reading accepts."""
    check_plain(checkpoint, "checkpoint")
    try:
        with atomic_path(path, durable=True) as temp:
            torch.save(checkpoint, temp)
    except RuntimeError as error:  # torch's writer reports a write that failed so, often without the OSError
        raise WriteError(f"cannot write checkpoint {path} (is the disk full?): {error}") from error


def read_checkpoint(path: str | os.PathLike, map_location: str | torch.device | None = "cpu") -> dict[str, Any]:
    """The checkpoint dict in `path`, read with `weights_only=True`; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    _check_crcs(path)
    try:
        checkpoint = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as error:  # torch reports truncation and corruption through many exception types
        # weights_only names the global it refused; a damaged file fails on its bytes instead. Torch's own
        # advice (load with weights_only=False) is left out: that would run the file's code.
        refused = re.search(r"GLOBAL ([\w.]+)", str(error))
        if isinstance(error, pickle.UnpicklingError) and refused:
            raise CheckpointError(f"refusing to load {path}: it holds a pickled {refused.group(1)}, which could "
                                  f"run code; checkpoints hold only tensors and plain containers") from error
        raise CheckpointError(f"checkpoint {path} is unreadable (truncated, corrupt, or not a checkpoint)") from error
    if not isinstance(checkpoint, dict) or "state_dict" not in checkpoint:
        raise CheckpointError(f"{path} is not a checkpoint (no state_dict)")
    return checkpoint


def _check_crcs(path: Path) -> None:
    """Checks every record of a zip checkpoint (torch.save's format) against its CRC-32, which torch.load does
    not: a bit flipped in a tensor's bytes would otherwise load as different weights. About 10 ms for 6 MB."""
    if not zipfile.is_zipfile(path):
        return  # not torch.save's zip format; torch.load judges it
    try:
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError) as error:
        raise CheckpointError(f"checkpoint {path} is unreadable (truncated, corrupt, or not a checkpoint)") from error
    if damaged is not None:
        raise CheckpointError(f"checkpoint {path} is corrupt: its record {damaged!r} fails its CRC check")


_PLAIN_TYPES = (type(None), bool, int, float, str, bytes, torch.Tensor, torch.dtype, torch.device)


def check_plain(value: Any, where: str) -> None:
    """Raises TypeError unless `value` holds only tensors, plain containers and primitives."""
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, (str, int)):
                raise TypeError(f"{where} has a key of type {type(key).__name__}; use str or int")
            check_plain(item, f"{where}[{key!r}]")
    elif isinstance(value, (list, tuple)):
        for index, item in enumerate(value):
            check_plain(item, f"{where}[{index}]")
    elif not isinstance(value, _PLAIN_TYPES):
        raise TypeError(f"{where} is a {type(value).__name__}; checkpoints hold only tensors, plain "
                        f"containers and primitives (so they load with weights_only=True)")
