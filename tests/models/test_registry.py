"""The registry, as timm's: a builder is registered under its own function name, once; unknown models and
presets are configuration errors."""

from __future__ import annotations

import pytest

from ofmpnet import models
from ofmpnet.errors import ConfigError
from ofmpnet.models import registry


def test_a_builder_is_registered_under_its_function_name(monkeypatch):
    models.list_models()  # the families register into the real registry first, not into the copy
    monkeypatch.setattr(registry, "_BUILDERS", dict(registry._BUILDERS))

    @registry.register_model
    def tiny_test_model(preset: str = "paper", **overrides):
        return models.create("cv", preset=preset, **overrides)

    assert "tiny_test_model" in models.list_models()
    assert models.create("tiny_test_model", preset="small").output_size == (128, 128)
    with pytest.raises(ValueError, match="registered twice"):
        registry.register_model(tiny_test_model)
    with pytest.raises(TypeError, match="no argument"):
        registry.register_model("tiny_test_model")


def test_every_registered_builder_carries_its_key_as_its_name():
    assert all(registry._BUILDERS[name].__name__ == name for name in models.list_models())


def test_unknown_model_or_preset_is_a_config_error():
    with pytest.raises(ConfigError, match="unknown model 'no_such_model'"):
        models.create("no_such_model")
    with pytest.raises(ConfigError, match="unknown preset 'huge'"):
        models.create("cv", preset="huge")
