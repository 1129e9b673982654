"""ConvLSTM encoder-decoders: `ofmpnet_lstm` and `ofmpnet_ca_lstm`."""

from __future__ import annotations

import pytest
import torch

from ofmpnet import models

RECURRENT = ("ofmpnet_lstm", "ofmpnet_ca_lstm")


@pytest.mark.parametrize("name", RECURRENT)
def test_small_model_trains(name, check_model):
    torch.manual_seed(0)
    check_model(models.create(name, preset="small"))


@pytest.mark.parametrize("name", RECURRENT)
def test_paper_size_builds(name):
    model = models.create(name)
    task = model.feature_config.task
    assert (task.grid_height_cells, task.grid_width_cells, task.num_waypoints) == (256, 256, 8)
    assert 1e6 < sum(p.numel() for p in model.parameters()) < 1e8


@pytest.mark.parametrize("name", RECURRENT)
def test_output_depends_on_the_oldest_history_frame(name, history_frame_effect):
    torch.manual_seed(0)
    assert history_frame_effect(models.create(name, preset="small"), step=0) > 1e-2


def test_ca_lstm_sees_the_agents_and_survives_an_empty_scene():
    torch.manual_seed(0)
    model = models.create("ofmpnet_ca_lstm", preset="small").eval()
    inputs = model.example_inputs(2, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        reference = model(inputs)
        inputs.agents[:, :, -1, :2] += 1.0  # move every agent's current position
        moved = model(inputs)
        assert not torch.allclose(moved[0], reference[0]) and not torch.allclose(moved[1], reference[1])
        inputs.agent_valid[0] = False  # scene 0 without any valid agent: same as no cross-attention input
        empty = model(inputs)
    assert torch.isfinite(empty).all()
    assert torch.equal(empty[1], moved[1])  # scenes stay independent in eval mode


def test_lstm_rollout_waypoints_differ():
    """Each waypoint comes from its own roll-out state, not one state copied K times."""
    torch.manual_seed(0)
    model = models.create("ofmpnet_lstm", preset="small").eval()
    with torch.no_grad():
        out = model(model.example_inputs(1, generator=torch.Generator().manual_seed(1)))
    assert all(not torch.allclose(out[:, k], out[:, k + 1]) for k in range(out.shape[1] - 1))
