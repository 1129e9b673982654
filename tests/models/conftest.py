"""The one check every model passes (timm-style), as a fixture shared by `test_all_models.py` and the
model-family test files."""

from __future__ import annotations

from collections.abc import Callable

import pytest
import torch
from torch import nn

from ofmpnet.model_inputs import OUTPUT_CHANNELS


def _check_model(model: nn.Module, batch_size: int = 2) -> torch.Tensor:
    """Forward and backward on `example_inputs` in training mode: output [B, K, 4 C, H, W] (C = the model's
    `output_classes`), float32 and
    finite; a random-projection backward giving every trainable parameter a finite, non-zero gradient (dead
    weights fail; a parameter-free model such as `cv` has none to check); equal outputs in eval mode twice.
    Returns the training-mode output."""
    generator = torch.Generator().manual_seed(0)
    inputs = model.example_inputs(batch_size, generator=generator)
    task = model.feature_config.task
    model.train()
    out = model(inputs)
    grid = (task.grid_height_cells, task.grid_width_cells)
    assert out.shape == (batch_size, task.num_waypoints, len(OUTPUT_CHANNELS) * len(model.output_classes), *grid)
    assert out.dtype == torch.float32
    assert torch.isfinite(out).all()
    trainable = [(name, p) for name, p in model.named_parameters() if p.requires_grad]
    if trainable:
        # A random projection, not out.sum(): the sum's gradient vanishes through any batch norm before the output.
        (out * torch.randn(out.shape, generator=generator)).sum().backward()
        dead = [name for name, p in trainable if p.grad is None or not p.grad.abs().sum() > 0]
        assert not dead, f"parameters without gradient: {dead}"
        assert all(torch.isfinite(p.grad).all() for _, p in trainable)
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(inputs), model(inputs))
    return out


def _history_frame_effect(model: nn.Module, step: int = 0) -> float:
    """Largest output change, in eval mode, when history frame `step`'s occupancy is flipped. Batch-norm
    running statistics are first set from one training-mode pass: with the initial ones (mean 0, var 1)
    activations are tiny and any history dependence is lost in rounding."""
    inputs = model.example_inputs(1, generator=torch.Generator().manual_seed(1))
    for module in model.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.reset_running_stats()
            module.momentum = None  # cumulative average: one pass sets the statistics
    with torch.no_grad():
        model.train()
        model(inputs)
        model.eval()
        reference = model(inputs)
        inputs.history_occupancy[:, :, step] = 1 - inputs.history_occupancy[:, :, step]
        return (model(inputs) - reference).abs().max().item()


@pytest.fixture
def history_frame_effect() -> Callable[..., float]:
    return _history_frame_effect


@pytest.fixture
def check_model() -> Callable[..., torch.Tensor]:
    return _check_model
