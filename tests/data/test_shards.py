"""SceneShards: each scene exactly once per epoch over workers and ranks, seeded shuffling, corrupt
records skipped and counted, scenario-id selection, DDP plans, on simulated records."""

from __future__ import annotations

import collections
from pathlib import Path

import pytest
from torch.utils.data import DataLoader

from ofmpnet.data import SceneShards, TFRecordReader, write_scenes
from ofmpnet.data.random_scenes import random_scene


def _write(folder: Path, files: int, per_file: int) -> tuple[str, list[str]]:
    """`files` record files of `per_file` small random scenes; returns their glob and all scenario ids."""
    folder.mkdir()
    ids = []
    for f in range(files):
        scenes = [random_scene(f * 100 + s) for s in range(per_file)]
        write_scenes(folder / f"shard-{f:03d}.tfrecord", scenes)
        ids += [scene.scenario_id for scene in scenes]
    return str(folder / "*.tfrecord"), ids


@pytest.fixture(scope="module")
def many_files(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, list[str]]:
    return _write(tmp_path_factory.mktemp("shards") / "many", files=9, per_file=2)


@pytest.fixture(scope="module")
def one_file(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, list[str]]:
    return _write(tmp_path_factory.mktemp("shards") / "one", files=1, per_file=11)


def _ids(dataset: SceneShards, num_workers: int) -> list[str]:
    loader = DataLoader(dataset, batch_size=None, num_workers=num_workers)
    return [scene.scenario_id for scene in loader]


@pytest.mark.parametrize("layout", ["many_files", "one_file"])
@pytest.mark.parametrize("world_size, num_workers", [(1, 0), (1, 2), (2, 2), (3, 0)])
def test_every_scene_exactly_once(request: pytest.FixtureRequest, layout: str, world_size: int, num_workers: int):
    pattern, expected = request.getfixturevalue(layout)
    seen = []
    for rank in range(world_size):
        dataset = SceneShards(pattern, shuffle=True, shuffle_buffer=4, seed=3, rank=rank, world_size=world_size)
        dataset.set_epoch(1)
        seen += _ids(dataset, num_workers)
    assert collections.Counter(seen) == collections.Counter(expected)
    assert len(set(seen)) == len(seen)


def test_deterministic_per_seed_and_reshuffled_per_epoch(many_files: tuple[str, list[str]]):
    pattern, _ = many_files

    def order(seed: int, epoch: int) -> list[str]:
        dataset = SceneShards(pattern, shuffle=True, shuffle_buffer=5, seed=seed)
        dataset.set_epoch(epoch)
        return _ids(dataset, 0)

    assert order(7, 0) == order(7, 0)
    assert order(7, 0) != order(7, 1)
    assert order(7, 0) != order(8, 0)
    assert sorted(order(7, 0)) == sorted(order(7, 1))
    assert _ids(SceneShards(pattern), 0) == _ids(SceneShards(pattern), 0)


def test_corrupt_record_is_skipped_and_counted_once(tmp_path: Path):
    pattern, ids = _write(tmp_path / "bad", files=1, per_file=5)
    path = Path(pattern.replace("*", "shard-000"))
    with TFRecordReader(path) as records:
        offset = [record.offset for record in records][2]
    data = bytearray(path.read_bytes())
    data[offset + 12 + 10] ^= 0xFF  # inside record 2's payload: its CRC no longer matches
    path.write_bytes(bytes(data))

    dataset = SceneShards(pattern)
    assert _ids(dataset, 0) == ids[:2] + ids[3:]
    assert dataset.skipped == 1
    # Record split over 3 consumers: every one reads past the bad record, only its owner counts it.
    shares = [SceneShards(pattern, rank=rank, world_size=3) for rank in range(3)]
    assert sorted(sum((_ids(share, 0) for share in shares), [])) == sorted(ids[:2] + ids[3:])
    assert [share.skipped for share in shares] == [0, 0, 1]


def test_ddp_plan_gives_every_rank_the_same_full_batches(tmp_path: Path):
    folder = tmp_path / "uneven"
    folder.mkdir()
    ids = []
    for f, count in enumerate((5, 3, 3, 2, 1)):
        scenes = [random_scene(f * 100 + s) for s in range(count)]
        write_scenes(folder / f"shard-{f:03d}.tfrecord", scenes)
        ids += [scene.scenario_id for scene in scenes]
    seen, batches = [], []
    for rank in range(2):
        dataset = SceneShards(str(folder / "*.tfrecord"), rank=rank, world_size=2)
        planned = dataset.plan(batch_size=2, num_workers=2)
        loader = DataLoader(
            dataset, batch_size=2, num_workers=2, collate_fn=lambda scenes: [s.scenario_id for s in scenes]
        )
        rank_batches = list(loader)
        assert len(rank_batches) == planned and all(len(batch) == 2 for batch in rank_batches)
        batches.append(len(rank_batches))
        seen += [scenario_id for batch in rank_batches for scenario_id in batch]
    assert batches[0] == batches[1] == 3  # 14 scenes, balanced 7 + 7, per worker floor(n / 2) batches
    assert len(set(seen)) == len(seen) and set(seen) <= set(ids)


@pytest.mark.parametrize("files, world_size, workers, counted", [
    (3, 1, 2, True),  # a file split over two workers: balanced by record count
    (3, 1, 0, False),  # one consumer: nothing to balance
    (1, 1, 2, False),  # fewer files than consumers: record split
    (3, 2, 2, False),  # 4 consumers, 3 files: record split
])
def test_records_are_counted_before_workers_only_where_the_split_needs_them(
        tmp_path, files, world_size, workers, counted):
    pattern, _ = _write(tmp_path / "data", files=files, per_file=2)
    dataset = SceneShards(pattern, rank=0, world_size=world_size)
    dataset.prepare_for_workers(workers)
    assert (dataset._record_counts is not None) == counted
    if counted:
        assert dataset._record_counts == [2] * files


def test_plan_counts_the_records_before_broken_framing(tmp_path: Path, caplog: pytest.LogCaptureFixture):
    pattern, _ = _write(tmp_path / "cut", files=1, per_file=4)
    path = Path(pattern.replace("*", "shard-000"))
    path.write_bytes(path.read_bytes()[:-10])  # the last record loses its end
    with caplog.at_level("WARNING"):
        assert SceneShards(pattern).plan(batch_size=1, num_workers=0) == 3
    assert "truncated record" in caplog.text


def test_a_scenario_id_selection_yields_only_those_scenes_and_cannot_be_planned(one_file: tuple[str, list[str]]):
    pattern, ids = one_file
    wanted = frozenset(ids[3:6])
    dataset = SceneShards(pattern, scenario_ids=wanted)
    assert _ids(dataset, 0) == ids[3:6]
    with pytest.raises(ValueError, match="cannot plan a scenario_ids selection"):
        dataset.plan(batch_size=2, num_workers=0)


@pytest.mark.parametrize("layout", ["many_files", "one_file"])
@pytest.mark.parametrize("world_size, num_workers", [(1, 0), (2, 0), (2, 2)])
def test_tagged_items_say_where_their_records_are(request: pytest.FixtureRequest, layout: str, world_size: int,
                                                  num_workers: int):
    pattern, ids = request.getfixturevalue(layout)
    per_file = 11 if layout == "one_file" else 2
    items = []
    for rank in range(world_size):
        dataset = SceneShards(pattern, shuffle=True, shuffle_buffer=4, rank=rank, world_size=world_size, tagged=True)
        items += DataLoader(dataset, batch_size=None, num_workers=num_workers)
    assert sorted((item.file, item.record) for item in items) == [divmod(i, per_file) for i in range(len(ids))]
    assert all(item.scenario_id == ids[item.file * per_file + item.record] == item.item.scenario_id for item in items)


@pytest.mark.parametrize("world_size, num_workers", [(1, 0), (1, 2), (2, 2)])
def test_batches_counts_what_a_loader_yields_without_quotas(one_file: tuple[str, list[str]], world_size: int,
                                                           num_workers: int):
    pattern, _ = one_file
    for rank in range(world_size):
        dataset = SceneShards(pattern, rank=rank, world_size=world_size)
        loader = DataLoader(dataset, batch_size=3, num_workers=num_workers, collate_fn=list)
        assert dataset.batches(3, num_workers) == len(list(loader))
