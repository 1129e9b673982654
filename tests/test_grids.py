"""Ground-truth grids: exact parity with Waymo's reference outputs, and the properties around it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from ofmpnet.data import SceneError, read_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.data.scene import CURRENT_STEP, NUM_STEPS, TYPE_VEHICLE
from ofmpnet.errors import ConfigError
from ofmpnet.grids import ALL_KEYS, TRAINING_KEYS, build_grids
from ofmpnet.reference_math import eigen_sincos, libm_sincos
from ofmpnet.task import TaskConfig

SMALL = TaskConfig(
    cumulative_waypoints=True, grid_height_cells=128, grid_width_cells=128, sdc_y_in_grid=96, sdc_x_in_grid=64,
    pixels_per_meter=1.6, agent_points_per_side_length=24, agent_points_per_side_width=8,
)


@pytest.fixture(scope="module")
def example_scene(womd_dir):
    (scene,) = read_scenes(womd_dir / "motion_data_one_example.tfrecord")
    return scene


@pytest.mark.parametrize("name", ["challenge", "small"])
def test_golden_grids_equal_reference(womd_dir, example_scene, name):
    config = TaskConfig.from_textproto(womd_dir / f"{name}_config.textproto")
    ours = build_grids(example_scene, config).to_numpy(0)
    golden = np.load(womd_dir / "golden" / f"one_example_{name}_grids.npz")
    assert sorted(ours) == sorted(golden.files)
    for key in golden.files:
        assert ours[key].dtype == np.float32, key
        assert ours[key].shape == golden[key].shape, key
        np.testing.assert_array_equal(ours[key], golden[key], err_msg=key)


def test_small_config_textproto_is_the_one_tested(womd_dir):
    assert TaskConfig.from_textproto(womd_dir / "small_config.textproto") == SMALL


@pytest.mark.parametrize("config", [TaskConfig(), SMALL], ids=["challenge", "small"])
def test_requested_subset_equals_the_full_build(config):
    scenes = [random_scene(seed) for seed in (1, 2)]
    full = build_grids(scenes, config)
    subset = build_grids(scenes, config, keys=TRAINING_KEYS)
    assert subset.keys() == list(TRAINING_KEYS)
    for key in TRAINING_KEYS:
        torch.testing.assert_close(subset[key], full[key], rtol=0, atol=0, msg=key)
    one = build_grids(scenes, config, keys=["waypoint/cyclists/flow"])
    torch.testing.assert_close(one["waypoint/cyclists/flow"], full["waypoint/cyclists/flow"], rtol=0, atol=0)


def test_batch_equals_scenes_one_by_one():
    scenes = [random_scene(seed, num_slots=slots) for seed, slots in ((3, 128), (4, 64), (5, 128))]
    batch = build_grids(scenes, TaskConfig())
    for i, scene in enumerate(scenes):
        alone = build_grids(scene, TaskConfig()).to_numpy(0)
        together = batch.to_numpy(i)
        for key in ALL_KEYS:
            np.testing.assert_array_equal(together[key], alone[key], err_msg=f"scene {i} {key}")
    assert batch.scenario_ids == [scene.scenario_id for scene in scenes]


def _two_vehicle_scene() -> tuple:
    """The SDC parked at the origin heading up (+y), and a vehicle driving +x at 0.5 m a step."""
    scene = random_scene(0, num_slots=8, num_agents=2)
    steps = np.arange(NUM_STEPS, dtype=np.float32)
    sdc, other = scene.sdc_index, 1 - scene.sdc_index
    scene.valid[:] = False
    scene.valid[:2] = True
    scene.agent_type[:2] = TYPE_VEHICLE
    scene.x[sdc], scene.y[sdc], scene.bbox_yaw[sdc] = 0.0, 0.0, np.float32(math.pi / 2)
    scene.x[other], scene.y[other], scene.bbox_yaw[other] = 0.5 * (steps - CURRENT_STEP) - 25.0, 20.0, 0.0
    scene.length[:2], scene.width[:2], scene.height[:2] = 4.0, 2.0, 1.5  # not WOMD's -1 of the steps made valid
    return scene.validate(), other


def test_flow_points_backward_to_where_the_agent_was():
    scene, _ = _two_vehicle_scene()
    config = TaskConfig()
    grids = build_grids(scene, config).to_numpy(0)
    flow = grids["waypoint/vehicles/flow"]  # [8, H, W, 2]
    observed = grids["waypoint/vehicles/observed_occupancy"][..., 0]
    origin = grids["waypoint/vehicles/flow_origin_occupancy"][..., 0]
    for k in range(config.num_waypoints):
        moving = flow[k, ..., 0] != 0
        # 0.5 m a step for 10 steps is 16 cells at 3.2 px/m, to the left of where the vehicle is now.
        assert np.all(flow[k, ..., 0][moving] == -16.0)
        assert np.all(flow[k, ..., 1] == 0.0)
        # Flow sits on the later boxes of the moving vehicle, and nowhere off its box.
        assert moving.sum() > 0 and np.all(observed[k][moving] == 1)
        rows, cols = np.nonzero(moving)
        earlier = origin[k][rows, cols + flow[k, rows, cols, 0].astype(int)]
        assert np.all(earlier == 1), "each flow vector must land on the flow-origin occupancy"


def test_occluded_agent_only_in_occluded_grids():
    scene, other = _two_vehicle_scene()
    scene.valid[other, : CURRENT_STEP + 1] = False
    grids = build_grids(scene, TaskConfig()).to_numpy(0)
    assert grids["waypoint/vehicles/occluded_occupancy"].sum() > 0
    sdc_scene = dataclasses.replace(scene, valid=scene.valid & scene.is_sdc[:, None])
    sdc_only = build_grids(sdc_scene, TaskConfig()).to_numpy(0)
    np.testing.assert_array_equal(
        grids["waypoint/vehicles/observed_occupancy"], sdc_only["waypoint/vehicles/observed_occupancy"]
    )
    assert grids["timestep/vehicles/past_occupancy"].sum() == sdc_only["timestep/vehicles/past_occupancy"].sum()


def test_sdc_is_at_its_grid_cell_heading_up(example_scene):
    config = TaskConfig()
    current = build_grids(example_scene, config, keys=["timestep/vehicles/current_occupancy"])
    grid = current["timestep/vehicles/current_occupancy"][0, ..., 0]
    assert grid[config.sdc_y_in_grid, config.sdc_x_in_grid] == 1
    length = example_scene.length[example_scene.sdc_index, CURRENT_STEP] * config.pixels_per_meter
    column = grid[:, config.sdc_x_in_grid].numpy()
    run = np.flatnonzero(column[config.sdc_y_in_grid - int(length) : config.sdc_y_in_grid + int(length)])
    assert len(run) >= int(length) - 1, "the SDC's box must extend along the grid's vertical axis"


def test_bad_inputs_raise_clear_errors():
    scene = random_scene(9)
    with pytest.raises(ConfigError, match="unknown grid key"):
        build_grids(scene, keys=["waypoint/vehicles/speed"])
    with pytest.raises(SceneError, match="exactly one SDC"):
        build_grids(dataclasses.replace(scene, is_sdc=np.zeros_like(scene.is_sdc)))
    with pytest.raises(ValueError, match="at least one scene"):
        build_grids([])
    with pytest.raises(ConfigError, match="91 steps, the config needs 51"):
        build_grids(scene, TaskConfig(num_future_steps=40, num_waypoints=4))
    with pytest.raises(ConfigError, match="no flow origin"):
        build_grids(scene, TaskConfig(num_waypoints=4))


# Inputs where TensorFlow's float32 sine and cosine (TF 2.13, CPU) differ from the correctly rounded
# values; bit patterns (input, sin, cos) as TF computed them.
TF_SINCOS = [
    (0x3F4914BA, 0x3F350866, 0x3F350180), (0x4021F711, 0x3F12D720, 0xBF51B318),
    (0x406F8729, 0xBF10C433, 0xBF5322FC), (0x401EFD5F, 0x3F1C6D59, 0xBF4AA61A),
    (0xC078B172, 0x3F2D6AD3, 0xBF3C5094), (0xC021D940, 0xBF1338C2, 0xBF516E98),
    (0xC075A64E, 0x3F2444F1, 0xBF44587A), (0x3F8E1479, 0x3F654C80, 0x3EE3AAB4),
    (0x401B6604, 0x3F278BD4, 0xBF418E90), (0xC0725412, 0x3F19DD11, 0xBF4C9A22),
    (0x3F759A6E, 0x3F519F84, 0x3F12F312), (0x407E58CA, 0xBF3D5ADE, 0xBF2C47E8),
]


def test_eigen_sincos_matches_tensorflow_bit_for_bit():
    bits = np.array(TF_SINCOS, dtype=np.uint32)
    angle = torch.from_numpy(bits[:, 0].view(np.float32).copy())
    sine, cosine = eigen_sincos(angle)
    np.testing.assert_array_equal(sine.numpy().view(np.uint32), bits[:, 1])
    np.testing.assert_array_equal(cosine.numpy().view(np.uint32), bits[:, 2])
    assert not np.array_equal(torch.sin(angle).numpy().view(np.uint32), bits[:, 1])


def test_eigen_sincos_is_accurate_everywhere():
    angle = torch.linspace(-20000.0, 20000.0, 400_001, dtype=torch.float32)
    sine, cosine = eigen_sincos(angle)
    wide = angle.double()
    assert torch.max(torch.abs(sine.double() - torch.sin(wide))) < 3e-7 * 4
    assert torch.max(torch.abs(cosine.double() - torch.cos(wide))) < 3e-7 * 4


def test_libm_sincos_is_accurate():
    angles = np.linspace(-math.pi, math.pi, 101, dtype=np.float32)
    sine, cosine = libm_sincos(angles)
    np.testing.assert_allclose(sine, np.sin(angles.astype(np.float64)), atol=1.2e-7)
    np.testing.assert_allclose(cosine, np.cos(angles.astype(np.float64)), atol=1.2e-7)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_gpu_grids_equal_cpu_grids():
    scenes = [random_scene(seed) for seed in (11, 12)]
    cpu = build_grids(scenes, TaskConfig())
    gpu = build_grids(scenes, TaskConfig(), device="cuda")
    for key in ALL_KEYS:
        torch.testing.assert_close(gpu[key].cpu(), cpu[key], rtol=0, atol=0, msg=key)
