"""How the learning rate and the weights move over a run: the schedules of `optimizer.schedule` and the
moving average of `trainer.ema_decay`.

- `step`: the original code's (OFMPNet tools/train.py:138-139), `lr` times `lr_gamma` every `lr_step_epochs`
  epochs, whatever the budget;
- `cosine` and `linear` follow the budget: a linear warm-up over `warmup_steps`, then a decay keyed to the
  fraction of the budget spent (`budget_progress`: the steps after the warm-up over those that max_steps
  and max_epochs allow, and with `max_time` the seconds over it, whichever is further on) that reaches
  `lr * lr_floor` on the run's last step. A run stopped by `max_time` therefore ends annealed wherever the
  machine's speed leaves it, which a schedule in epochs cannot promise. (The paper, ofmpnet.tex, states no
  schedule; these are ours.)

The moving average is Lightning's `WeightAveraging` over `torch.optim.swa_utils.AveragedModel`, with TF's
`ExponentialMovingAverage` warm-up of the decay (`ema_average`), so that a short run's average does not
remember its random start. Validation and `best.ckpt` see the average; a checkpoint holds it as its
`state_dict` (what `evaluate` and `predict` load) and the trained weights as `current_model_state`, and a
resume continues both. A checkpoint with an average resumed without `ema_decay` trains on from its trained
weights (`OccupancyFlowModule.on_load_checkpoint`).
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Timer, WeightAveraging

from ofmpnet.run_config import OptimizerSection


def budget_progress(trainer: L.Trainer, step: int, warmup_steps: int = 0) -> float:
    """The fraction of the decay done at optimizer step `step` (0-based), in [0, 1]: the larger of the step
    bound's, (step + 1 - warmup_steps) / (total - warmup_steps) with total the steps that max_steps and
    max_epochs allow (so that the last step runs at the floor), and, with max_time, the time bound's
    (Lightning's Timer, whose seconds a resume continues; validation counts, as it does for the bound; under
    DDP rank 0's, so that every rank sets one rate). 0 before the training data are set up: LambdaLR asks for
    step 0's rate inside `configure_optimizers`, where counting the batches would set up the data before a
    resume has restored the epoch."""
    if trainer.train_dataloader is None:
        return 0.0
    fractions = [0.0]
    total = trainer.estimated_stepping_batches
    if math.isfinite(total) and total > 0:
        fractions.append((step + 1 - warmup_steps) / max(total - warmup_steps, 1))
    timer = next((callback for callback in trainer.callbacks if isinstance(callback, Timer)), None)
    if timer is not None and (remaining := timer.time_remaining()) is not None:
        elapsed = timer.time_elapsed()
        fraction = elapsed / max(elapsed + remaining, 1e-9)
        fractions.append(trainer.strategy.broadcast(fraction) if trainer.world_size > 1 else fraction)
    return min(1.0, max(fractions))


def budget_factor(schedule: str, progress: float, step: int, warmup_steps: int, floor: float) -> float:
    """The learning rate's multiplier at `step` with `progress` of the decay done: the warm-up's
    min(1, (step + 1) / warmup_steps) times the decay from 1 to `floor` (cosine or linear in `progress`)."""
    warmup = min(1.0, (step + 1) / warmup_steps) if warmup_steps > 0 else 1.0
    if schedule == "cosine":
        decay = 0.5 * (1 + math.cos(math.pi * progress))
    elif schedule == "linear":
        decay = 1 - progress
    else:
        raise ValueError(f"not a budget schedule: {schedule!r}")
    return warmup * (floor + (1 - floor) * decay)


def build_scheduler(optimizer: torch.optim.Optimizer, section: OptimizerSection, trainer: L.Trainer
                    ) -> dict[str, Any]:
    """Lightning's `lr_scheduler` entry for the run's optimizer `section`."""
    if section.schedule == "step":
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=section.lr_step_epochs,
                                                    gamma=section.lr_gamma)
        return {"scheduler": scheduler, "interval": "epoch"}

    def factor(step: int) -> float:  # a plain function: LambdaLR's state_dict keeps no copy of it
        progress = budget_progress(trainer, step, section.warmup_steps)
        return budget_factor(section.schedule, progress, step, section.warmup_steps, section.lr_floor)

    return {"scheduler": torch.optim.lr_scheduler.LambdaLR(optimizer, factor), "interval": "step"}


def ema_average(decay: float):
    """AveragedModel's `multi_avg_fn`: each averaged tensor a <- a + (1 - d) (current - a), with
    d = min(decay, (1 + n) / (10 + n)) after n updates (TF's `ExponentialMovingAverage` with `num_updates`;
    one host sync a step, for n). Tensors that are not floating point (BatchNorm's batch count) take the
    current value, and so do entries equal to it (which keeps the -inf of a shifted window's attention
    mask, and every constant buffer, exact)."""

    def average(averaged: list[torch.Tensor], current: list[torch.Tensor], updates: torch.Tensor) -> None:
        rate = 1 - min(decay, (1 + float(updates)) / (10 + float(updates)))
        for mean, value in zip(averaged, current):
            if mean.is_floating_point():
                mean.copy_(torch.where(mean == value, value, mean + (value - mean) * rate))
            else:
                mean.copy_(value)

    return average


def ema_callback(decay: float) -> WeightAveraging:
    """The moving average of the weights and buffers, updated after every optimizer step."""
    return WeightAveraging(multi_avg_fn=ema_average(decay), use_buffers=True)
