"""Samples: a Scene's inputs and targets as one `Batch`, built in DataLoader workers by the transform handed
to `SceneShards`, collated, pinned and cached bit for bit, on simulated and real records."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader
from torch.utils.data._utils.pin_memory import pin_memory

from ofmpnet import samples
from ofmpnet.data import SceneShards, read_scenes, write_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.data.scene import TYPE_VEHICLE
from ofmpnet.errors import ConfigError
from ofmpnet.grids import build_grids
from ofmpnet.model_inputs import LANE_DIRECTION, ROAD_MAP_CHANNELS, VEHICLES_ONLY, FeatureConfig
from ofmpnet.samples import (
    WAYPOINT_KEYS,
    Batch,
    ParsedScenes,
    SampleBuilder,
    SampleCache,
    Targets,
    build_sample,
    build_targets,
    collate,
)
from ofmpnet.task import TaskConfig

ALL_CLASSES = ("vehicles", "pedestrians", "cyclists")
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
    assert inputs.road_map.shape == (3, len(ROAD_MAP_CHANNELS), 64, 64)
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
    assert inputs.road_map.shape == (1, len(ROAD_MAP_CHANNELS), 256, 256)
    assert inputs.agents.shape == (1, config.num_agents, 11, 5)
    assert targets.observed.shape == (1, 8, 256, 256) and targets.flow.shape == (1, 8, 2, 256, 256)
    assert targets.observed.sum() > 0 and inputs.agent_valid.any()


def _tensors(part) -> dict[str, torch.Tensor]:
    """The tensor fields of ModelInputs or Targets, those left None out."""
    return {name: value for name, value in vars(part).items() if value is not None}


@pytest.mark.parametrize("classes", [VEHICLES_ONLY, ALL_CLASSES], ids=["vehicles", "all_classes"])
def test_sample_cache_reads_back_bit_for_bit_and_rebuilds_bad_entries(
        tmp_path: Path, one_file: tuple[str, list[str]], monkeypatch: pytest.MonkeyPatch,
        caplog: pytest.LogCaptureFixture, classes: tuple[str, ...]):
    """An entry holds what was built, the other classes' targets too where asked for (and only then)."""
    pattern, _ = one_file
    scene = next(scene for scene in SceneShards(pattern) if (scene.agent_type != TYPE_VEHICLE).any())
    cache = SampleCache(SampleBuilder(SMALL, classes=classes), str(tmp_path))
    built = cache(scene)
    assert built.targets.num_classes == len(classes)
    if classes == ALL_CLASSES:
        assert built.targets.other_observed.shape == (1, 2, 8, 64, 64) and built.targets.other_flow.any()
    entry = cache.path(scene.scenario_id)
    parts = (built.inputs, built.targets)
    raw_bytes = sum(value.numel() * value.element_size() for part in parts for value in _tensors(part).values())
    assert entry.is_file() and entry.stat().st_size < raw_bytes / 20

    def no_build(self, scene):
        raise AssertionError("a cached sample was built again")

    with monkeypatch.context() as patch:
        patch.setattr(SampleBuilder, "__call__", no_build)
        read = cache(scene)
    assert read.scenario_ids == built.scenario_ids
    for original, copy in zip(parts, (read.inputs, read.targets)):
        assert _tensors(original).keys() == _tensors(copy).keys()
        for name, value in _tensors(original).items():
            assert torch.equal(value, getattr(copy, name)) and value.dtype == getattr(copy, name).dtype, name
            if value.is_floating_point():  # bit for bit: the sign of a zero too
                assert torch.equal(value.view(torch.int32), getattr(copy, name).view(torch.int32)), name
    signed = built.targets.flow.clone()
    signed.view(-1)[:2] = torch.tensor([-0.0, 0.1])
    signed_sample = Batch(built.scenario_ids, built.inputs, dataclasses.replace(built.targets, flow=signed))
    np.savez_compressed(tmp_path / "signed.npz", **samples._encode_sample(signed_sample))
    back = samples._decode_sample(tmp_path / "signed.npz", "signed").targets.flow.view(-1)
    assert back[0].item() == 0 and torch.signbit(back[0]) and back[1].item() == np.float32(0.1)

    entry.write_bytes(b"not an npz")
    with caplog.at_level("WARNING"):
        rebuilt = cache(scene)
    assert "rebuilding cached sample" in caplog.text
    assert torch.equal(rebuilt.targets.flow, built.targets.flow)
    assert SampleCache(SampleBuilder(FeatureConfig()), str(tmp_path)).path(scene.scenario_id).parent != entry.parent
    other = ALL_CLASSES if classes == VEHICLES_ONLY else VEHICLES_ONLY
    assert SampleCache(SampleBuilder(SMALL, classes=other), str(tmp_path)).path(scene.scenario_id) != entry


def test_sample_cache_keeps_a_real_scenes_lane_directions(tmp_path: Path, womd_dir: Path):
    """A real scene's road map, fractional lane directions and all, reads back bit for bit."""
    (scene,) = read_scenes(womd_dir / "motion_data_one_example.tfrecord")
    cache = SampleCache(SampleBuilder(SMALL), str(tmp_path))
    built = cache(scene)
    direction = built.inputs.road_map[:, LANE_DIRECTION]
    assert ((direction != 0) & (direction.abs() != 1)).sum() > 10  # fractions, not 0/1
    read = cache(scene)
    assert torch.equal(read.inputs.road_map, built.inputs.road_map)


def test_a_builder_can_leave_out_the_targets(one_file: tuple[str, list[str]]):
    pattern, ids = one_file
    scene = next(iter(SceneShards(pattern)))
    batch = collate([SampleBuilder(SMALL, with_targets=False)(scene)] * 2)
    assert batch.targets is None and batch.scenario_ids == [ids[0]] * 2
    assert torch.equal(batch.inputs.agents[0], build_sample(scene, SMALL).inputs.agents[0])


def test_targets_of_every_class_are_waymos_reference_grids(womd_dir: Path):
    """Targets of all three classes of the real sample at the challenge config: each class's (`for_class`)
    equal Waymo's `waypoint/<class>/*` grids cell for cell, in the order asked for; the vehicles' fields are
    those of vehicles-only targets."""
    (scene,) = read_scenes(womd_dir / "motion_data_one_example.tfrecord")
    task = TaskConfig.from_textproto(womd_dir / "challenge_config.textproto")
    golden = np.load(womd_dir / "golden" / "one_example_challenge_grids.npz")
    order = ("vehicles", "cyclists", "pedestrians")
    targets = build_targets(scene, task, order)
    assert targets.num_classes == 3 and targets.other_flow.shape == (1, 2, 8, 2, 256, 256)
    for index, agents in enumerate(order):
        mine = targets.for_class(index)
        for field, grid in (("observed", "observed_occupancy"), ("occluded", "occluded_occupancy"),
                            ("flow_origin", "flow_origin_occupancy")):
            np.testing.assert_array_equal(getattr(mine, field)[0].numpy(), golden[f"waypoint/{agents}/{grid}"][..., 0],
                                          err_msg=f"{agents} {field}")
        np.testing.assert_array_equal(mine.flow[0].movedim(1, -1).numpy(), golden[f"waypoint/{agents}/flow"],
                                      err_msg=f"{agents} flow")
        assert mine.observed.sum() > 0 and mine.flow.abs().sum() > 0, agents  # the comparison sees occupancy
    vehicles = build_targets(scene, task)
    assert vehicles.num_classes == 1 and vehicles.other_observed is None
    assert all(torch.equal(getattr(vehicles, name), getattr(targets, name))
               for name in ("observed", "occluded", "flow_origin", "flow"))


def test_classes_are_checked_and_collate_keeps_the_other_classes(one_file: tuple[str, list[str]]):
    pattern, _ = one_file
    for wrong in (("pedestrians",), ("vehicles", "vehicles"), ("vehicles", "trucks")):
        with pytest.raises(ConfigError, match="output_classes"):
            SampleBuilder(SMALL, classes=wrong)
    scenes = list(SceneShards(pattern))[:3]
    batch = collate([SampleBuilder(SMALL, classes=ALL_CLASSES)(scene) for scene in scenes])
    at_once = build_sample(scenes, SMALL, classes=ALL_CLASSES)
    assert batch.targets.other_flow.shape == (3, 2, 8, 2, 64, 64)
    for name in ("other_observed", "other_occluded", "other_flow_origin", "other_flow", "flow"):
        assert torch.equal(getattr(batch.targets, name), getattr(at_once.targets, name)), name
    moved = batch.to("cpu").targets
    assert torch.equal(moved.other_flow, batch.targets.other_flow)
    assert collate([SampleBuilder(SMALL)(scenes[0])]).targets.other_flow is None


def _assert_batches_equal(a: Batch, b: Batch) -> None:
    assert a.scenario_ids == b.scenario_ids
    for part in ("inputs", "targets"):
        for name, value in vars(getattr(a, part)).items():
            other = getattr(getattr(b, part), name)
            assert (value is None) == (other is None), (part, name)
            if value is not None:
                assert value.dtype == other.dtype and torch.equal(value, other), (part, name)
    for name in ("consumers", "records"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("data", ["womd", "random"])
def test_a_batch_built_on_the_device_is_the_workers_samples_bit_for_bit(data: str, womd_dir: Path, tmp_path: Path):
    """`data.build_on: device`: the workers only parse (`ParsedScenes`), and the scenes of a batch are built
    together (`SampleBuilder.build`); inputs and targets of every class equal the samples built one by one in
    the workers, at the paper's config, on the two golden WOMD records and on random scenes, through tagged
    SceneShards and 2 DataLoader workers."""
    if data == "womd":
        paths = [str(womd_dir / name) for name in ("motion_data_one_example.tfrecord",
                                                   "motion_data_one_scenario.tfrecord")]
    else:
        paths = [str(tmp_path / f"{i}.tfrecord") for i in range(2)]
        for i, path in enumerate(paths):
            write_scenes(path, [random_scene(seed) for seed in range(3 * i, 3 * i + 3)])
    builder = SampleBuilder(FeatureConfig(), classes=ALL_CLASSES)

    def batches(transform) -> list:
        dataset = SceneShards(paths, transform, tagged=True)
        dataset.prepare_for_workers(2)
        return list(DataLoader(dataset, batch_size=4, num_workers=2, collate_fn=collate))

    parsed = batches(None)
    assert all(type(batch).__name__ == "ParsedScenes" for batch in parsed)
    built = [builder.build(batch, "cpu") for batch in parsed]
    for on_device, in_workers in zip(built, batches(builder), strict=True):
        _assert_batches_equal(on_device, in_workers)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_a_batch_built_on_a_gpu_is_the_cpus(womd_dir: Path):
    """The whole-batch build on a GPU (`SampleBuilder.build` on CUDA builds the batch at once, the CPU scene by
    scene) gives the CPU's samples: occupancy, maps and validity exactly, the float features and flows within
    float32 rounding (the GPU's arithmetic may fuse or order differently)."""
    real = read_scenes([womd_dir / "motion_data_one_example.tfrecord", womd_dir / "motion_data_one_scenario.tfrecord"])
    scenes = [*real, *(random_scene(seed) for seed in range(4))]
    builder = SampleBuilder(FeatureConfig(), classes=ALL_CLASSES)
    cpu, gpu = builder.build(ParsedScenes(scenes), "cpu"), builder.build(ParsedScenes(scenes), "cuda")
    for part in ("inputs", "targets"):
        for name, value in vars(getattr(cpu, part)).items():
            if value is None:
                continue
            other = getattr(getattr(gpu, part), name).cpu()
            if value.dtype == torch.bool or name in samples._PACKED_FIELDS:
                assert torch.equal(value, other), (part, name)
            else:
                torch.testing.assert_close(other, value, rtol=1e-5, atol=1e-4, msg=f"{part}.{name}")
