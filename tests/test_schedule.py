"""`training.schedule`: budget schedules that end at their floor wherever the budget ends, and the moving
average of the weights (runs with them: test_train.py)."""

from __future__ import annotations

import datetime
import math
from types import SimpleNamespace

import pytest
import torch
from lightning.pytorch.callbacks import Timer

from ofmpnet.training.schedule import budget_factor, budget_progress, ema_average


@pytest.mark.parametrize("schedule", ["cosine", "linear"])
def test_budget_factor_warms_up_then_falls_to_its_floor(schedule):
    assert budget_factor(schedule, 0.0, 0, warmup_steps=4, floor=0.1) == pytest.approx(0.25)
    assert budget_factor(schedule, 0.0, 3, warmup_steps=4, floor=0.1) == pytest.approx(1.0)
    assert budget_factor(schedule, 1.0, 100, warmup_steps=4, floor=0.1) == pytest.approx(0.1)
    halfway = 0.1 + 0.9 * (0.5 * (1 + math.cos(math.pi * 0.3)) if schedule == "cosine" else 0.7)
    assert budget_factor(schedule, 0.3, 50, warmup_steps=0, floor=0.1) == pytest.approx(halfway)
    factors = [budget_factor(schedule, progress / 10, 10, 4, 0.0) for progress in range(11)]
    assert all(later < earlier for earlier, later in zip(factors, factors[1:]))
    with pytest.raises(ValueError, match="budget schedule"):
        budget_factor("step", 0.5, 1, 0, 0.0)


def _trainer(max_steps: int = -1, stepping_batches: float = math.inf, timer: Timer | None = None):
    return SimpleNamespace(max_steps=max_steps, estimated_stepping_batches=stepping_batches,
                           callbacks=[] if timer is None else [timer])


def test_budget_progress_is_the_bound_furthest_on():
    assert budget_progress(_trainer(max_steps=200), 50) == 0.25
    assert budget_progress(_trainer(stepping_batches=400), 50) == 0.125  # max_epochs' worth of batches
    assert budget_progress(_trainer(), 50) == 0.0  # no bound: the schedule stays at its peak
    timer = Timer(duration=datetime.timedelta(seconds=100))
    timer.load_state_dict({"time_elapsed": {"train": 60.0}})  # a resumed run's seconds so far
    assert budget_progress(_trainer(timer=timer), 5) == pytest.approx(0.6)
    assert budget_progress(_trainer(max_steps=10, timer=timer), 8) == pytest.approx(0.8)  # steps further on
    timer.load_state_dict({"time_elapsed": {"train": 130.0}})
    assert budget_progress(_trainer(timer=timer), 5) == 1.0  # past the bound: the floor, not beyond


def test_ema_average_warms_up_its_decay_and_keeps_what_cannot_be_averaged():
    average = ema_average(0.9)
    averaged, current = torch.tensor([0.0, 1.0, -math.inf]), torch.tensor([1.0, 1.0, -math.inf])
    # after 0 updates the decay is min(0.9, 1 / 10): nine tenths of the way to the current value
    assert torch.equal(average(averaged, current, torch.tensor(0)), torch.tensor([0.9, 1.0, -math.inf]))
    late = average(averaged, current, torch.tensor(10**6))  # the decay is 0.9 by then
    assert late[0].item() == pytest.approx(0.1) and late[1] == 1.0 and late[2] == -math.inf
    counts = torch.tensor([3]), torch.tensor([7])
    assert torch.equal(average(*counts, torch.tensor(5)), torch.tensor([7]))  # an integer count: the current one
