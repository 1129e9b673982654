"""Callbacks that meter a fit: its throughput (`Throughput`) and its training seconds across resumes
(`TrainingClock`)."""

from __future__ import annotations

import time
from typing import Any

import lightning as L
from lightning.pytorch.callbacks import Callback

from ofmpnet.samples import Batch


class Throughput(Callback):
    """Training samples per second (all ranks), on the progress bar and in the logs."""

    def __init__(self) -> None:
        self._start: float | None = None
        self._samples = 0

    def on_train_epoch_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self._start, self._samples = None, 0

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs: Any, batch: Batch,
                           batch_idx: int) -> None:
        now = time.perf_counter()
        if self._start is None:  # the first batch includes worker start-up
            self._start = now
            return
        self._samples += len(batch.scenario_ids) * trainer.world_size
        module.log("train/samples_per_s", self._samples / max(now - self._start, 1e-9), prog_bar=True)


class TrainingClock(Callback):
    """Logs `val/train_seconds` at every validation: the wall seconds of the fit so far, validation excluded,
    counted on across resumes (the callback's state is in the checkpoint), so that validation metrics can be
    drawn against training time."""

    def __init__(self) -> None:
        self._earlier = 0.0  # seconds of the fits that a resume continues
        self._start: float | None = None
        self._validating = 0.0
        self._validation_start: float | None = None

    @property
    def seconds(self) -> float:
        if self._start is None:
            return self._earlier
        return self._earlier + time.perf_counter() - self._start - self._validating

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self._start, self._validating = time.perf_counter(), 0.0

    def on_validation_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self._validation_start = time.perf_counter()

    def on_validation_epoch_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        if self._start is not None:  # within a fit
            seconds = self.seconds - (time.perf_counter() - self._validation_start)
            # the run's wall seconds are its slowest rank's
            module.log("val/train_seconds", seconds, sync_dist=True, reduce_fx="max")  # a float: on the module's device

    def on_validation_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        if self._validation_start is not None:
            self._validating += time.perf_counter() - self._validation_start
            self._validation_start = None

    def state_dict(self) -> dict[str, float]:
        return {"seconds": self.seconds}

    def load_state_dict(self, state_dict: dict[str, float]) -> None:
        self._earlier = float(state_dict["seconds"])
