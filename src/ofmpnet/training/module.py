"""`OccupancyFlowModule`: a registered model as a LightningModule, with the OFMPNet loss (its DDP terms over
the global batch), the configured optimizer and schedule, Waymo's metrics and pictures at validation, and
random numbers drawn per step from (seed, step, rank)."""

from __future__ import annotations

import itertools
import logging
import random
from typing import Any

import lightning as L
import numpy as np
import torch
import torch.distributed as dist
from lightning.pytorch.callbacks import WeightAveraging
from lightning.pytorch.loggers import TensorBoardLogger

from ofmpnet import models
from ofmpnet.inference import TRAINED_STATE, to_predictions
from ofmpnet.losses import OccupancyFlowLoss
from ofmpnet.metrics import MetricsAccumulator
from ofmpnet.model_inputs import ModelInputs
from ofmpnet.run_config import OPTIMIZERS, run_config_from_dict
from ofmpnet.samples import Batch
from ofmpnet.training.schedule import build_scheduler

logger = logging.getLogger(__name__)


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
        # Under DDP every term's sums are the global batch's, so DDP matches one big process.
        terms = self.criterion(output, batch.targets, over_ranks=self.trainer.world_size > 1)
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
        # Averaged over ranks, the loss is the global batch's (see `OccupancyFlowLoss`).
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
        self.log_dict({f"val/{metric.key}": float(metrics[metric.key]) for metric in self.val_metrics.metrics},
                      sync_dist=True)
        for logger_ in self.loggers:
            if isinstance(logger_, TensorBoardLogger):
                for scenario_id, image in self._images:
                    logger_.experiment.add_image(f"val/{scenario_id}", image, self.global_step, dataformats="HWC")

    def configure_optimizers(self) -> dict[str, Any]:
        section = self.run.optimizer
        optimizer = OPTIMIZERS[section.name](self.parameters(), lr=section.lr, weight_decay=section.weight_decay)
        return {"optimizer": optimizer, "lr_scheduler": build_scheduler(optimizer, section, self.trainer)}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        checkpoint["hyper_parameters"] = _plain(checkpoint.get("hyper_parameters", {}))
        checkpoint["skipped_steps"] = self.skipped_steps

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        self.skipped_steps = int(checkpoint.get("skipped_steps", 0))
        trainer = self._trainer
        averaging = trainer is not None and any(isinstance(callback, WeightAveraging) for callback in trainer.callbacks)
        if TRAINED_STATE in checkpoint and not averaging:  # resumed without trainer.ema_decay: train on from the
            checkpoint["state_dict"] = checkpoint[TRAINED_STATE]  # trained weights, not the average


def _plain(value: Any) -> Any:
    """Lightning's AttributeDicts and other mappings as plain dicts, so that checkpoints load weights_only."""
    if isinstance(value, dict):
        return {key: _plain(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(item) for item in value]
    return value

