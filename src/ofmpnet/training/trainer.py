"""`train` and `build_trainer`: a run config as a Lightning Trainer with its module and data, trained into
its run folder (which a fresh run refuses to share with an earlier one), with one clean log; the hardware
and precision it runs on; what a run logged (`logged`)."""

from __future__ import annotations

import contextlib
import copy
import csv
import functools
import logging
import math
import os
import shutil
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import lightning as L
import torch
import yaml
from lightning.pytorch.callbacks import Callback, LearningRateMonitor, ModelCheckpoint, TQDMProgressBar
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

from ofmpnet.atomic import atomic_path
from ofmpnet.distributed import is_first_process, launched_world_size
from ofmpnet.errors import ConfigError, OutputExistsError
from ofmpnet.metrics import METRICS
from ofmpnet.models.registry import count_parameters
from ofmpnet.run_config import RunConfig, TrainerSection, max_time_delta
from ofmpnet.samples import SampleBuilder, SampleCache
from ofmpnet.signals import Interrupted, deferred_signals
from ofmpnet.task import FieldError
from ofmpnet.training.callbacks import Throughput, TrainingClock
from ofmpnet.training.checkpoints import BEST, AtomicCheckpointIO, LastCheckpoint, Signalled, last_checkpoint
from ofmpnet.training.data import DataPosition, ShardDataModule
from ofmpnet.training.module import OccupancyFlowModule
from ofmpnet.training.schedule import ema_callback

logger = logging.getLogger(__name__)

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


def logged(run_dir: Path, key: str) -> dict[int, float]:
    """step -> the value of `key` (e.g. "train/loss", "val/train_seconds") that a run logged, from its
    `csv/version_<n>/metrics.csv` files (one per start or resume; a later one wins a step)."""
    values = {}
    for path in sorted((run_dir / "csv").glob("version_*/metrics.csv")):
        with open(path) as file:
            values.update({int(row["step"]): float(row[key]) for row in csv.DictReader(file) if row.get(key)})
    return values


def build_trainer(run: RunConfig, *, max_time: str | None = None, max_steps: int | None = None,
                  devices: int | str | None = None) -> tuple[L.Trainer, OccupancyFlowModule, ShardDataModule]:
    """The Trainer, module and data of a run (flags override the config's bounds and devices, in a copy:
    `run` itself is left as it was)."""
    run = _with_flags(run, max_time=max_time, max_steps=max_steps, devices=devices)
    run.validate()
    section = run.trainer
    world_size = _world_size(section)
    val_batch_size = _validation_batch_size(run, world_size)
    L.seed_everything(run.seed, workers=True, verbose=False)
    module = OccupancyFlowModule(run.to_dict())
    accelerator, precision = _hardware(section.accelerator, section.precision)
    builder = SampleBuilder(module.model.feature_config, classes=module.model.output_classes)
    if run.data.builds_on_device(accelerator):  # the workers only parse; each batch is built on the device
        data = ShardDataModule(run, None, device_builder=builder)
    else:
        data = ShardDataModule(run, builder if run.data.cache is None else SampleCache(builder, run.data.cache))
    callbacks = _callbacks(section, run.run_dir / "checkpoints", data.position)
    distributed = world_size > 1
    if distributed and section.sync_batchnorm and accelerator == "cpu":
        _refuse_cpu_sync_batchnorm(run, module)
    trainer = L.Trainer(
        accelerator=accelerator,
        strategy="ddp" if distributed else "auto",
        precision=precision,
        sync_batchnorm=section.sync_batchnorm and distributed,
        callbacks=callbacks,
        logger=[TensorBoardLogger(run.run_dir, name="tensorboard", version=""), CSVLogger(run.run_dir, name="csv")],
        plugins=[AtomicCheckpointIO()],
        **_trainer_options(run, val_batch_size),
    )
    return trainer, module, data


def _with_flags(run: RunConfig, *, max_time: str | None = None, max_steps: int | None = None,
                devices: int | str | None = None) -> RunConfig:
    """A copy of `run` with the command line's bounds and devices (those given) over the config's."""
    run = copy.deepcopy(run)
    for name, value in (("max_time", max_time), ("max_steps", max_steps), ("devices", devices)):
        if value is not None:
            setattr(run.trainer, name, value)
    return run


def _validation_batch_size(run: RunConfig, world_size: int) -> int:
    """One process's validation batch, once its training batch is checked too: before any work, a global
    batch that the processes cannot share is a `ConfigError` naming the field."""
    try:
        val_batch_size = run.data.device_batch_size(world_size, validation=True)
        run.data.device_batch_size(world_size)
    except FieldError as error:
        raise error.located(None, "data") from None
    return val_batch_size


def _callbacks(section: TrainerSection, checkpoints: Path, position: DataPosition) -> list[Callback]:
    """The fit's callbacks: the data position, its meters, the learning rate, `last.ckpt` and `best.ckpt`,
    the moving average of the weights and the progress bar if wanted."""
    last = LastCheckpoint(checkpoints, section.checkpoint_every_n_steps)
    best = ModelCheckpoint(dirpath=checkpoints, filename=BEST, monitor=f"val/{section.monitor}",
                           mode="max" if METRICS[section.monitor].higher_is_better else "min", save_top_k=1,
                           enable_version_counter=False)
    callbacks: list[Callback] = [
        position, Throughput(), TrainingClock(), LearningRateMonitor(logging_interval="step"), last, best,
    ]
    if section.ema_decay is not None:
        callbacks.append(ema_callback(section.ema_decay))
    if section.progress_bar:
        callbacks.append(TQDMProgressBar(refresh_rate=1))
    return callbacks


def _refuse_cpu_sync_batchnorm(run: RunConfig, module: OccupancyFlowModule) -> None:
    """A `ConfigError` for synced BatchNorm over CPU processes, if the model has BatchNorm layers."""
    batch_norms = (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)
    if any(isinstance(layer, batch_norms) for layer in module.modules()):
        raise ConfigError(f"trainer.sync_batchnorm=true: {run.model.name} has BatchNorm layers, whose statistics "
                          "torch syncs over GPU processes only; on CPU processes set trainer.sync_batchnorm=false "
                          "(each then normalises with its own batch's statistics)")


def _trainer_options(run: RunConfig, val_batch_size: int) -> dict[str, Any]:
    """The Trainer's arguments that the config alone sets: devices, bounds, clipping, logging and validation."""
    section = run.trainer
    return dict(
        devices=section.devices,
        num_nodes=section.num_nodes,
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
        use_distributed_sampler=False,
        deterministic=section.deterministic,
        enable_progress_bar=section.progress_bar,
        enable_model_summary=False,  # train() prints one line instead (Lightning's table counts no FLOPs)
        default_root_dir=run.run_dir,
    )


def train(run: RunConfig, *, resume: str | os.PathLike | bool = False, overwrite: bool = False,
          **bounds: Any) -> Path:
    """Trains `run` (resuming from `RUN/checkpoints/last.ckpt` or a given checkpoint); returns the run folder.
    `bounds` (max_time, max_steps, devices) override the config's in the run's copy, which `config.yaml`
    records; `run` itself is left as it was.

    A fresh run into a folder that holds an earlier run's checkpoints is refused, so that `best.ckpt`,
    `last.ckpt` and `config.yaml` always come from one run; `overwrite` removes that run's checkpoints,
    logs and config first."""
    run = _with_flags(run, **bounds)
    if not resume:
        _clear_earlier_run(run.run_dir, overwrite)
    with _one_clean_log():
        trainer, module, data = build_trainer(run)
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
            except Signalled as stop:
                raise Interrupted(stop.signum, f"after step {stop.step}, saved in {last.path}") from None
    return run.run_dir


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
    bf16 faster, those that emulate it slower (a 2-core Xeon without AMX took twice fp32's time;
    benchmarks/models.py times both precisions); torch's own capability flags are private and virtual
    machines may hide the CPU's, so it is measured rather than looked up."""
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
