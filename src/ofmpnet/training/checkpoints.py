"""Checkpoints of a run: `last.ckpt` (`LastCheckpoint`, which also stops the fit on a stop signal, saved),
Lightning's checkpoint I/O through `ofmpnet.checkpoint` (`AtomicCheckpointIO`), and where a run folder keeps
them (`last_checkpoint`, `saved_step`). `best.ckpt` is Lightning's own ModelCheckpoint (`trainer`)."""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import lightning as L
import torch
import torch.distributed as dist
from lightning.fabric.plugins.io.checkpoint_io import CheckpointIO
from lightning.pytorch.callbacks import ModelCheckpoint

from ofmpnet.checkpoint import read_checkpoint, write_checkpoint
from ofmpnet.distributed import collective_device
from ofmpnet.errors import CheckpointError
from ofmpnet.signals import STOP_SIGNALS, DeferredSignals

LAST = "last"
BEST = "best"


class Signalled(Exception):
    """Raised out of the fit, once `last.ckpt` holds the step, to stop at once on a stop signal (Lightning
    answers a KeyboardInterrupt with sys.exit(1), and a `should_stop` with one more validation)."""

    def __init__(self, signum: int, step: int) -> None:
        super().__init__(signum, step)
        self.signum = signum
        self.step = step


class LastCheckpoint(ModelCheckpoint):
    """`last.ckpt`: every `every_n_steps`, at every epoch's end, and after the batch on which max_steps or
    max_time stops the run, so that the final state is a resumable checkpoint too (one saved after `fit`
    returns would mark an interrupted epoch as finished); never twice at one step. A ModelCheckpoint so
    that Lightning runs it after its Timer, which sets `should_stop` for max_time. With `signals` (those of
    a `deferred_signals` block around the fit), a stop signal ends the fit after the step under way, saved:
    every rank agrees on the step.

    The epoch's last batch is saved at the epoch's end, not before: Lightning resumes a checkpoint taken
    between that batch and the epoch's end as one more epoch (a run cut at step 3 of epochs of 3 ended at
    epoch 2 where the straight run ended at epoch 1, and its schedule a step ahead). A stop signal on that
    batch is the exception: waiting for the epoch's end would wait out its validation, longer than a
    scheduler's grace period, so the batch is saved at once and its resume counts that one epoch more."""

    def __init__(self, dirpath: Path, every_n_steps: int) -> None:
        super().__init__(dirpath=dirpath, filename=LAST, save_top_k=0)
        self.path = dirpath / f"{LAST}.ckpt"
        self.every_n_steps = every_n_steps
        self.signals: DeferredSignals | None = None
        self._saved_step: int | None = None

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        if self.signals is not None:  # Lightning's own SIGTERM handler, set by now, would stop mid-validation
            for signum in STOP_SIGNALS:
                signal.signal(signum, self.signals)

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        signum = self._signalled(trainer)
        if batch_idx + 1 >= trainer.num_training_batches and not signum:  # the epoch's last: saved at its end
            return
        stopping = signum or trainer.should_stop or 0 < trainer.max_steps <= trainer.global_step
        if stopping or trainer.global_step % self.every_n_steps == 0:
            self._save(trainer)
        if signum:
            raise Signalled(signum, trainer.global_step)

    def _signalled(self, trainer: L.Trainer) -> int:
        """The stop signal received (0 if none); under DDP the largest of the ranks', so that all stop here."""
        signum = (self.signals.signum or 0) if self.signals is not None else 0
        if trainer.world_size > 1:
            agreed = torch.tensor([signum], device=collective_device())
            dist.all_reduce(agreed, op=dist.ReduceOp.MAX)
            signum = int(agreed.item())
        return signum

    def on_train_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self._save(trainer)

    def on_validation_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        """No saving at validation: `best.ckpt` is the other checkpoint's."""

    def _save(self, trainer: L.Trainer) -> None:
        if trainer.global_step != self._saved_step:
            trainer.save_checkpoint(self.path, weights_only=False)
            self._saved_step = trainer.global_step


class AtomicCheckpointIO(CheckpointIO):
    """Lightning's checkpoint I/O through `ofmpnet.checkpoint`: atomic durable writes, weights_only reads."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | os.PathLike, storage_options: Any = None) -> None:
        write_checkpoint(checkpoint, path)

    def load_checkpoint(self, path: str | os.PathLike, map_location: Any = None, weights_only: bool | None = None
                        ) -> dict[str, Any]:
        return read_checkpoint(path, map_location=map_location or "cpu")

    def remove_checkpoint(self, path: str | os.PathLike) -> None:
        Path(path).unlink(missing_ok=True)


def last_checkpoint(run_dir: Path) -> Path:
    """The `last.ckpt` of a run folder: the latest state, what `--resume` continues."""
    return run_dir / "checkpoints" / f"{LAST}.ckpt"


def saved_step(run_dir: Path) -> str:
    """What a stopped run left to resume from, in words: the step that its `last.ckpt` holds, or none."""
    path = last_checkpoint(run_dir)
    try:
        return f"{path} holds step {read_checkpoint(path)['global_step']}"
    except FileNotFoundError:
        return f"no checkpoint was saved ({path} does not exist)"
    except CheckpointError as error:
        return str(error)
