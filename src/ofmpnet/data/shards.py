"""WOMD record files -> a `torch.utils.data.IterableDataset` of Scenes, or of what a transform makes of them.

`SceneShards` streams the Scenes of record files (paths or globs, e.g. `tf_example/training/*`), split
across DataLoader workers and DDP ranks so that each scene is seen exactly once per epoch. There are
N = world_size * num_workers consumers; consumer c = rank * num_workers + worker_id.

- At least N files: each consumer reads whole files, the (shuffled) file list's entries c, c + N, ...
  (cheap: no consumer opens another's files; consumers may get unequal numbers of scenes).
- Fewer files than consumers: every consumer reads every file's framing, but parses only its share:
  record i of the k-th file (in epoch order) goes to consumer (i + k) mod N.

What becomes of each Scene is the transform handed down from above (`samples.SampleBuilder` for
training and evaluation), applied in the worker: this module knows nothing of grids, features or models.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable, Iterable, Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np
from torch.utils.data import IterableDataset, get_worker_info

from ofmpnet.data.errors import ErrorPolicy, OfmpnetDataError, RecordError
from ofmpnet.data.io import PathSpec, expand_paths, scenes_of_file
from ofmpnet.data.scenario import ConversionConfig
from ofmpnet.data.scene import Scene
from ofmpnet.data.tfrecord import Compression, count_records
from ofmpnet.distributed import rank_and_world_size
from ofmpnet.errors import ConfigError

logger = logging.getLogger(__name__)

Located = tuple[int, int, Scene]  # (index of its file in `SceneShards.files`, index of its record there, Scene)


class _SharePolicy(ErrorPolicy):
    """Skip policy of one consumer in record mode: logs and counts only the errors of its own records,
    so a corrupt region that every consumer reads past is counted once over all of them."""

    def __init__(self, owns: Callable[[int], bool]):
        super().__init__("skip", logger)
        self.owns = owns

    def handle(self, error: OfmpnetDataError, note: str = "", *, count: bool = True) -> None:
        if error.index is None or self.owns(error.index):
            super().handle(error, note, count=count)


class SceneShards(IterableDataset):
    """The Scenes of record files, each once per epoch over all DataLoader workers and DDP ranks.

    - `transform`: applied to each Scene in the worker (e.g. `samples.SampleBuilder`); None yields raw Scenes.
    - `tagged`: items come as `Tagged(consumer, scenario_id, item, file, record)`, for the trainer's exact
      resume and for putting ranks' predictions back in record order.
    - `scenario_ids`: only these scenes (the others are parsed and passed over), for evaluation and
      prediction; `plan`, which counts records, refuses a selection.
    - `shuffle`: each consumer's file order (or, in record split, the file order) is shuffled per epoch
      from (seed, epoch, consumer); call `set_epoch` before each epoch.
    - `shuffle_buffer`: if > 1, scenes also pass through a shuffle buffer of that many scenes (raw Scenes,
      before the transform), seeded from (seed, epoch, consumer).
    - `rank`, `world_size`: default to torch.distributed's when it is initialised, else 0 and 1.

    Files go to consumers once for all epochs, balanced by their record counts over the ranks and then over
    each rank's workers, so every epoch has the same number of batches; see `plan`.
    The epoch travels to DataLoader workers with the dataset when they start, so with
    persistent_workers=True `set_epoch` would not reach them: keep the default (False). A WOMD folder is
    just a glob: `SceneShards("womd/tf_example/training/*")`.

    Corrupt records are skipped, logged and counted, never fatal. Each consumer logs a summary at the end
    of its pass; `skipped` counts the skips of the last pass made in this process (the main process's
    with num_workers=0; workers' counts stay in their processes and are in their summaries).
    """

    def __init__(
        self,
        paths: PathSpec,
        transform: Callable[[Scene], Any] | None = None,
        *,
        shuffle: bool = False,
        shuffle_buffer: int = 0,
        seed: int = 0,
        rank: int | None = None,
        world_size: int | None = None,
        conversion: ConversionConfig | None = None,
        compression: Compression = "auto",
        tagged: bool = False,
        scenario_ids: frozenset[str] | None = None,
    ):
        super().__init__()
        self.files = expand_paths(paths)
        self.transform = transform
        self.shuffle = shuffle
        self.shuffle_buffer = shuffle_buffer
        self.seed = seed
        group_rank, group_size = rank_and_world_size()
        self.rank = group_rank if rank is None else rank
        self.world_size = group_size if world_size is None else world_size
        if not 0 <= self.rank < self.world_size:
            raise ValueError(f"rank {self.rank} is not in [0, world_size={self.world_size})")
        self.conversion = conversion
        self.compression = compression
        self.tagged = tagged
        self.scenario_ids = scenario_ids
        self.epoch = 0
        self.skipped = 0
        self.quotas: dict[int, int] | None = None  # scenes each consumer yields per epoch; None: all it has
        self.resume_from: dict[int, int] = {}  # scenes each consumer already delivered this epoch
        self.worker_offset = 0  # DataLoader worker w serves this rank's consumer (w + offset) mod workers
        self._record_counts: list[int] | None = None

    def set_epoch(self, epoch: int) -> None:
        """Selects the epoch whose file order and shuffle buffer the next pass uses; forgets `resume_from`
        and `worker_offset`."""
        self.epoch = epoch
        self.resume_from = {}
        self.worker_offset = 0

    def record_counts(self) -> list[int]:
        """Records per file, from the framing alone (computed once; call it before DataLoader workers copy
        the dataset, so that they do not each scan the files again)."""
        if self._record_counts is None:
            self._record_counts = [self._count(path) for path in self.files]
        return self._record_counts

    def prepare_for_workers(self, num_workers: int) -> None:
        """Counts the files' records now, once, when `num_workers` DataLoader workers will split them by
        file over several consumers (`consumer_files`); else they need no counts. Call it before the
        DataLoader starts, so that its workers do not each scan the files again."""
        consumers = self.world_size * max(num_workers, 1)
        if num_workers > 0 and 1 < consumers <= len(self.files):
            self.record_counts()

    def _count(self, path: str) -> int:
        """Records of one file; where its framing breaks, those before the break (reading skips the rest)."""
        try:
            return count_records(path, compression=self.compression)
        except RecordError as error:
            logger.warning("%s; planning with the %d records before it", error, error.index or 0)
            return error.index or 0

    def consumer_files(self, consumers: int) -> list[list[int]] | None:
        """File split: the indexes of each consumer's files, balanced by record count over the ranks, then
        over each rank's workers; None in record split (fewer files than consumers: record i of file f goes
        to consumer (i + f) mod consumers)."""
        if len(self.files) < consumers:
            return None
        if consumers == 1:  # nothing to balance: no need to scan the files' framing
            return [list(range(len(self.files)))]
        counts = self.record_counts()
        workers = consumers // self.world_size
        shares = []
        for rank_files in _balanced(range(len(self.files)), counts, self.world_size):
            shares += _balanced(rank_files, counts, workers)
        return shares

    def consumer_sizes(self, num_workers: int) -> list[int]:
        """Records per consumer, for all `world_size * max(num_workers, 1)` consumers."""
        consumers = self.world_size * max(num_workers, 1)
        counts = self.record_counts()
        shares = self.consumer_files(consumers)
        if shares is not None:
            return [sum(counts[i] for i in share) for share in shares]
        sizes = [0] * consumers
        for file, count in enumerate(counts):
            for consumer in range(consumers):
                # records i in [0, count) with (i + file) % consumers == consumer
                first = (consumer - file) % consumers
                sizes[consumer] += max(0, (count - first + consumers - 1) // consumers)
        return sizes

    def batches(self, batch_size: int, num_workers: int) -> int:
        """Batches this rank yields per epoch with DataLoader(batch_size, num_workers), each worker's last
        one possibly short, without DDP quotas (for validation, which scores every scene)."""
        workers = max(num_workers, 1)
        sizes = self.consumer_sizes(num_workers)[self.rank * workers:(self.rank + 1) * workers]
        return sum(-(-size // batch_size) for size in sizes)

    def plan(self, batch_size: int, num_workers: int) -> int:
        """Batches this rank yields per epoch with DataLoader(batch_size, num_workers).

        One process: every scene, each worker's last batch possibly short. Several ranks: DDP needs the
        same number of batches on every rank, so each consumer is given a quota of full batches (the
        largest that every rank can fill) and the scenes beyond it are left out that epoch (logged). A
        consumer that falls short of its quota (corrupt records) repeats its first scenes, with a warning.
        """
        if self.scenario_ids is not None:
            raise ValueError("plan counts every record: it cannot plan a scenario_ids selection")
        if self.world_size == 1:
            self.quotas = None
            return self.batches(batch_size, num_workers)
        workers = max(num_workers, 1)
        sizes = self.consumer_sizes(num_workers)
        capacity = [
            [size // batch_size for size in sizes[r * workers:(r + 1) * workers]] for r in range(self.world_size)
        ]
        batches = min(sum(rank) for rank in capacity)
        if batches == 0:
            raise ConfigError(f"{len(self.files)} file(s) with {sum(sizes)} scenes cannot give every one of "
                             f"{self.world_size} ranks a full batch of {batch_size}")
        self.quotas = {}
        for rank, rank_capacity in enumerate(capacity):
            taken = [0] * workers
            for _ in range(batches):  # one batch at a time to the worker with the most capacity left
                worker = max(range(workers), key=lambda w: (rank_capacity[w] - taken[w], -w))
                taken[worker] += 1
            self.quotas.update({rank * workers + w: taken[w] * batch_size for w in range(workers)})
        dropped = sum(sizes) - sum(self.quotas.values())
        if dropped:
            logger.info("DDP: %d of %d scenes are left out each epoch so that all %d ranks run %d batches of %d",
                        dropped, sum(sizes), self.world_size, batches, batch_size)
        return batches

    def _consumer(self) -> tuple[int, int]:
        """(this consumer's index, number of consumers) over ranks and DataLoader workers."""
        worker = get_worker_info()
        workers, worker_id = (1, 0) if worker is None else (worker.num_workers, worker.id)
        return self.rank * workers + (worker_id + self.worker_offset) % workers, self.world_size * workers

    def __iter__(self) -> Iterator[Any]:
        consumer, consumers = self._consumer()
        quota = None if self.quotas is None else self.quotas[consumer]
        done = self.resume_from.get(consumer, 0)
        def one_pass() -> Iterator[Located]:
            return self._pass(consumer, consumers)

        scenes = one_pass() if quota is None else itertools.islice(_endless(one_pass, consumer), quota)
        for file, record, scene in itertools.islice(scenes, done, None):
            if self.scenario_ids is not None and scene.scenario_id not in self.scenario_ids:
                continue
            item = scene if self.transform is None else self.transform(scene)
            yield Tagged(consumer, scene.scenario_id, item, file, record) if self.tagged else item

    def _pass(self, consumer: int, consumers: int) -> Iterator[Located]:
        """One pass over this consumer's Scenes, shuffled as configured."""
        scenes = self._scenes(consumer, consumers)
        if self.shuffle_buffer > 1:
            rng = np.random.default_rng([self.seed, self.epoch, consumer])
            scenes = _buffer_shuffle(scenes, self.shuffle_buffer, rng)
        return scenes

    def _scenes(self, consumer: int, consumers: int) -> Iterator[Located]:
        """This consumer's Scenes, in its epoch file order; logs a summary when done."""
        shares = self.consumer_files(consumers)
        files = list(range(len(self.files))) if shares is None else shares[consumer]
        if self.shuffle:
            files = list(np.random.default_rng([self.seed, self.epoch, consumer]).permutation(files))
        self.skipped = count = 0
        for file in files:
            def owns(index: int, file: int = file) -> bool:
                return shares is not None or (index + file) % consumers == consumer

            policy = _SharePolicy(owns)
            for record, scene in scenes_of_file(self.files[file], compression=self.compression,
                                                config=self.conversion, policy=policy, wanted=owns):
                count += 1
                yield file, record, scene
            self.skipped += policy.skipped
        level = logging.WARNING if self.skipped else logging.INFO
        logger.log(level, "consumer %d of %d, epoch %d: %d scenes read, %d records skipped (%s split)",
                   consumer, consumers, self.epoch, count, self.skipped, "record" if shares is None else "file")


class Tagged(NamedTuple):
    """An item of a `tagged` SceneShards: which consumer made it, from which scenario, and where its record
    is: the index of its file in `SceneShards.files` and its index in that file."""

    consumer: int
    scenario_id: str
    item: Any
    file: int
    record: int


def _balanced(files: Iterable[int], counts: Sequence[int], parts: int) -> list[list[int]]:
    """`files` split into `parts` lists of similar record counts: largest first, each to the lightest part
    (ties: fewer files, then lower index); each list sorted."""
    shares: list[list[int]] = [[] for _ in range(parts)]
    loads = [0] * parts
    for index in sorted(files, key=lambda i: (-counts[i], i)):
        lightest = min(range(parts), key=lambda part: (loads[part], len(shares[part]), part))
        shares[lightest].append(index)
        loads[lightest] += counts[index]
    return [sorted(share) for share in shares]


def _endless(passes: Callable[[], Iterator[Located]], consumer: int) -> Iterator[Located]:
    """Pass after pass of a consumer's Scenes, for as long as the caller takes (a DDP quota to fill)."""
    for repeat in itertools.count():
        if repeat:
            logger.warning("consumer %d ran out of scenes before its DDP quota (corrupt records?): repeating "
                           "some", consumer)
        yielded = False
        for scene in passes():
            yielded = True
            yield scene
        if not yielded:
            raise RuntimeError(f"consumer {consumer} has no readable scenes to fill its DDP quota")


def _buffer_shuffle(items: Iterator[Located], size: int, rng: np.random.Generator) -> Iterator[Located]:
    """Yields `items` in a random order via a buffer of `size`: each new item replaces a random one out."""
    buffer: list[Located] = []
    for item in items:
        if len(buffer) < size:
            buffer.append(item)
            continue
        index = int(rng.integers(size))
        yield buffer[index]
        buffer[index] = item
    rng.shuffle(buffer)
    yield from buffer
