"""Models for inference: a registered baseline by name or a trained model from a checkpoint, and their
predictions as Waymo's grids.

    model = load_model("cv", preset="small")            # a registered model, fresh weights (cv has none)
    model = load_model("runs/small/checkpoints/best.ckpt")
    pred = predict(model, inputs)   # {"observed_occupancy", "occluded_occupancy": [B,K,H,W,1], "flow": [B,K,H,W,2]}

A checkpoint (written by `ofmpnet train`) names its model in `hyper_parameters["model"]`
(`{"name", "preset", "overrides"}`) and holds its weights under `state_dict` with the prefix `model.`;
it is read with `torch.load(weights_only=True)` only (`checkpoint.read_checkpoint`).
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader

from ofmpnet import models
from ofmpnet.checkpoint import CheckpointError, read_checkpoint
from ofmpnet.data.dataset import SampleBuilder, SceneShards, merge_fields
from ofmpnet.data.io import PathSpec
from ofmpnet.data.scene import Scene
from ofmpnet.features import FeatureConfig, ModelInputs
from ofmpnet.losses import Targets
from ofmpnet.models.base import OccupancyFlowModel

STATE_PREFIX = "model."  # the LightningModule's attribute that holds the model


def model_spec(checkpoint: dict[str, Any], path: str | os.PathLike) -> dict[str, Any]:
    """The `{"name", "preset", "overrides"}` entry of a checkpoint, checked; errors name the file."""
    spec = (checkpoint.get("hyper_parameters") or {}).get("model")
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        raise CheckpointError(f"{path} does not name its model (hyper_parameters['model']['name'])")
    return {"name": spec["name"], "preset": spec.get("preset", "paper"), "overrides": dict(spec.get("overrides") or {})}


def is_model_name(source: str | os.PathLike) -> bool:
    """Whether `load_model` reads `source` as a registered model name (else as a checkpoint path)."""
    return not Path(source).suffix and str(source) in models.list_models()


def registered_model(name: str) -> str:
    """argparse type of a `--model NAME` flag: a registered model name, else a usage error listing them."""
    known = models.list_models()
    if name not in known:
        raise argparse.ArgumentTypeError(f"unknown model {name!r}; known: {', '.join(known)}")
    return name


def checkpoint_path(path: str) -> str:
    """argparse type of a `--checkpoint PATH` flag: the path, spelt so that `load_model` never reads it as a
    registered model name (a checkpoint file called `cv`, say)."""
    return os.path.join(".", path) if is_model_name(path) else path


def model_from_checkpoint(checkpoint: dict[str, Any], path: str | os.PathLike) -> OccupancyFlowModel:
    """The model a read checkpoint names (`model_spec`), built as it was trained, with its weights;
    errors name the file `path` it came from."""
    spec = model_spec(checkpoint, path)
    model = models.create(spec["name"], preset=spec["preset"], **spec["overrides"])
    state = {key[len(STATE_PREFIX):]: value for key, value in checkpoint["state_dict"].items()
             if key.startswith(STATE_PREFIX)}
    try:
        model.load_state_dict(state)
    except RuntimeError as error:
        raise CheckpointError(f"weights in {path} do not fit model {spec['name']!r}: {error}") from error
    return model


def load_model(source: str | os.PathLike, *, preset: str = "paper",
               device: torch.device | str = "cpu") -> OccupancyFlowModel:
    """A model in eval mode on `device`: `source` is a registered model name (built at `preset`) or the
    path of a checkpoint (built as it was trained; `preset` is ignored)."""
    if is_model_name(source):
        model = models.create(str(source), preset=preset)
    else:
        model = model_from_checkpoint(read_checkpoint(source), source)
    return model.to(device).eval()


def to_predictions(output: torch.Tensor) -> dict[str, torch.Tensor]:
    """Model output [B, K, 4, H, W] (logits, flow) -> the metrics' prediction grids, float32: observed and
    occluded occupancy probabilities [B, K, H, W, 1] and flow [B, K, H, W, 2]."""
    output = output.float()
    probabilities = torch.sigmoid(output[:, :, :2])
    return {
        "observed_occupancy": probabilities[:, :, 0, ..., None],
        "occluded_occupancy": probabilities[:, :, 1, ..., None],
        "flow": output[:, :, 2:].movedim(2, -1).contiguous(),
    }


@torch.no_grad()
def predict(model: OccupancyFlowModel, inputs: ModelInputs) -> dict[str, torch.Tensor]:
    """The model's predictions for a batch, as `to_predictions` gives them, on the model's device."""
    weight = next(itertools.chain(model.parameters(), model.buffers()), None)  # cv has none
    if weight is not None:
        inputs = inputs.to(weight.device)
    return to_predictions(model(inputs))


@dataclasses.dataclass
class SceneBatchItems:
    """What `scene_batches` yields: the scenario ids, the model inputs and (unless asked not to) the
    truth of a batch of scenes, plus the scenes themselves when kept."""

    scenario_ids: list[str]
    inputs: ModelInputs
    targets: Targets | None
    scenes: list[Scene] | None


@dataclasses.dataclass(frozen=True)
class _EvaluationSample:
    """Scene -> (id, ModelInputs, Targets | None, Scene | None) in a DataLoader worker; None for a scene
    not in `wanted`."""

    config: FeatureConfig
    with_targets: bool
    keep_scenes: bool
    wanted: frozenset[str] | None

    def __call__(self, scene: Scene) -> tuple | None:
        if self.wanted is not None and scene.scenario_id not in self.wanted:
            return None
        sample = SampleBuilder(self.config)(scene)
        return (scene.scenario_id, sample.inputs, sample.targets if self.with_targets else None,
                scene if self.keep_scenes else None)


def _collate(items: list[tuple | None]) -> SceneBatchItems | None:
    """Stacks a DataLoader batch of `_EvaluationSample` results, leaving out the unwanted scenes."""
    items = [item for item in items if item is not None]
    if not items:
        return None
    ids, inputs, targets, scenes = zip(*items)
    return SceneBatchItems(
        scenario_ids=list(ids),
        inputs=merge_fields(inputs, batched=False),
        targets=None if targets[0] is None else merge_fields(targets, batched=False),
        scenes=None if scenes[0] is None else list(scenes),
    )


def read_scenario_ids(path: str | os.PathLike) -> frozenset[str]:
    """The scenario ids of a list file (one per line, as Waymo's `validation_scenario_ids.txt`)."""
    try:
        lines = Path(path).read_text().split()
    except OSError as error:
        raise OSError(f"cannot read scenario-id list {path}: {error}") from error
    if not lines:
        raise ValueError(f"scenario-id list {path} is empty")
    return frozenset(lines)


def scene_batches(
    data: PathSpec,
    config: FeatureConfig,
    *,
    batch_size: int = 4,
    num_workers: int = 0,
    scenario_ids: frozenset[str] | None = None,
    with_targets: bool = True,
    keep_scenes: bool = False,
    rank: int = 0,
    world_size: int = 1,
) -> Iterator[SceneBatchItems]:
    """Batches of every scene of `data` (record paths or globs) in file order, built at `config` in
    `num_workers` DataLoader workers; only the scenes in `scenario_ids` when given; with `world_size` > 1,
    this rank's share (`SceneShards`' split). Corrupt records are skipped and counted (logged by
    `SceneShards`)."""
    transform = _EvaluationSample(config, with_targets, keep_scenes, scenario_ids)
    dataset = SceneShards(data, transform, rank=rank, world_size=world_size)
    dataset.prepare_for_workers(num_workers)
    loader = DataLoader(dataset, batch_size=batch_size, num_workers=num_workers, collate_fn=_collate)
    for batch in loader:
        if batch is not None:
            yield batch
