"""How the learning rate and the weights move over a run: the schedules of `optimizer.schedule` and the
moving average of `trainer.ema_decay`.

- `step`: the original code's (OFMPNet tools/train.py:138-139), `lr` times `lr_gamma` every `lr_step_epochs`
  epochs, whatever the budget;
- `cosine` and `linear` follow the budget: a linear warm-up over `warmup_steps`, then a decay keyed to the
  fraction of the budget spent (`budget_progress`: steps over `max_steps`, or over `max_epochs`' worth of
  batches, and with `max_time` seconds over it, whichever is further on) that reaches `lr * lr_floor` when the
  run ends. A run stopped by `max_time` therefore ends annealed wherever the machine's speed leaves it,
  which a schedule in epochs cannot promise. (The paper, ofmpnet.tex, states no schedule; these are ours.)

The moving average is Lightning's `WeightAveraging` over `torch.optim.swa_utils.AveragedModel`, with TF's
`ExponentialMovingAverage` warm-up of the decay (`ema_average`), so that a short run's average does not
remember its random start. Validation and `best.ckpt` see the average; a checkpoint holds it as its
`state_dict` (what `evaluate` and `predict` load) and the trained weights as `current_model_state`, and a
resume continues both.
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import Timer, WeightAveraging

from ofmpnet.run_config import OptimizerSection


def budget_progress(trainer: L.Trainer, step: int) -> float:
    """The fraction of the run's budget spent after `step` optimizer steps, in [0, 1]: the larger of the step
    bound's (max_steps, else max_epochs' worth of batches) and, with max_time, the time bound's (Lightning's
    Timer, whose seconds a resume continues; validation counts, as it does for the bound)."""
    fractions = [0.0]
    total = trainer.max_steps if trainer.max_steps > 0 else trainer.estimated_stepping_batches
    if math.isfinite(total) and total > 0:
        fractions.append(step / total)
    timer = next((callback for callback in trainer.callbacks if isinstance(callback, Timer)), None)
    if timer is not None and (remaining := timer.time_remaining()) is not None:
        elapsed = timer.time_elapsed()
        fractions.append(elapsed / max(elapsed + remaining, 1e-9))
    return min(1.0, max(fractions))


def budget_factor(schedule: str, progress: float, step: int, warmup_steps: int, floor: float) -> float:
    """The learning rate's multiplier at `step` with `progress` of the budget spent: the warm-up's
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
        return budget_factor(section.schedule, budget_progress(trainer, step), step, section.warmup_steps,
                             section.lr_floor)

    return {"scheduler": torch.optim.lr_scheduler.LambdaLR(optimizer, factor), "interval": "step"}


def ema_average(decay: float):
    """AveragedModel's `avg_fn`: averaged + (1 - d) (current - averaged), d = min(decay, (1 + n) / (10 + n))
    after n updates (TF's `ExponentialMovingAverage` with `num_updates`). Tensors that are not floating point
    (BatchNorm's batch count) take the current value, and so do entries that would not be finite (the -inf of
    a shifted window's attention mask, a constant buffer)."""

    def average(averaged: torch.Tensor, current: torch.Tensor, updates: torch.Tensor) -> torch.Tensor:
        if not averaged.is_floating_point():
            return current
        rate = min(decay, (1 + float(updates)) / (10 + float(updates)))
        blended = averaged + (current - averaged) * (1 - rate)
        return torch.where(torch.isfinite(blended), blended, current)

    return average


def ema_callback(decay: float) -> WeightAveraging:
    """The moving average of the weights and buffers, updated after every optimizer step."""
    return WeightAveraging(avg_fn=ema_average(decay), use_buffers=True)
