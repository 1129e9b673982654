"""The data of a fit: `ShardDataModule`'s loaders over the config's record shards (`ShardLoader`, which
knows its length), and `DataPosition`, which puts the position in the epoch's data in checkpoints so that
a resumed run starts where the interrupted one stopped."""

from __future__ import annotations

from typing import Any

import lightning as L
import torch
import torch.distributed as dist
from lightning.pytorch.callbacks import Callback
from torch.utils.data import DataLoader

from ofmpnet.data.shards import SceneShards
from ofmpnet.distributed import collective_device, rank_and_world_size
from ofmpnet.errors import ConfigError
from ofmpnet.run_config import RunConfig
from ofmpnet.samples import Batch, ParsedScenes, SampleBuilder, SampleCache, collate


class ShardLoader(DataLoader):
    """A DataLoader over a tagged `SceneShards` that knows its number of batches from the record counts,
    so that progress bars show the true length and an ETA: planned, so that DDP ranks run equal epochs
    (training), or counted, every scene once (validation)."""

    def __init__(self, dataset: SceneShards, batch_size: int, num_workers: int, pin_memory: bool,
                 planned: bool = True) -> None:
        super().__init__(dataset, batch_size=batch_size, num_workers=num_workers, collate_fn=collate,
                         pin_memory=pin_memory)
        self.batches = (dataset.plan if planned else dataset.batches)(batch_size, num_workers)

    def __len__(self) -> int:
        return self.batches


class DataPosition(Callback):
    """Counts the scenes each data consumer delivered this epoch and puts the counts in checkpoints, so a
    resumed run starts the interrupted epoch where it stopped. Also sets the training set's epoch."""

    def __init__(self, num_workers: int) -> None:
        self.workers = max(num_workers, 1)
        self.dataset: SceneShards | None = None
        self.epoch = 0
        self.delivered = torch.zeros(0, dtype=torch.int64)
        self._restored: dict[str, Any] | None = None

    def setup(self, trainer: L.Trainer, module: L.LightningModule, stage: str) -> None:
        self.delivered = torch.zeros(trainer.world_size * self.workers, dtype=torch.int64)

    def attach(self, dataset: SceneShards, epoch: int, batch_size: int) -> None:
        """Called as the training set is built, before any DataLoader worker copies it: sets its epoch and,
        resuming in that epoch, what this rank's consumers already delivered."""
        self.dataset = dataset
        self._start_epoch(epoch)
        restored, self._restored = self._restored, None
        if restored is None or restored["epoch"] != epoch:
            return
        mine = slice(dataset.rank * self.workers, (dataset.rank + 1) * self.workers)
        self.delivered[mine] = restored["delivered"][mine]
        dataset.resume_from = {consumer: int(n) for consumer, n in enumerate(self.delivered.tolist()) if n}
        # A new DataLoader asks its workers for batches in turn from worker 0: start with the worker whose
        # turn the interrupted run had reached.
        done = sum(-(-int(n) // batch_size) for n in self.delivered[mine].tolist())
        dataset.worker_offset = done % self.workers

    def on_train_epoch_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        # The first epoch was set by `attach`; Lightning skips this hook for an epoch it resumes in.
        if trainer.current_epoch != self.epoch:
            self._start_epoch(trainer.current_epoch)

    def _start_epoch(self, epoch: int) -> None:
        self.epoch = epoch
        self.dataset.set_epoch(epoch)
        self.delivered.zero_()

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, outputs: Any, batch: Batch,
                           batch_idx: int) -> None:
        self.delivered += torch.bincount(batch.consumers.cpu(), minlength=self.delivered.numel())

    def state_dict(self) -> dict[str, Any]:
        delivered = self.delivered.clone()
        if rank_and_world_size()[1] > 1:  # each rank holds its own consumers' counts only
            on_device = delivered.to(collective_device())
            dist.all_reduce(on_device)
            delivered = on_device.cpu()
        return {"epoch": self.epoch, "delivered": delivered}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        delivered = state_dict["delivered"]
        if delivered.numel() != self.delivered.numel():
            raise ConfigError(f"the checkpoint's data position has {delivered.numel()} consumers but this run "
                              f"has {self.delivered.numel()}: resume with the same devices and num_workers")
        self._restored = {"epoch": int(state_dict["epoch"]), "delivered": delivered}


class ShardDataModule(L.LightningDataModule):
    """Training and validation loaders over the config's record shards: samples built at the model's inputs
    by `transform` in the workers; or, with `device_builder` (and no transform), the workers only parse and
    each batch of scenes (`samples.ParsedScenes`) is built on the training device once it is there."""

    def __init__(self, run: RunConfig, transform: SampleBuilder | SampleCache | None,
                 device_builder: SampleBuilder | None = None) -> None:
        super().__init__()
        if (transform is None) == (device_builder is None):
            raise ValueError("give a transform (samples built in the workers) or a device_builder, not both")
        self.run = run
        self.transform = transform
        self.device_builder = device_builder
        self.position = DataPosition(run.data.num_workers)

    def train_dataloader(self) -> ShardLoader:
        section = self.run.data
        dataset = SceneShards(section.train_paths(), self.transform, shuffle=True,
                              shuffle_buffer=section.shuffle_buffer, seed=self.run.seed,
                              rank=self.trainer.global_rank, world_size=self.trainer.world_size, tagged=True)
        batch_size = section.device_batch_size(self.trainer.world_size)
        self.position.attach(dataset, self.trainer.current_epoch, batch_size)
        return ShardLoader(dataset, batch_size, section.num_workers,
                           section.pin_memory and torch.cuda.is_available())

    def on_after_batch_transfer(self, batch: Batch | ParsedScenes, dataloader_idx: int) -> Batch:
        """Parsed scenes become their Batch here, on the training device, a batch at a time, then take the
        precision's input dtype as a worker-built Batch does before its transfer (`bf16-true`, `64-true`)."""
        if isinstance(batch, ParsedScenes):
            built = self.device_builder.build(batch, self.trainer.strategy.root_device)
            return self.trainer.precision_plugin.convert_input(built)
        return batch

    def val_dataloader(self) -> ShardLoader:
        section = self.run.data
        dataset = SceneShards(section.val_paths(), self.transform, rank=self.trainer.global_rank,
                              world_size=self.trainer.world_size, tagged=True)
        workers = min(section.num_workers, len(dataset.files))
        return ShardLoader(dataset, section.device_batch_size(self.trainer.world_size, validation=True), workers,
                           section.pin_memory and torch.cuda.is_available(), planned=False)

