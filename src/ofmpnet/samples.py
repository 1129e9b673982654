"""Samples: a Scene's model inputs and training targets, and the one `Batch` type that every consumer
of data (training, evaluation, prediction, pictures) steps on.

As QCNet's `TargetBuilder`, the sample is built by a transform handed down to the data layer:
`SceneShards(paths, SampleBuilder(config))` reads Scenes, the builder turns each into a `Batch` of one in
the DataLoader worker, and `collate` joins them. The data layer knows nothing of grids, features or
models.

    batch = build_sample(scenes, model.feature_config)    # Batch: inputs, targets, scenario ids
    loss = OccupancyFlowLoss()(model(batch.inputs), batch.targets)

Layouts: Waymo's grids are channel-last ([B, K, H, W, C], `grids.build_grids`); `Targets` are
waypoint-major and channel-first like the model output ([B, K, 2, H, W] for flow);
`Targets.truth_grids` goes back to the metrics' channel-last layout.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import logging
import zipfile
import zlib
from collections.abc import Sequence
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch

from ofmpnet.atomic import atomic_path
from ofmpnet.data.scene import Scene
from ofmpnet.data.shards import Tagged
from ofmpnet.features import build_inputs
from ofmpnet.grids import Grids, build_grids, waypoint_key
from ofmpnet.model_inputs import VEHICLES_ONLY, FeatureConfig, ModelInputs, TensorFields, check_output_classes
from ofmpnet.task import TaskConfig

logger = logging.getLogger(__name__)

# The Targets field of each of Waymo's waypoint grids.
_TARGET_GRIDS = {
    "observed": "observed_occupancy",
    "occluded": "occluded_occupancy",
    "flow_origin": "flow_origin_occupancy",
    "flow": "flow",
}


def waypoint_keys(agents: str = "vehicles") -> dict[str, str]:
    """The waypoint grids that one class's targets are made of, by Targets field: `waypoint/<agents>/...`."""
    return {name: waypoint_key(grid, agents) for name, grid in _TARGET_GRIDS.items()}


# The grids of the vehicles' targets (the challenge's class).
WAYPOINT_KEYS = waypoint_keys()


@dataclasses.dataclass
class Targets(TensorFields):
    """Training targets of a batch, float32, on the output grid, waypoint-major like the model output.

    - observed, occluded [B, K, H, W]: occupancy of currently observed / occluded vehicles (0 or 1);
    - flow_origin [B, K, H, W]: occupancy of all vehicles one waypoint earlier (what the flow warps);
    - flow [B, K, 2, H, W]: backward flow (dx, dy) in grid cells, zero where no vehicle is;
    - other_observed, other_occluded, other_flow_origin [B, C - 1, K, H, W], other_flow [B, C - 1, K, 2, H, W]:
      the same of the classes after the vehicles (`build_targets`' `classes[1:]`), in their order; None
      where only vehicles were asked for. `for_class(c)` gives class c's as a Targets of their own.
    """

    observed: torch.Tensor
    occluded: torch.Tensor
    flow_origin: torch.Tensor
    flow: torch.Tensor
    other_observed: torch.Tensor | None = None
    other_occluded: torch.Tensor | None = None
    other_flow_origin: torch.Tensor | None = None
    other_flow: torch.Tensor | None = None

    @classmethod
    def from_grids(cls, grids: Grids, device: torch.device | str | None = None,
                   classes: Sequence[str] = VEHICLES_ONLY) -> Targets:
        """From grids holding the `waypoint_keys` of every class of `classes` (vehicles first):
        [B, K, H, W, C] grids -> Targets."""
        def class_fields(agents: str) -> tuple[torch.Tensor, ...]:
            keys = waypoint_keys(agents)
            get = lambda name: grids[keys[name]].to(device=device, dtype=torch.float32)  # noqa: E731
            return (get("observed")[..., 0], get("occluded")[..., 0], get("flow_origin")[..., 0],
                    get("flow").movedim(-1, 2).contiguous())

        others = [class_fields(agents) for agents in check_output_classes(classes)[1:]]
        return cls(*class_fields("vehicles"), *(torch.stack(parts, dim=1) for parts in zip(*others)))

    @property
    def num_classes(self) -> int:
        """How many classes these targets hold, the vehicles included."""
        return 1 + (0 if self.other_flow is None else self.other_flow.shape[1])

    def for_class(self, index: int) -> Targets:
        """Class `index`'s targets (0: the vehicles) in the vehicle fields, with no other classes."""
        if index == 0:
            return Targets(self.observed, self.occluded, self.flow_origin, self.flow)
        if not 0 < index < self.num_classes:
            raise IndexError(f"class {index} of targets that hold {self.num_classes}")
        return Targets(self.other_observed[:, index - 1], self.other_occluded[:, index - 1],
                       self.other_flow_origin[:, index - 1], self.other_flow[:, index - 1])

    def truth_grids(self) -> dict[str, torch.Tensor]:
        """The metrics' truth layout of the vehicles: observed, occluded and flow-origin occupancy
        [B, K, H, W, 1], flow [B, K, H, W, 2] (`metrics.TRUE_KEYS`)."""
        return {
            "observed_occupancy": self.observed[..., None],
            "occluded_occupancy": self.occluded[..., None],
            "flow_origin_occupancy": self.flow_origin[..., None],
            "flow": self.flow.movedim(2, -1),
        }


def build_targets(scenes: Scene | Sequence[Scene], task: TaskConfig,
                  classes: Sequence[str] = VEHICLES_ONLY, device: torch.device | str | None = None) -> Targets:
    """The Targets of a batch of scenes at `task` for `classes` (vehicles first): Waymo's waypoint grids,
    rendered once on `device` (CPU by default); only the classes asked for are rendered."""
    keys = [key for agents in check_output_classes(classes) for key in waypoint_keys(agents).values()]
    return Targets.from_grids(build_grids(scenes, task, keys=keys, device=device), classes=classes)


@dataclasses.dataclass
class Batch:
    """Samples of B scenes, joined along the batch axis: what the DataLoaders yield (one scene per
    `SampleBuilder` call, B after `collate`), the trainer steps on, and evaluation scores.

    - targets: None where they were not asked for (prediction);
    - consumers: int64 [B], the `SceneShards` consumer that delivered each sample (training, for exact
      resume), and records: int64 [B, 2], where each sample's record is (file index, record index; for
      prediction in record order): a tagged `SceneShards`' only, else None.
    """

    scenario_ids: list[str]
    inputs: ModelInputs
    targets: Targets | None = None
    consumers: torch.Tensor | None = None
    records: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.scenario_ids)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> Batch:
        return self._map_tensors(lambda part: part.to(device, non_blocking=non_blocking))

    def pin_memory(self) -> Batch:
        """DataLoader's `pin_memory=True` calls this."""
        return self._map_tensors(lambda part: part.map(torch.Tensor.pin_memory))

    def _map_tensors(self, function) -> Batch:
        return dataclasses.replace(self, inputs=function(self.inputs),
                                   targets=None if self.targets is None else function(self.targets))


def build_sample(scenes: Scene | Sequence[Scene], config: FeatureConfig, with_targets: bool = True,
                 classes: Sequence[str] = VEHICLES_ONLY, device: torch.device | str | None = None) -> Batch:
    """The Batch of some scenes at `config`, built together on `device` (CPU by default): the model inputs
    and, `with_targets`, the training targets of `classes` (a model's `output_classes`). A batch of scenes
    built together equals their samples built one by one and collated, bit for bit on the CPU
    (`tests/test_samples.py`)."""
    scenes = [scenes] if isinstance(scenes, Scene) else list(scenes)
    return Batch(
        scenario_ids=[scene.scenario_id for scene in scenes],
        inputs=build_inputs(scenes, config, device),
        targets=build_targets(scenes, config.task, classes, device) if with_targets else None,
    )


# Where samples are built (`data.build_on`, `--build-on`): in the DataLoader workers, one scene at a time
# (`SampleBuilder` as the SceneShards transform), or where the model runs, a batch at a time (the workers
# only parse: `ParsedScenes`, then `SampleBuilder.build`); "auto" is "device" on a GPU, else "worker".
BUILD_ON = ("auto", "worker", "device")


def builds_on_device(build_on: str, device: torch.device | str) -> bool:
    """Whether samples for a model on `device` are built there (`BUILD_ON`)."""
    if build_on not in BUILD_ON:
        raise ValueError(f"build_on must be one of {', '.join(BUILD_ON)}, not {build_on!r}")
    return build_on == "device" or (build_on == "auto" and torch.device(device).type == "cuda")


@dataclasses.dataclass
class ParsedScenes:
    """Parsed scenes on their way from the DataLoader workers to the device that builds their samples
    (`SampleBuilder.build`): what `collate` makes of raw Scenes. `consumers` and `records` as `Batch`'s. It
    moves nowhere itself (`to` and `pin_memory` give it back): its arrays go to the device as the build
    stacks them."""

    scenes: list[Scene]
    consumers: torch.Tensor | None = None
    records: torch.Tensor | None = None

    @property
    def scenario_ids(self) -> list[str]:
        return [scene.scenario_id for scene in self.scenes]

    def __len__(self) -> int:
        return len(self.scenes)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> ParsedScenes:
        return self

    def pin_memory(self) -> ParsedScenes:
        return self


def collate(items: Sequence[Batch | Scene | Tagged]) -> Batch | ParsedScenes:
    """DataLoader's `collate_fn`: Batches joined into one, or raw Scenes (a SceneShards without a transform)
    into `ParsedScenes`; the `Tagged` items of a tagged SceneShards keep their consumers and record
    positions."""
    consumers = records = None
    if isinstance(items[0], Tagged):
        consumers = torch.tensor([item.consumer for item in items], dtype=torch.int64)
        records = torch.tensor([(item.file, item.record) for item in items], dtype=torch.int64)
        items = [item.item for item in items]
    if isinstance(items[0], Scene):
        return ParsedScenes(list(items), consumers, records)
    targets = [batch.targets for batch in items]
    return Batch(
        scenario_ids=[scenario_id for batch in items for scenario_id in batch.scenario_ids],
        inputs=ModelInputs.cat([batch.inputs for batch in items]),
        targets=None if targets[0] is None else Targets.cat(targets),
        consumers=consumers,
        records=records,
    )


@dataclasses.dataclass(frozen=True)
class SampleBuilder:
    """Scene -> its `Batch` of one at `config` (picklable: it runs in DataLoader workers), the transform
    that `SceneShards` is handed. `with_targets=False` skips the targets (prediction); `classes`: those the
    targets hold (a model's `output_classes`)."""

    config: FeatureConfig = dataclasses.field(default_factory=FeatureConfig)
    with_targets: bool = True
    classes: tuple[str, ...] = VEHICLES_ONLY

    def __post_init__(self) -> None:
        object.__setattr__(self, "classes", check_output_classes(self.classes))

    def __call__(self, scene: Scene) -> Batch:
        return build_sample(scene, self.config, self.with_targets, self.classes)

    def build(self, parsed: ParsedScenes, device: torch.device | str | None = None) -> Batch:
        """The Batch of parsed scenes, built on `device` (what `data.build_on: device` runs where the model is),
        with their consumers and record positions: on an accelerator all together, on the CPU scene by scene
        and joined, where one scene's grids stay in the caches (the whole batch at once, memory-bound, took
        twice as long a sample at 32 scenes: benchmarks/data_pipeline.py). The same samples either way."""
        if torch.device(device or "cpu").type == "cpu":
            batch = collate([build_sample(scene, self.config, self.with_targets, self.classes)
                             for scene in parsed.scenes])
        else:
            batch = build_sample(parsed.scenes, self.config, self.with_targets, self.classes, device)
        return dataclasses.replace(batch, consumers=parsed.consumers, records=parsed.records)


# Fields `SampleCache` bit-packs (0/1 values); the others, mostly-zero flows and the road map (whose lane
# directions are fractions), are stored sparse: the flat indices of their non-zero float32 bit patterns (so
# -0.0 survives) and those values, exact where float16 or int8 would not be (flows have fractional cells).
# zlib then shrinks both; reading a sample back is unzipping small arrays and one scatter, not inflating
# megabytes of zeros (README, "Feeding the model").
# 4: the other classes' targets, when asked for; 5: sparse floats; 6: the road map's lane directions, sparse
_CACHE_FORMAT = 7
_PACKED_FIELDS = frozenset({"history_occupancy", "agent_types", "agent_valid", "observed", "occluded",
                            "flow_origin", "other_observed", "other_occluded", "other_flow_origin"})


@dataclasses.dataclass(frozen=True)
class SampleCache:
    """A `SampleBuilder` with an on-disk cache of the samples it built, for CPUs that cannot keep up.

    A sample is stored once, in `folder/<config digest>/<scenario id>.npz`, zlib-compressed with occupancy
    and validity bit-packed (see `_PACKED_FIELDS`), and read back bit for bit. Entries are written
    atomically; an unreadable entry is rebuilt with a warning. Scenario ids name the entries, so
    one folder must not serve two data sets whose ids collide."""

    builder: SampleBuilder
    folder: str

    def __post_init__(self) -> None:
        if not self.builder.with_targets:
            raise ValueError("SampleCache stores training samples: inputs and targets")

    def __call__(self, scene: Scene) -> Batch:
        path = self.path(scene.scenario_id)
        if path.is_file():
            try:
                return _decode_sample(path, scene.scenario_id)
            # torch's IndexError and RuntimeError: indices or sizes that do not fit the entry's shapes
            except (OSError, ValueError, KeyError, IndexError, RuntimeError, EOFError, zipfile.BadZipFile,
                    zlib.error) as error:
                logger.warning("rebuilding cached sample %s: %s", path, error)
        sample = self.builder(scene)
        with atomic_path(path) as temp:
            with open(temp, "wb") as file:
                np.savez_compressed(file, **_encode_sample(sample))
        return sample

    def path(self, scenario_id: str) -> Path:
        """The entry of a scene, in `directory`."""
        return self.directory / f"{scenario_id}.npz"

    @functools.cached_property
    def directory(self) -> Path:
        """The folder of this builder's entries: a digest of its settings and the package version, so that a
        new feature config or new feature code never reads old samples (computed once, not per sample)."""
        digest = hashlib.sha1(f"{version('ofmpnet')} {_CACHE_FORMAT} {self.builder!r}".encode()).hexdigest()[:12]
        return Path(self.folder) / digest


def _encode_sample(sample: Batch) -> dict[str, np.ndarray]:
    arrays = {}
    for part in (sample.inputs, sample.targets):
        for field in dataclasses.fields(part):
            if getattr(part, field.name) is None:  # an optional field not asked for: absent from the entry
                continue
            array = getattr(part, field.name).numpy()
            arrays[f"{field.name}.shape"] = np.array(array.shape, dtype=np.int64)
            if field.name in _PACKED_FIELDS:
                if not np.isin(array, (0, 1)).all():
                    raise ValueError(f"cannot cache {field.name}: it holds values other than 0 and 1")
                arrays[field.name] = np.packbits(array.astype(bool), axis=None)
            else:
                flat = array.astype(np.float32).reshape(-1)
                index = np.flatnonzero(flat.view(np.uint32))
                arrays[f"{field.name}.index"] = index.astype(np.int32 if flat.size < 2**31 else np.int64)
                arrays[f"{field.name}.values"] = flat[index]
    return arrays


def _decode_sample(path: Path, scenario_id: str) -> Batch:
    with np.load(path) as arrays:
        def tensor(name: str) -> torch.Tensor:
            shape = tuple(arrays[f"{name}.shape"])
            if name in _PACKED_FIELDS:
                bits = torch.from_numpy(np.unpackbits(arrays[name], count=int(np.prod(shape))).reshape(shape))
                return bits.to(torch.bool if name == "agent_valid" else torch.float32)
            values = torch.zeros(int(np.prod(shape)), dtype=torch.float32)
            index = torch.from_numpy(arrays[f"{name}.index"].astype(np.int64))
            values[index] = torch.from_numpy(arrays[f"{name}.values"])
            return values.view(shape)

        def build(cls: type[TensorFields]) -> TensorFields:
            return cls(**{field.name: tensor(field.name) for field in dataclasses.fields(cls)
                          if f"{field.name}.shape" in arrays or field.default is dataclasses.MISSING})

        return Batch([scenario_id], build(ModelInputs), build(Targets))
