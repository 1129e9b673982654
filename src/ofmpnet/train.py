"""`ofmpnet train`: PyTorch Lightning training on record shards, from a 2-core CPU to many GPUs.

Samples are built on the fly in the DataLoader workers (`SceneShards` + `SampleBuilder`), so there is no
preprocessing. Lightning runs it on CPU, one GPU, several GPUs or nodes (DDP: `torchrun` or SLURM launches
are detected; see the README), with bf16 autocast where the GPU has it (or the CPU runs it faster), gradient
clipping and a progress bar. Logs go to `RUN/tensorboard` and `RUN/csv/version_<n>/metrics.csv` (one version
per start or resume). Checkpoints:

- `RUN/checkpoints/last.ckpt` every `checkpoint_every_n_steps`, at each epoch's end and when the run
  stops; `best.ckpt` by the validation metric `trainer.monitor` (flow-grounded AUC by default);
- SIGINT (Ctrl-C) or SIGTERM (SLURM's notice before it pre-empts a job) stops the run at the end of the step
  under way (after the validation under way, if one is), with `last.ckpt` saved there: `train` raises
  `signals.Interrupted` saying so, and `--resume` continues as if nothing had happened. Further signals
  are ignored (SIGKILL stops at once, keeping the last save);
- written atomically and durably (`checkpoint.write_checkpoint`), read with `weights_only=True` only;
- `--resume` continues exactly: model, optimizer, scheduler, step, epoch and the position in the epoch's
  data (how many scenes each data consumer has delivered); random numbers are drawn per step from (seed,
  step, rank).

Under DDP the ranks' mean gradient is that of one process holding the global batch (the flow term's cell
counts and the soft-IoU terms' sums are taken over the ranks; see `losses`), clipped after DDP's all-reduce,
so N processes of batch B train the model of 1 process of batch N x B up to float rounding (which the
trace cross-entropy amplifies within a few steps, as it does thread counts: tools/ddp_drift.py), as far as
the data give them the same scenes. Not so with dropout or drop-path on (the paper presets; the small presets
have them off): their draws come from each rank's own stream.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import itertools
import logging
import math
import os
import random
import shutil
import signal
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.distributed as dist
import yaml
from lightning.fabric.plugins.io.checkpoint_io import CheckpointIO
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from torch.utils.data import DataLoader

from ofmpnet import models
from ofmpnet.atomic import atomic_path
from ofmpnet.checkpoint import read_checkpoint, write_checkpoint
from ofmpnet.data.shards import SceneShards
from ofmpnet.distributed import collective_device, is_first_process, launched_world_size, rank_and_world_size
from ofmpnet.errors import CheckpointError, ConfigError, OutputExistsError
from ofmpnet.inference import to_predictions
from ofmpnet.losses import OccupancyFlowLoss
from ofmpnet.metrics import METRIC_BY_KEY, METRIC_NAMES, MetricsAccumulator
from ofmpnet.model_inputs import ModelInputs
from ofmpnet.models.registry import count_parameters
from ofmpnet.run_config import (
    OPTIMIZERS,
    RunConfig,
    TrainerSection,
    max_time_delta,
    run_config_from_dict,
)
from ofmpnet.samples import Batch, SampleBuilder, SampleCache, collate
from ofmpnet.signals import STOP_SIGNALS, DeferredSignals, Interrupted, deferred_signals
from ofmpnet.task import FieldError

logger = logging.getLogger(__name__)

LAST = "last"
BEST = "best"
# Warnings that tell a user of `ofmpnet train` nothing to act on, silenced while it trains (`_one_clean_log`).
_SILENCED = (
    # ShardLoader's length is exact (planned per consumer), which Lightning cannot know for an IterableDataset.
    "Your `IterableDataset` has `__len__` defined",
    # The data position is resumed by the DataPosition callback, which Lightning does not see.
    "You're resuming from a checkpoint that ended before the epoch ended",
    # Lightning's own use of a torch API that torch has deprecated.
    r"`isinstance\(treespec, LeafSpec\)` is deprecated",
    # An epoch shorter than the logging interval logs at its end; a run that stops before its first
    # validation has no best.ckpt yet (the README says so).
    "The number of training batches .* is smaller than the logging interval",
    r"`ModelCheckpoint\(monitor=.*could not find the monitored key",
    # A resumed run writes into its own checkpoints; train() refuses a fresh run into another's.
    "Checkpoint directory .* exists and is not empty",
)


class _NoTips(logging.Filter):
    """Drops Lightning's advertisements ("Tip: ... try installing ...")."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Tip: " not in record.getMessage()


@contextlib.contextmanager
def _one_clean_log() -> Iterator[None]:
    """Lightning's INFO lines once (by its own handler, not again by the root logger's), without its tips, and
    without the warnings of `_SILENCED`; as before afterwards."""
    lightning = logging.getLogger("lightning")
    no_tips = _NoTips()
    propagate = lightning.propagate
    lightning.propagate = propagate and not lightning.handlers
    handlers = lightning.handlers or logging.getLogger().handlers
    for handler in handlers:
        handler.addFilter(no_tips)
    try:
        with warnings.catch_warnings():
            for message in _SILENCED:
                warnings.filterwarnings("ignore", message=message)
            yield
    finally:
        lightning.propagate = propagate
        for handler in handlers:
            handler.removeFilter(no_tips)


class ShardLoader(DataLoader):
    """A DataLoader over a tagged `SceneShards` that knows its number of batches from the record counts,
    so that progress bars show the true length and an ETA: planned, so that DDP ranks run equal epochs
    (training), or counted, every scene once (validation)."""

    def __init__(self, dataset: SceneShards, batch_size: int, num_workers: int, pin_memory: bool,
                 planned: bool = True) -> None:
        super().__init__(dataset, batch_size=batch_size, num_workers=num_workers, collate_fn=collate,
                         pin_memory=pin_memory)
        self.batches = (dataset.plan if planned else dataset.batches)(batch_size, num_workers)

    def __len__(self) -> int:
        return self.batches


class DataPosition(Callback):
    """Counts the scenes each data consumer delivered this epoch and puts the counts in checkpoints, so a
    resumed run starts the interrupted epoch where it stopped. Also sets the training set's epoch."""

    def __init__(self, num_workers: int) -> None:
        self.workers = max(num_workers, 1)
        self.dataset: SceneShards | None = None
        self.epoch = 0
        self.delivered = torch.zeros(0, dtype=torch.int64)
        self._restored: dict[str, Any] | None = None

    def setup(self, trainer: L.Trainer, module: L.LightningModule, stage: str) -> None:
        self.delivered = torch.zeros(trainer.world_size * self.workers, dtype=torch.int64)

    def attach(self, dataset: SceneShards, epoch: int, batch_size: int) -> None:
        """Called as the training set is built, before any DataLoader worker copies it: sets its epoch and,
        resuming in that epoch, what this rank's consumers already delivered."""
        self.dataset = dataset
        self._start_epoch(epoch)
        restored, self._restored = self._restored, None
        if restored is None or restored["epoch"] != epoch:
            return
        mine = slice(dataset.rank * self.workers, (dataset.rank + 1) * self.workers)
        self.delivered[mine] = restored["delivered"][mine]
        dataset.resume_from = {consumer: int(n) for consumer, n in enumerate(self.delivered.tolist()) if n}
        # A new DataLoader asks its workers for batches in turn from worker 0: start with the worker whose
        # turn the interrupted run had reached.
        done = sum(-(-int(n) // batch_size) for n in self.delivered[mine].tolist())
        dataset.worker_offset = done % self.workers

    def on_train_epoch_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        # The first epoch was set by `attach`; Lightning skips this hook for an epoch it resumes in.
        if trainer.current_epoch != self.epoch:
            self._start_epoch(trainer.current_epoch)

    def _start_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.dataset.set_epoch(epoch)
        self.delivered.zero_()

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs: Any, batch: Batch,
                           batch_idx: int) -> None:
        self.delivered += torch.bincount(batch.consumers.cpu(), minlength=self.delivered.numel())

    def state_dict(self) -> dict[str, Any]:
        delivered = self.delivered.clone()
        if rank_and_world_size()[1] > 1:  # each rank holds its own consumers' counts only
            on_device = delivered.to(collective_device())
            dist.all_reduce(on_device)
            delivered = on_device.cpu()
        return {"epoch": self.epoch, "delivered": delivered}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        delivered = state_dict["delivered"]
        if delivered.numel() != self.delivered.numel():
            raise ConfigError(f"the checkpoint's data position has {delivered.numel()} consumers but this run "
                              f"has {self.delivered.numel()}: resume with the same devices and num_workers")
        self._restored = {"epoch": int(state_dict["epoch"]), "delivered": delivered}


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


class _Signalled(Exception):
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
            raise _Signalled(signum, trainer.global_step)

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


class OccupancyFlowModule(L.LightningModule):
    """A registered model with the OFMPNet loss, the configured optimizer and schedule, and Waymo's metrics."""

    def __init__(self, config: dict[str, Any]) -> None:
        super().__init__()
        self.save_hyperparameters(config)
        self.run = run_config_from_dict(config)
        section = self.run.model
        self.model = models.create(section.name, preset=section.preset, **section.overrides)
        self.criterion = OccupancyFlowLoss(self.run.loss)
        self.task = self.model.feature_config.task
        self.val_metrics = MetricsAccumulator(self.task)
        self.skipped_steps = 0
        self._images: list[tuple[str, np.ndarray]] = []

    def forward(self, inputs: ModelInputs) -> torch.Tensor:
        return self.model(inputs)

    def training_step(self, batch: Batch, batch_idx: int) -> torch.Tensor | None:
        output = self.model(batch.inputs)
        flow_cells = None
        if self.trainer.world_size > 1:  # the global batch's flow cells, so DDP matches one big process
            flow_cells = self.criterion.flow_cells(batch.targets)  # None: the grid average needs no count
            if flow_cells is not None:
                dist.all_reduce(flow_cells)
                flow_cells = flow_cells / self.trainer.world_size
        terms = self.criterion(output, batch.targets, flow_cells, over_ranks=self.trainer.world_size > 1)
        finite = torch.isfinite(terms["total"]).float()
        if self.trainer.world_size > 1:  # every rank must skip together
            dist.all_reduce(finite, op=dist.ReduceOp.MIN)
        if not finite:
            where = (f"step {self.global_step} (epoch {self.current_epoch}, batch {batch_idx}), scenes "
                     f"{', '.join(batch.scenario_ids)}: " + ", ".join(f"{k}={v.item():.4g}" for k, v in terms.items()))
            if self.run.trainer.on_nonfinite_loss == "raise":
                raise FloatingPointError(f"non-finite loss at {where} (set trainer.on_nonfinite_loss=skip to skip "
                                         f"such steps)")
            self.skipped_steps += 1
            logger.warning("skipping the step: non-finite loss at %s (%d skipped so far)", where, self.skipped_steps)
            self.log("train/skipped_steps", float(self.skipped_steps))
            return None
        batch_size = len(batch.scenario_ids)
        # Averaged over ranks, the loss is the global batch's (see the flow normalisation above).
        self.log("train/loss", terms["total"], prog_bar=True, batch_size=batch_size,
                 sync_dist=self.trainer.world_size > 1)
        self.log_dict({f"train/{name}": value for name, value in terms.items() if name != "total"},
                      batch_size=batch_size)
        return terms["total"]

    def on_train_batch_start(self, batch: Batch, batch_idx: int) -> None:
        # Random numbers (dropout, drop-path) drawn from (seed, step, rank) alone: a resumed run draws what an
        # uninterrupted one would, whatever validation or new DataLoaders drew in between.
        step_seed = (self.run.seed * 1_000_003 + self.global_step) * 4099 + self.global_rank
        torch.manual_seed(step_seed)
        np.random.seed(step_seed % 2**32)
        random.seed(step_seed)

    def on_validation_epoch_start(self) -> None:
        self.val_metrics = MetricsAccumulator(self.task, device=self.device)
        self._images = []

    def validation_step(self, batch: Batch, batch_idx: int) -> None:
        output = self.model(batch.inputs)
        terms = self.criterion(output, batch.targets)
        self.log("val/loss", terms["total"], sync_dist=True, batch_size=len(batch.scenario_ids))
        predictions = to_predictions(output)
        truth = batch.targets.truth_grids()
        self.val_metrics.update(truth, predictions)
        wanted = self.run.trainer.num_images - len(self._images)
        if wanted > 0 and self.global_rank == 0:
            self._images += self._frames(batch, truth, predictions, wanted)

    def _frames(self, batch: Batch, truth: dict[str, torch.Tensor], predictions: dict[str, torch.Tensor],
                count: int) -> list[tuple[str, np.ndarray]]:
        """`viz` frames (truth beside prediction, at the middle waypoint) of a batch's first `count` scenes."""
        from ofmpnet.viz import default_scale, render_frame, scene_views

        config = self.model.feature_config
        task = config.task
        scale = default_scale(task.grid_height_cells, task.grid_width_cells)
        views = itertools.islice(scene_views(batch, truth, predictions, config), count)
        return [(view.scenario_id, np.asarray(render_frame(view, task.num_waypoints // 2, task, scale,
                                                           f"step {self.global_step}")))
                for view in views]

    def on_validation_epoch_end(self) -> None:
        metrics = self.val_metrics.compute()  # all-reduced over ranks: every rank holds the global values
        # sync_dist tells Lightning so; the mean of equal values is each of them, exactly. Floats, which Lightning
        # puts on the module's device (a CPU tensor would not pass nccl's all-reduce).
        self.log_dict({f"val/{name}": float(metrics[name]) for name in METRIC_NAMES}, sync_dist=True)
        for logger_ in self.loggers:
            if isinstance(logger_, TensorBoardLogger):
                for scenario_id, image in self._images:
                    logger_.experiment.add_image(f"val/{scenario_id}", image, self.global_step, dataformats="HWC")

    def configure_optimizers(self) -> dict[str, Any]:
        section = self.run.optimizer
        optimizer = OPTIMIZERS[section.name](self.parameters(), lr=section.lr, weight_decay=section.weight_decay)
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=section.lr_step_epochs, gamma=section.lr_gamma)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["hyper_parameters"] = _plain(checkpoint.get("hyper_parameters", {}))
        checkpoint["skipped_steps"] = self.skipped_steps

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.skipped_steps = int(checkpoint.get("skipped_steps", 0))


class ShardDataModule(L.LightningDataModule):
    """Training and validation loaders over the config's record shards, built at the model's inputs."""

    def __init__(self, run: RunConfig, builder: SampleBuilder | SampleCache) -> None:
        super().__init__()
        self.run = run
        self.builder = builder
        self.position = DataPosition(run.data.num_workers)

    def train_dataloader(self) -> ShardLoader:
        section = self.run.data
        dataset = SceneShards(section.train_paths(), self.builder, shuffle=True, shuffle_buffer=section.shuffle_buffer,
                              seed=self.run.seed, rank=self.trainer.global_rank, world_size=self.trainer.world_size,
                              tagged=True)
        batch_size = section.device_batch_size(self.trainer.world_size)
        self.position.attach(dataset, self.trainer.current_epoch, batch_size)
        return ShardLoader(dataset, batch_size, section.num_workers,
                           section.pin_memory and torch.cuda.is_available())

    def val_dataloader(self) -> ShardLoader:
        section = self.run.data
        dataset = SceneShards(section.val_paths(), self.builder, rank=self.trainer.global_rank,
                              world_size=self.trainer.world_size, tagged=True)
        workers = min(section.num_workers, len(dataset.files))
        return ShardLoader(dataset, section.device_batch_size(self.trainer.world_size, validation=True), workers,
                           section.pin_memory and torch.cuda.is_available(), planned=False)


def logged(run_dir: Path, key: str) -> dict[int, float]:
    """step -> the value of `key` (e.g. "train/loss", "val/train_seconds") that a run logged, from its
    `csv/version_<n>/metrics.csv` files (one per start or resume; a later one wins a step)."""
    values = {}
    for path in sorted((run_dir / "csv").glob("version_*/metrics.csv")):
        with open(path) as file:
            values.update({int(row["step"]): float(row[key]) for row in csv.DictReader(file) if row.get(key)})
    return values


def last_checkpoint(run_dir: Path) -> Path:
    """The `last.ckpt` of a run folder: the latest state, what `--resume` continues."""
    return run_dir / "checkpoints" / f"{LAST}.ckpt"


def build_trainer(run: RunConfig, *, max_time: str | None = None, max_steps: int | None = None,
                  devices: int | str | None = None) -> tuple[L.Trainer, OccupancyFlowModule, ShardDataModule]:
    """The Trainer, module and data of a run (flags override the config's bounds and devices)."""
    if max_time is not None:
        run.trainer.max_time = max_time
    if max_steps is not None:
        run.trainer.max_steps = max_steps
    if devices is not None:
        run.trainer.devices = devices
    run.validate()
    section = run.trainer
    world_size = _world_size(section)
    try:  # before any work: a global batch that the processes cannot share
        val_batch_size = run.data.device_batch_size(world_size, validation=True)
        run.data.device_batch_size(world_size)
    except FieldError as error:
        raise error.located(None, "data") from None
    L.seed_everything(run.seed, workers=True, verbose=False)
    module = OccupancyFlowModule(run.to_dict())
    builder = SampleBuilder(module.model.feature_config, classes=module.model.output_classes)
    data = ShardDataModule(run, builder if run.data.cache is None else SampleCache(builder, run.data.cache))
    run_dir = run.run_dir
    checkpoints = run_dir / "checkpoints"
    last = LastCheckpoint(checkpoints, section.checkpoint_every_n_steps)
    best = ModelCheckpoint(dirpath=checkpoints, filename=BEST, monitor=f"val/{section.monitor}",
                           mode="max" if METRIC_BY_KEY[section.monitor].higher_is_better else "min", save_top_k=1,
                           enable_version_counter=False)
    distributed = world_size > 1
    callbacks: list[Callback] = [
        data.position, Throughput(), TrainingClock(), LearningRateMonitor(logging_interval="step"), last, best,
    ]
    if section.progress_bar:
        callbacks.append(TQDMProgressBar(refresh_rate=1))
    accelerator, precision = _hardware(section.accelerator, section.precision)
    batch_norms = (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)
    if (distributed and section.sync_batchnorm and accelerator == "cpu"
            and any(isinstance(layer, batch_norms) for layer in module.modules())):
        raise ConfigError(f"trainer.sync_batchnorm=true: {run.model.name} has BatchNorm layers, whose statistics "
                          "torch syncs over GPU processes only; on CPU processes set trainer.sync_batchnorm=false "
                          "(each then normalises with its own batch's statistics)")
    trainer = L.Trainer(
        accelerator=accelerator,
        devices=section.devices,
        num_nodes=section.num_nodes,
        strategy="ddp" if distributed else "auto",
        precision=precision,
        max_epochs=section.max_epochs,
        max_steps=section.max_steps,
        max_time=max_time_delta(section.max_time),
        gradient_clip_val=section.gradient_clip_val,
        log_every_n_steps=section.log_every_n_steps,
        # A whole number of steps between validations counts across epochs.
        check_val_every_n_epoch=None if isinstance(section.val_check_interval, int) else section.val_every_n_epochs,
        val_check_interval=section.val_check_interval,
        limit_val_batches=(1.0 if run.data.val_scenes is None else max(1, math.ceil(run.data.val_scenes
                                                                                  / val_batch_size))),
        num_sanity_val_steps=0,
        callbacks=callbacks,
        logger=[TensorBoardLogger(run_dir, name="tensorboard", version=""), CSVLogger(run_dir, name="csv")],
        plugins=[AtomicCheckpointIO()],
        sync_batchnorm=section.sync_batchnorm and distributed,
        use_distributed_sampler=False,
        deterministic=section.deterministic,
        enable_progress_bar=section.progress_bar,
        enable_model_summary=False,  # train() prints one line instead (Lightning's table counts no FLOPs)
        default_root_dir=run_dir,
    )
    return trainer, module, data


def train(run: RunConfig, *, resume: str | os.PathLike | bool = False, overwrite: bool = False,
          **bounds: Any) -> Path:
    """Trains `run` (resuming from `RUN/checkpoints/last.ckpt` or a given checkpoint); returns the run folder.

    A fresh run into a folder that holds an earlier run's checkpoints is refused, so that `best.ckpt`,
    `last.ckpt` and `config.yaml` always come from one run; `overwrite` removes that run's checkpoints,
    logs and config first."""
    if not resume:
        _clear_earlier_run(run.run_dir, overwrite)
    with _one_clean_log():
        trainer, module, data = build_trainer(run, **bounds)
        ckpt_path = None
        if resume:
            ckpt_path = Path(resume) if not isinstance(resume, bool) else last_checkpoint(run.run_dir)
            if not ckpt_path.is_file():
                raise FileNotFoundError(f"nothing to resume: {ckpt_path} does not exist")
        if trainer.is_global_zero:
            with atomic_path(run.run_dir / "config.yaml") as temp:
                temp.write_text(yaml.safe_dump(run.to_dict(), sort_keys=False))
        if trainer.is_global_zero and run.trainer.progress_bar:
            parameters = count_parameters(module.model) / 1e6
            print(f"{run.model.name} ({run.model.preset}): {parameters:.2f} M parameters, training into {run.run_dir}",
                  flush=True)
        last = next(callback for callback in trainer.callbacks if isinstance(callback, LastCheckpoint))
        with deferred_signals() as last.signals:
            try:
                trainer.fit(module, datamodule=data, ckpt_path=ckpt_path, weights_only=True)
            except _Signalled as stop:
                raise Interrupted(stop.signum, f"after step {stop.step}, saved in {last.path}") from None
    return run.run_dir


def saved_step(run_dir: Path) -> str:
    """What a stopped run left to resume from, in words: the step that its `last.ckpt` holds, or none."""
    path = last_checkpoint(run_dir)
    try:
        return f"{path} holds step {read_checkpoint(path)['global_step']}"
    except FileNotFoundError:
        return f"no checkpoint was saved ({path} does not exist)"
    except CheckpointError as error:
        return str(error)


def _clear_earlier_run(run_dir: Path, overwrite: bool) -> None:
    """Refuses a run folder with checkpoints, or with `overwrite` removes what a run writes there (on the
    first process only: the others write nothing before training starts)."""
    earlier = sorted(path.name for path in (run_dir / "checkpoints").glob("*.ckpt"))
    if earlier and not overwrite:
        raise OutputExistsError(f"{run_dir} holds the checkpoints of an earlier run ({', '.join(earlier)}): "
                                f"--resume continues it, --overwrite replaces it, name=OTHER starts another")
    if overwrite and is_first_process():
        for folder in ("checkpoints", "tensorboard", "csv"):
            shutil.rmtree(run_dir / folder, ignore_errors=True)
        (run_dir / "config.yaml").unlink(missing_ok=True)


def _world_size(section: TrainerSection) -> int:
    """The number of processes: as a launcher (torchrun, SLURM) set it, else from the config's devices."""
    if launched_world_size() > 1:
        return launched_world_size()
    devices = section.devices
    if isinstance(devices, int):
        count = devices
    elif devices == "auto":
        count = torch.cuda.device_count() or 1
    else:
        count = len(str(devices).split(","))
    return max(1, count) * section.num_nodes


def _hardware(accelerator: str, precision: str) -> tuple[str, str]:
    """The accelerator and precision to use. `precision: auto` is bf16-mixed on a GPU that supports it, and
    on a CPU where a bf16 training step is measured faster than fp32 (`cpu_bf16_is_faster`)."""
    if accelerator == "auto":
        accelerator = "gpu" if torch.cuda.is_available() else "cpu"
    if accelerator in ("gpu", "cuda") and not torch.cuda.is_available():
        raise ConfigError(f"trainer.accelerator={accelerator}: this machine (or this torch build) has no CUDA "
                          f"device; use trainer.accelerator=auto or cpu")
    if accelerator == "mps" and not torch.backends.mps.is_available():
        raise ConfigError("trainer.accelerator=mps: this machine has no MPS device; use trainer.accelerator=auto "
                          "or cpu")
    if precision == "auto":
        if accelerator in ("gpu", "cuda"):
            precision = "bf16-mixed" if torch.cuda.is_bf16_supported() else "32-true"
        else:
            precision = "bf16-mixed" if accelerator == "cpu" and cpu_bf16_is_faster() else "32-true"
        logger.info("trainer.precision=auto: %s on %s", precision, accelerator)
    return accelerator, precision


@functools.cache
def cpu_bf16_is_faster(margin: float = 0.8) -> bool:
    """Whether a small convolution-and-linear training step under bf16 autocast takes at most `margin` of
    its fp32 time on this CPU (best of 3, one to two seconds in all, once a process). CPUs with AMX-BF16 run
    bf16 faster, those that emulate it slower (a 2-core Xeon without AMX: 0.20 s against fp32's 0.12 s, and
    the paper-size Swin-T's forward 3.3 s against 1.6 s); torch's own capability flags are private and
    virtual machines may hide the CPU's, so it is measured rather than looked up."""
    generator = torch.Generator().manual_seed(0)
    conv = torch.nn.Conv2d(32, 32, 3, padding=1)
    linear = torch.nn.Linear(32, 128)
    images = torch.randn(4, 32, 64, 64, generator=generator)

    def step_seconds(bf16: bool) -> float:
        best = math.inf
        for _ in range(4):  # the first is a warm-up
            start = time.perf_counter()
            with torch.autocast("cpu", torch.bfloat16, enabled=bf16):
                features = conv(images)
                loss = linear(features.flatten(2).transpose(1, 2)).float().square().mean()
            loss.backward()
            best = min(best, time.perf_counter() - start)
        return best

    fp32, bf16 = step_seconds(False), step_seconds(True)
    return bf16 <= margin * fp32


def _plain(value: Any) -> Any:
    """Lightning's AttributeDicts and other mappings as plain dicts, so that checkpoints load weights_only."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    return value

