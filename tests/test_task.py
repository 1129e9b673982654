"""TaskConfig: Waymo's defaults, its textproto format, our YAML, and clear errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ofmpnet.errors import ConfigError
from ofmpnet.protos import occupancy_flow_metrics_pb2
from ofmpnet.task import TaskConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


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
    with pytest.raises(ConfigError, match="cannot read"):
        TaskConfig.load(tmp_path / "missing.textproto")
    with pytest.raises(ConfigError, match="multiple of num_waypoints"):
        TaskConfig(num_waypoints=7)
    with pytest.raises(ConfigError, match="pixels_per_meter"):
        TaskConfig(pixels_per_meter=0.0)
