"""A scene is a function of (seed, split, index): not of batch, shard count or process count."""

from __future__ import annotations

import dataclasses

import numpy as np

from ofmpnet.data import TFRecordReader
from ofmpnet.sim.world import RECIPES, generate
from ofmpnet.sim.writer import shard_path, write_dataset


def assert_same_scene(a, b) -> None:
    for field in dataclasses.fields(a):
        left, right = getattr(a, field.name), getattr(b, field.name)
        if isinstance(left, np.ndarray):
            np.testing.assert_array_equal(left, right, err_msg=field.name)
        else:
            assert left == right, field.name


def test_a_scene_does_not_depend_on_its_batch():
    recipe = RECIPES["default"]
    alone = next(generate(3, "validation", [4], recipe))
    batched = list(generate(3, "validation", range(6), recipe, batch_size=6))[4]
    assert_same_scene(alone, batched)
    again = list(generate(3, "validation", [2, 4], recipe, batch_size=1))[1]
    assert_same_scene(alone, again)


def test_seeds_splits_and_indices_give_different_scenes():
    recipe = RECIPES["default"]
    scenes = [next(generate(seed, split, [index], recipe)) for seed, split, index in
              ((1, "training", 0), (2, "training", 0), (1, "validation", 0), (1, "training", 1))]
    assert len({scene.scenario_id for scene in scenes}) == 4
    assert len({float(scene.x[scene.sdc_index, 10]) for scene in scenes}) == 4


def _records(out, split: str, shards: int) -> list[bytes]:
    records = []
    for shard in range(shards):
        with TFRecordReader(shard_path(out, "tf_example", split, shard, shards)) as reader:
            records += [record.data for record in reader]
    return records


def test_shards_and_processes_do_not_change_the_data(tmp_path):
    write_dataset(tmp_path / "one", seed=9, num_scenes=5, shards=1, splits=["validation"])
    write_dataset(tmp_path / "three", seed=9, num_scenes=5, shards=3, splits=["validation"], workers=2)
    assert _records(tmp_path / "one", "validation", 1) == _records(tmp_path / "three", "validation", 3)
    ids = "occupancy_flow_challenge/validation_scenario_ids.txt"
    assert (tmp_path / "one" / ids).read_text() == (tmp_path / "three" / ids).read_text()
