"""Model registry in the manner of timm: `@register_model(name)` on a builder, `create(name, ...)`."""

from __future__ import annotations

import importlib
from collections.abc import Callable

from torch import nn

_BUILDERS: dict[str, Callable[..., nn.Module]] = {}
PRESETS = ("paper", "small")
# Modules whose import registers models; each file is one model family.
_FAMILIES: tuple[str, ...] = ()


def register_model(name: str) -> Callable[[Callable[..., nn.Module]], Callable[..., nn.Module]]:
    """Registers `builder(preset: str = "paper", **overrides) -> nn.Module` under `name`."""

    def decorate(builder: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
        if name in _BUILDERS:
            raise ValueError(f"model {name!r} is registered twice")
        _BUILDERS[name] = builder
        return builder

    return decorate


def _load_families() -> None:
    for module in _FAMILIES:
        importlib.import_module(module)


def list_models() -> list[str]:
    """Names of every registered model, sorted."""
    _load_families()
    return sorted(_BUILDERS)


def create(name: str, preset: str = "paper", **overrides) -> nn.Module:
    """Builds model `name` at `preset` size ("paper": the challenge's 256x256 grid; "small": 128x128 and
    narrow, for a 2-core CPU), with keyword `overrides` of its config."""
    _load_families()
    if name not in _BUILDERS:
        raise KeyError(f"unknown model {name!r}; known: {', '.join(sorted(_BUILDERS)) or 'none'}")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
    return _BUILDERS[name](preset=preset, **overrides)
