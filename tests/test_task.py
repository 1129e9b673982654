"""TaskConfig: Waymo's defaults, its textproto format, our YAML, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from ofmpnet.configs import ROOT as BUILTIN_CONFIGS
from ofmpnet.errors import ConfigError
from ofmpnet.protos import occupancy_flow_metrics_pb2
from ofmpnet.task import TaskConfig

CONFIGS = BUILTIN_CONFIGS


def test_defaults_are_waymos_proto_defaults():
    proto = occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig()
    assert TaskConfig() == TaskConfig.from_proto(proto)
    assert len(TaskConfig.fields()) == 12
    assert TaskConfig().pixels_per_meter == float(np.float32(3.2))


def test_challenge_textproto_and_yaml_agree(womd_dir):
    assert TaskConfig.from_textproto(womd_dir / "challenge_config.textproto") == TaskConfig()
    assert TaskConfig.load(CONFIGS / "challenge.yaml") == TaskConfig()


def test_round_trip_through_proto():
    config = TaskConfig(num_waypoints=4, cumulative_waypoints=True, pixels_per_meter=1.6)
    assert TaskConfig.from_proto(config.to_proto()) == config


def test_bad_configs_raise_naming_the_problem(tmp_path):
    (tmp_path / "typo.yaml").write_text("grid_heigth_cells: 128\n")
    with pytest.raises(ConfigError, match="grid_heigth_cells"):
        TaskConfig.load(tmp_path / "typo.yaml")
    (tmp_path / "bad.textproto").write_text("num_waypoints: eight\n")
    with pytest.raises(ConfigError, match="bad.textproto"):
        TaskConfig.load(tmp_path / "bad.textproto")
    with pytest.raises(ConfigError, match="missing.textproto. is no file and no built-in config"):
        TaskConfig.load(tmp_path / "missing.textproto")
    with pytest.raises(ConfigError, match="multiple of num_waypoints"):
        TaskConfig(num_waypoints=7)
    with pytest.raises(ConfigError, match="pixels_per_meter"):
        TaskConfig(pixels_per_meter=0.0)


def test_wrong_types_and_absurd_values_name_the_file_and_the_field(tmp_path):
    path = tmp_path / "x.yaml"
    path.write_text("task:\n  num_waypoints: eight\n")
    expected = "field 'task.num_waypoints' must be an integer in [1, 1000], got 'eight' (a string)"
    assert str(_error(path)) == f"{path}: {expected}"
    for text, expected in [
        ("num_waypoints: 0", "field 'num_waypoints' must be an integer in [1, 1000], got 0 (an integer)"),
        (
            "grid_width_cells: 1000000",
            "field 'grid_width_cells' must be an integer in [1, 2048], got 1000000 (an integer)",
        ),
        (
            "agent_points_per_side_width: -16",
            "field 'agent_points_per_side_width' must be an integer in [1, 256], got -16 (an integer)",
        ),
        ("pixels_per_meter: .nan", "field 'pixels_per_meter' must be a number in (0, 100], got nan (a number)"),
        (
            "normalize_sdc_yaw: yes please",
            "field 'normalize_sdc_yaw' must be true or false, got 'yes please' (a string)",
        ),
        ("num_waypoints: 7", "field 'num_future_steps' must be a multiple of num_waypoints=7, got 80 (an integer)"),
    ]:
        path.write_text(text + "\n")
        assert str(_error(path)) == f"{path}: {expected}"
    path.write_text("task:\n  num_waypoints: 4\nmodel: {}\n")
    assert str(_error(path)) == f"{path}: unknown key(s) 'model' beside 'task'"
    path.write_text("task: 8\n")
    assert str(_error(path)).startswith(f"{path}: field 'task' must be a mapping of its keys (agent_points_per_side")
    textproto = tmp_path / "x.textproto"
    textproto.write_text("grid_height_cells: 1000000\n")
    assert str(_error(textproto)) == (
        f"{textproto}: field 'grid_height_cells' must be an integer in [1, 2048], got 1000000 (an integer)"
    )


def _error(path) -> ConfigError:
    with pytest.raises(ConfigError) as caught:
        TaskConfig.load(path)
    return caught.value
