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


def _trainer(total: float = math.inf, timer: Timer | None = None, data: bool = True):
    return SimpleNamespace(estimated_stepping_batches=total, callbacks=[] if timer is None else [timer],
                           train_dataloader=object() if data else None, world_size=1)


def test_budget_progress_reaches_its_end_on_the_last_step_of_the_bound_furthest_on():
    assert budget_progress(_trainer(total=200), 49) == 0.25
    assert budget_progress(_trainer(total=200), 199) == 1.0  # the last step runs at the floor
    assert budget_progress(_trainer(total=210, data=True), 9, warmup_steps=10) == 0.0  # the warm-up's last step
    assert budget_progress(_trainer(total=210), 109, warmup_steps=10) == 0.5  # then the decay over the rest
    assert budget_progress(_trainer(), 50) == 0.0  # no bound: the schedule stays at its peak
    assert budget_progress(_trainer(total=200, data=False), 0) == 0.0  # asked before the data are set up
    timer = Timer(duration=datetime.timedelta(seconds=100))
    timer.load_state_dict({"time_elapsed": {"train": 60.0}})  # a resumed run's seconds so far
    assert budget_progress(_trainer(timer=timer), 5) == pytest.approx(0.6)
    assert budget_progress(_trainer(total=10, timer=timer), 7) == pytest.approx(0.8)  # steps further on
    timer.load_state_dict({"time_elapsed": {"train": 130.0}})
    assert budget_progress(_trainer(timer=timer), 5) == 1.0  # past the bound: the floor, not beyond


def test_ema_average_warms_up_its_decay_and_keeps_what_cannot_be_averaged():
    average = ema_average(0.9)
    averaged = [torch.tensor([0.0, 1.0, -math.inf]), torch.tensor([3])]
    current = [torch.tensor([1.0, 1.0, -math.inf]), torch.tensor([7])]
    average(averaged, current, torch.tensor(0))  # after 0 updates the decay is min(0.9, 1 / 10)
    assert torch.equal(averaged[0], torch.tensor([0.9, 1.0, -math.inf]))
    assert torch.equal(averaged[1], torch.tensor([7]))  # an integer count takes the current one
    late = [torch.tensor([0.0, 1.0, -math.inf])]
    average(late, current[:1], torch.tensor(10**6))  # the decay is 0.9 by then
    assert late[0][0].item() == pytest.approx(0.1) and late[0][1] == 1.0 and late[0][2] == -math.inf
