"""Samples: a Scene's inputs and targets as one `Batch`, built in DataLoader workers by the transform handed
to `SceneShards`, collated, pinned and cached bit for bit, on simulated and real records."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader
from torch.utils.data._utils.pin_memory import pin_memory

from ofmpnet.data import SceneShards, write_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.features import FeatureConfig
from ofmpnet.grids import build_grids
from ofmpnet.samples import WAYPOINT_KEYS, Batch, SampleBuilder, SampleCache, Targets, build_sample, collate
from ofmpnet.task import TaskConfig

SMALL = FeatureConfig(TaskConfig(grid_height_cells=64, grid_width_cells=64, sdc_y_in_grid=48, sdc_x_in_grid=32),
                      input_height_cells=96, input_width_cells=96)


@pytest.fixture(scope="module")
def one_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, list[str]]:
    """A record file of 11 small random scenes: its path and scenario ids."""
    path = tmp_path_factory.mktemp("samples") / "one.tfrecord"
    scenes = [random_scene(seed) for seed in range(11)]
    write_scenes(path, scenes)
    return str(path), [scene.scenario_id for scene in scenes]


def test_targets_from_grids():
    config = TaskConfig(grid_height_cells=64, grid_width_cells=64, sdc_y_in_grid=48, sdc_x_in_grid=32)
    scenes = [random_scene(seed, num_slots=32, num_roadgraph_points=100) for seed in (5, 6)]
    grids = build_grids(scenes, config, keys=WAYPOINT_KEYS.values())
    targets = Targets.from_grids(grids)
    assert targets.observed.shape == targets.occluded.shape == targets.flow_origin.shape == (2, 8, 64, 64)
    assert targets.flow.shape == (2, 8, 2, 64, 64) and targets.flow.dtype == torch.float32
    flow = grids[WAYPOINT_KEYS["flow"]]
    assert torch.equal(targets.flow[:, :, 0], flow[..., 0]) and torch.equal(targets.flow[:, :, 1], flow[..., 1])
    assert torch.equal(targets.observed, grids[WAYPOINT_KEYS["observed"]][..., 0].float())


def test_collate_shapes(one_file: tuple[str, list[str]]):
    pattern, _ = one_file
    loader = DataLoader(SceneShards(pattern, SampleBuilder(SMALL)), batch_size=3, collate_fn=collate)
    batch = next(iter(loader))
    inputs, targets = batch.inputs, batch.targets
    assert isinstance(batch, Batch) and len(batch) == 3 and batch.consumers is None
    t, k, n = SMALL.num_history_steps, SMALL.task.num_waypoints, SMALL.num_agents
    assert inputs.history_occupancy.shape == (3, 2, t, 96, 96)
    assert inputs.history_flow.shape == (3, 2, 96, 96)
    assert inputs.road_map.shape == (3, 9, 64, 64)
    assert inputs.agents.shape == (3, n, t, 5)
    assert inputs.agent_types.shape == (3, n, 3)
    assert inputs.agent_valid.shape == (3, n, t) and inputs.agent_valid.dtype == torch.bool
    assert targets.observed.shape == targets.occluded.shape == targets.flow_origin.shape == (3, k, 64, 64)
    assert targets.flow.shape == (3, k, 2, 64, 64)
    # The samples of the loader's workers collate to the batch that `build_sample` makes of the scenes at once.
    scenes = list(SceneShards(pattern))[:3]
    at_once = build_sample(scenes, SMALL)
    assert at_once.scenario_ids == batch.scenario_ids
    assert torch.equal(at_once.inputs.history_occupancy, inputs.history_occupancy)
    assert torch.equal(at_once.targets.flow, targets.flow)


def test_batch_pins_through_dataloader_hook(monkeypatch: pytest.MonkeyPatch, one_file: tuple[str, list[str]]):
    pattern, _ = one_file
    batch = collate([SampleBuilder(SMALL)(next(iter(SceneShards(pattern))))])
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda tensor: tensor + 1)  # no CUDA here: a visible stand-in
    pinned = pin_memory(batch)
    assert isinstance(pinned, Batch)
    assert torch.equal(pinned.targets.flow, batch.targets.flow + 1)
    assert torch.equal(pinned.inputs.agents, batch.inputs.agents + 1)


def test_real_womd_sample(womd_dir: Path):
    samples = list(SceneShards(womd_dir / "motion_data_one_example.tfrecord", SampleBuilder()))
    assert len(samples) == 1
    inputs, targets = samples[0].inputs, samples[0].targets
    config = FeatureConfig()
    assert inputs.history_occupancy.shape == (1, 2, 11, 512, 512)
    assert inputs.history_flow.shape == (1, 2, 512, 512)
    assert inputs.road_map.shape == (1, 9, 256, 256)
    assert inputs.agents.shape == (1, config.num_agents, 11, 5)
    assert targets.observed.shape == (1, 8, 256, 256) and targets.flow.shape == (1, 8, 2, 256, 256)
    assert targets.observed.sum() > 0 and inputs.agent_valid.any()


def test_sample_cache_reads_back_bit_for_bit_and_rebuilds_bad_entries(
        tmp_path: Path, one_file: tuple[str, list[str]], monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture):
    pattern, _ = one_file
    scene = next(iter(SceneShards(pattern)))
    cache = SampleCache(SampleBuilder(SMALL), str(tmp_path))
    built = cache(scene)
    entry = cache.path(scene.scenario_id)
    parts = (built.inputs, built.targets)
    raw_bytes = sum(value.numel() * value.element_size() for part in parts for value in vars(part).values())
    assert entry.is_file() and entry.stat().st_size < raw_bytes / 20

    def no_build(self, scene):
        raise AssertionError("a cached sample was built again")

    with monkeypatch.context() as patch:
        patch.setattr(SampleBuilder, "__call__", no_build)
        read = cache(scene)
    assert read.scenario_ids == built.scenario_ids
    for original, copy in zip(parts, (read.inputs, read.targets)):
        for name, value in vars(original).items():
            assert torch.equal(value, getattr(copy, name)) and value.dtype == getattr(copy, name).dtype, name

    entry.write_bytes(b"not an npz")
    with caplog.at_level("WARNING"):
        rebuilt = cache(scene)
    assert "rebuilding cached sample" in caplog.text
    assert torch.equal(rebuilt.targets.flow, built.targets.flow)
    assert SampleCache(SampleBuilder(FeatureConfig()), str(tmp_path)).path(scene.scenario_id).parent != entry.parent


def test_a_builder_can_leave_out_the_targets(one_file: tuple[str, list[str]]):
    pattern, ids = one_file
    scene = next(iter(SceneShards(pattern)))
    batch = collate([SampleBuilder(SMALL, with_targets=False)(scene)] * 2)
    assert batch.targets is None and batch.scenario_ids == [ids[0]] * 2
    assert torch.equal(batch.inputs.agents[0], build_sample(scene, SMALL).inputs.agents[0])
