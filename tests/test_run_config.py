"""Run configs: every built-in config (src/ofmpnet/configs) loads; the loss section is typed; wrong types,
unknown keys and absurd values are errors that name the file (or override), the field and what it must be."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from ofmpnet import configs
from ofmpnet.configs import ROOT as BUILTIN_CONFIGS
from ofmpnet.errors import ConfigError
from ofmpnet.losses import LossConfig
from ofmpnet.run_config import OptimizerSection, RunConfig, load_run_config, max_time_delta, run_config_from_dict
from ofmpnet.task import FieldError, TaskConfig

REPO = Path(__file__).resolve().parents[1]
CONFIGS = BUILTIN_CONFIGS
SMALL = CONFIGS / "small.yaml"


@pytest.mark.parametrize("path", sorted(CONFIGS.rglob("*.yaml")), ids=lambda path: str(path.relative_to(CONFIGS)))
def test_every_config_loads(path: Path):
    kind = configs.kind(path)
    if kind == configs.RUN:
        run = load_run_config(path)
        assert isinstance(run.loss, LossConfig) and run_config_from_dict(run.to_dict()) == run
    elif kind == configs.TASK:
        TaskConfig.load(path)


def test_the_loss_section_is_typed():
    run = load_run_config(CONFIGS / "small" / "ofmpnet_swin_t.yaml")
    assert run.loss == LossConfig(observed_iou_weight=400.0, trace_iou_weight=1000.0, flow_weight=2.0,
                                  trace_smoothing=0.01)
    assert run.trainer.ema_decay == 0.99
    # A checkpoint of an earlier version holds only the loss keys its config set.
    assert run_config_from_dict({"loss": {"flow_weight": 2}}).loss == LossConfig(flow_weight=2.0)


def _error(path: Path, overrides: list[str] = ()) -> str:
    with pytest.raises(ConfigError) as caught:
        load_run_config(path, overrides)
    return str(caught.value)


def test_a_wrong_type_names_the_file_the_field_and_the_type_in_words(tmp_path: Path):
    path = tmp_path / "x.yaml"
    path.write_text("extends: " + str(SMALL) + "\ndata:\n  batch_size: eight\n")
    assert _error(path) == f"{path}: field 'data.batch_size' must be an integer in [1, 1024], got 'eight' (a string)"
    path.write_text("model: ofmpnet_swin_t\n")
    assert _error(path).startswith(
        f"{path}: field 'model' must be a mapping of its keys (name, overrides, preset), "
        "got 'ofmpnet_swin_t' (a string)"
    )
    path.write_text("trainer:\n  progress_bar: 1\n")
    assert _error(path) == f"{path}: field 'trainer.progress_bar' must be true or false, got 1 (an integer)"


def test_an_unknown_loss_key_lists_the_valid_ones(tmp_path: Path):
    path = tmp_path / "x.yaml"
    path.write_text("loss:\n  flow_wieght: 2\n")
    assert _error(path) == (
        f"{path}: unknown key(s) 'loss.flow_wieght'; the keys of loss are: flow_average, flow_mask, "
        "flow_weight, focal_alpha, focal_gamma, observed_iou_weight, observed_weight, occluded_weight, occupancy_loss, "
        "term_weights, time_weighting, trace, trace_iou_weight, trace_smoothing, trace_weight"
    )
    assert "unknown key(s) 'unknown'; the keys are: data, loss, model, name" in _error(SMALL, ["unknown=1"])


def test_an_unreadable_base_names_the_file_that_extends_it(tmp_path: Path):
    (tmp_path / "a.yaml").write_text("extends: b.yaml\n")
    assert _error(tmp_path / "a.yaml") == (
        f"{tmp_path / 'a.yaml'} extends 'b.yaml': no such file beside it and no built-in config "
        "(`ofmpnet configs` lists the built-in ones)"
    )
    (tmp_path / "b.yaml").mkdir()
    assert _error(tmp_path / "a.yaml").startswith(f"{tmp_path / 'a.yaml'} extends 'b.yaml': no such file beside it")
    (tmp_path / "b.yaml").rmdir()
    (tmp_path / "b.yaml").write_text("data: [\n")
    assert _error(tmp_path / "a.yaml").startswith(f"{tmp_path / 'a.yaml'} extends 'b.yaml', which is not valid YAML")
    (tmp_path / "b.yaml").write_text("- a list\n")
    assert (
        _error(tmp_path / "a.yaml") == f"{tmp_path / 'a.yaml'} extends 'b.yaml', which holds no mapping at the "
        "top level"
    )
    (tmp_path / "a.yaml").write_text("extends: [b.yaml]\n")
    assert _error(tmp_path / "a.yaml") == (
        f"{tmp_path / 'a.yaml'}: field 'extends' must be the path of a config, "
        "relative to this one, or a built-in name, got ['b.yaml'] (a list)"
    )
    assert _error(tmp_path / "missing.yaml") == (
        f"config '{tmp_path / 'missing.yaml'}' is no file and no built-in config "
        "(`ofmpnet configs` lists the built-in ones)"
    )


def test_a_mistake_names_the_file_or_override_that_made_it(tmp_path: Path):
    (tmp_path / "base.yaml").write_text("optimizer:\n  lr: .nan\ndata:\n  batch_size: 2\n")
    (tmp_path / "top.yaml").write_text("extends: base.yaml\noptimizer:\n  name: adam\n")
    assert _error(tmp_path / "top.yaml") == (
        f"{tmp_path / 'base.yaml'}: field 'optimizer.lr' must be a number in (0, 10], got nan (a number)"
    )
    assert _error(tmp_path / "top.yaml", ["optimizer.lr=1e-3", "data.batch_size=0"]) == (
        f"{tmp_path / 'top.yaml'} (override data.batch_size=0): field 'data.batch_size' must be an integer in "
        "[1, 1024], got 0 (an integer)"
    )
    assert (
        _error(SMALL, ["data.batch_size.x=1"]) == f"{SMALL} (override data.batch_size.x=1): 'data.batch_size' "
        "is not a section"
    )
    assert _error(SMALL, ["batch_size"]) == f"{SMALL} (override batch_size): not key=value"
    (tmp_path / "top.yaml").write_text("extends: base.yaml\noptimizer: null\n")
    assert _error(tmp_path / "top.yaml").startswith(f"{tmp_path / 'top.yaml'}: field 'optimizer' must be a mapping")


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("optimizer.lr=-1e-3", "field 'optimizer.lr' must be a number in (0, 10], got -0.001 (a number)"),
        ("optimizer.lr=.inf", "field 'optimizer.lr' must be a number in (0, 10], got inf (a number)"),
        ("data.batch_size=-4", "field 'data.batch_size' must be an integer in [1, 1024], got -4 (an integer)"),
        (
            "trainer.max_steps=0",
            "field 'trainer.max_steps' must be -1 (no bound) or an integer in [1, 1000000000], got 0 (an integer)",
        ),
        (
            "trainer.max_epochs=-2",
            "field 'trainer.max_epochs' must be -1 (no bound) or an integer in [1, 1000000], got -2 (an integer)",
        ),
        (
            "trainer.max_time=400d",
            "field 'trainer.max_time' must be a duration of at most 365 days: seconds, 90s, 30m, "
            "2h, 1d or DD:HH:MM:SS, got '400d' (a string)",
        ),
        (
            "trainer.devices=0",
            "field 'trainer.devices' must be a count in [1, 1024], auto or device ids like '0,1', got 0 (an integer)",
        ),
        (
            "trainer.val_check_interval=1.5",
            "field 'trainer.val_check_interval' must be a step count in [1, 1000000000], "
            "a fraction of an epoch in (0, 1] or null, got 1.5 (a number)",
        ),
        (
            "trainer.precision=fp8",
            "field 'trainer.precision' must be one of auto, 32-true, bf16-mixed, 16-mixed, "
            "bf16-true, 64-true, got 'fp8' (a string)",
        ),
        ("loss.focal_gamma=.nan", "field 'loss.focal_gamma' must be a number in [0, 10], got nan (a number)"),
        (
            "loss.trace_weight=1e7",
            "field 'loss.trace_weight' must be a number in [0, 1000000], got 10000000.0 (a number)",
        ),
        ("seed=4294967296", "field 'seed' must be an integer in [0, 4294967295], got 4294967296 (an integer)"),
        ("model.preset=huge", "field 'model.preset' must be one of paper, small, got 'huge' (a string)"),
    ],
)
def test_absurd_values_are_refused_saying_what_is_expected(override: str, expected: str):
    assert _error(SMALL, [override]) == f"{SMALL} (override {override}): {expected}"


def test_validate_checks_again_what_flags_changed():
    run = load_run_config(SMALL, [f"data.root={REPO}"])
    run.trainer.max_steps = 0
    with pytest.raises(FieldError, match=r"^field 'trainer.max_steps' must be -1 \(no bound\)"):
        run.validate()


def test_max_time_takes_durations_up_to_a_year():
    assert max_time_delta("90s").total_seconds() == 90 and max_time_delta(3600).total_seconds() == 3600
    assert max_time_delta("01:02:00:00").total_seconds() == 26 * 3600 and max_time_delta("365d").days == 365
    for value in ("0", "366d", "99999999999999:00:00:00", 1e300, math.nan, "-5m", "soon"):
        with pytest.raises(FieldError, match="max_time"):
            max_time_delta(value)


def test_sections_built_in_python_are_checked_too():
    with pytest.raises(FieldError, match=r"^field 'lr' must be a number in \(0, 10\], got nan"):
        OptimizerSection(lr=math.nan)
    with pytest.raises(FieldError, match=r"^hyper-parameters: field 'optimizer.lr'"):
        run_config_from_dict({"optimizer": {"lr": math.nan}}, source="hyper-parameters")
    assert RunConfig().loss == LossConfig()


@pytest.mark.parametrize(("overrides", "message"), [
    (["optimizer.warmup_steps=10"], "field 'optimizer.warmup_steps' must be 0 with schedule: step"),
    (["trainer.ema_decay=1.0"], "field 'trainer.ema_decay' must be a decay in (0, 1) or null"),
    (["trainer.ema_decay=0.99", "trainer.precision=bf16-true"], "field 'trainer.ema_decay' must be null with "
                                                                 "precision bf16-true"),
])
def test_schedule_and_average_settings_that_would_do_nothing_are_refused(overrides, message):
    assert message in _error(SMALL, overrides)


def test_a_budget_schedule_needs_a_budget(tmp_path: Path):
    run = load_run_config(SMALL, ["optimizer.schedule=cosine", "trainer.max_epochs=-1", f"data.root={tmp_path}"])
    with pytest.raises(ConfigError, match="decays over the run's budget: give trainer.max_steps"):
        run.validate()
