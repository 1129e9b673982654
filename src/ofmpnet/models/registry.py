"""Model registry in the manner of timm: `@register_model` on a builder registers it under the builder's
own name, `create(name, ...)` builds it, and the model knows what it was built as (`model.spec`, as timm's
`pretrained_cfg`); and the numbers of a model card (`count_parameters`, `count_macs`)."""

from __future__ import annotations

import dataclasses
import importlib
import math
from collections.abc import Callable
from typing import Any

import torch
from torch import nn
from torch.utils import flop_counter

from ofmpnet.errors import ConfigError
from ofmpnet.models.base import PRESETS

_BUILDERS: dict[str, Callable[..., nn.Module]] = {}


@dataclasses.dataclass(frozen=True)
class ModelSpec:
    """What `create` built a model as: its registered name, preset and keyword overrides (what a checkpoint's
    `hyper_parameters["model"]` holds)."""

    name: str
    preset: str
    overrides: dict[str, Any]


# Modules whose import registers models; each file is one model family.
_FAMILIES: tuple[str, ...] = (
    "ofmpnet.models.baseline",
    "ofmpnet.models.swin",
    "ofmpnet.models.unets",
)


def register_model(builder: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
    """Registers `builder(preset: str = "paper", **overrides) -> nn.Module` under its own name,
    `builder.__name__` (as timm's `register_model`); a name registered twice is a programming error."""
    if not callable(builder):
        raise TypeError(f"@register_model takes no argument (the builder's name is the key), got {builder!r}")
    name = builder.__name__
    if name in _BUILDERS:
        raise ValueError(f"model {name!r} is registered twice")
    _BUILDERS[name] = builder
    return builder


def _load_families() -> None:
    for module in _FAMILIES:
        importlib.import_module(module)


def list_models() -> list[str]:
    """Names of every registered model, sorted."""
    _load_families()
    return sorted(_BUILDERS)


def learned_models() -> list[str]:
    """Names of the registered models with trainable parameters (the parameter-free baselines left out),
    sorted."""
    return [name for name in list_models() if count_parameters(create(name, preset="small"))]


def create(name: str, preset: str = "paper", **overrides) -> nn.Module:
    """Builds model `name` at `preset` size ("paper": the challenge's 256x256 grid; "small": 128x128 and
    narrow, for a 2-core CPU), with keyword `overrides` of its config; the model's `spec` says so."""
    _load_families()
    if name not in _BUILDERS:
        raise ConfigError(f"unknown model {name!r}; known: {', '.join(sorted(_BUILDERS)) or 'none'}")
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    if not overrides:
        model = _BUILDERS[name](preset=preset)
    else:
        try:
            model = _BUILDERS[name](preset=preset, **overrides)
        # An option the model does not take, or a value it refuses or that breaks it (a negative width is
        # torch's RuntimeError, zero heads a ZeroDivisionError).
        except (TypeError, ValueError, RuntimeError, ZeroDivisionError, AssertionError) as error:
            raise ConfigError(f"model {name!r} cannot be built with {overrides}: {error}") from error
    model.spec = ModelSpec(name, preset, dict(overrides))
    return model


def count_parameters(model: nn.Module) -> int:
    """Trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def _sdpa_cpu_flops(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of attention (Q K^T and A V) for any leading dims: CPU's flash kernel has no formula."""
    rows = math.prod(query_shape[:-1])
    return 2 * rows * key_shape[-2] * (query_shape[-1] + value_shape[-1])


def _cpu_lstm_layer_flops(input_shape, weight_ih_shape, weight_hh_shape, *args, out_shape=None, **kwargs) -> int:
    """FLOPs of one LSTM layer on CPU (`mkldnn_rnn_layer`): the input and hidden gate products at every step
    of every sequence; the element-wise gate arithmetic is left out, as for other layers."""
    rows = math.prod(input_shape[:-1])
    return 2 * rows * (math.prod(weight_ih_shape) + math.prod(weight_hh_shape))


def count_macs(model: nn.Module, inputs: object) -> int:
    """Multiply-adds of one forward of `model(inputs)` (no gradients): FlopCounterMode's FLOPs / 2, with
    CPU attention and LSTM layers counted too (FlopCounterMode has no formula for either)."""
    for op, formula in ((torch.ops.aten._scaled_dot_product_flash_attention_for_cpu, _sdpa_cpu_flops),
                        (torch.ops.aten.mkldnn_rnn_layer, _cpu_lstm_layer_flops)):
        if op not in flop_counter.flop_registry:
            flop_counter.register_flop_formula(op)(formula)
    with torch.no_grad(), flop_counter.FlopCounterMode(display=False) as counter:
        model(inputs)
    return counter.get_total_flops() // 2
