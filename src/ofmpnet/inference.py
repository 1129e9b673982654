"""Models for inference: a registered baseline by name or a trained model from a checkpoint, and their
predictions as Waymo's grids.

    model = load_model("cv", preset="small")            # a registered model, fresh weights (cv has none)
    model = load_model("runs/small/checkpoints/best.ckpt")
    pred = predict(model, inputs)   # {"observed_occupancy", "occluded_occupancy": [B,K,H,W,1], "flow": [B,K,H,W,2]}
    pred = predict(Predictor(model, precision="bf16"), inputs)   # the same through bf16 autocast
    for batch, (pred,) in predict_scenes([Predictor(model)], "data/*.tfrecord", model.feature_config): ...

A checkpoint (written by `ofmpnet train`) names its model in `hyper_parameters["model"]`
(`{"name", "preset", "overrides"}`) and holds its weights under `state_dict` with the prefix `model.`;
it is read with `torch.load(weights_only=True)` only (`checkpoint.read_checkpoint`). A run with
`trainer.ema_decay` keeps the moving average there and the trained weights under `current_model_state`:
`weights="ema"` (the default) loads the former, `weights="trained"` the latter (the same where there is no
average).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import reprlib
import traceback
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from ofmpnet import models
from ofmpnet.checkpoint import read_checkpoint
from ofmpnet.data.io import PathSpec
from ofmpnet.data.shards import SceneShards
from ofmpnet.distributed import rank_and_world_size
from ofmpnet.errors import CheckpointError, ConfigError, NoScenesError, WorkerError
from ofmpnet.model_inputs import FeatureConfig, ModelInputs, vehicle_output
from ofmpnet.models.base import OccupancyFlowModel
from ofmpnet.samples import BUILD_ON, Batch, SampleBuilder, builds_on_device, collate

STATE_PREFIX = "model."  # the LightningModule's attribute that holds the model
WEIGHTS = ("ema", "trained")  # which of a checkpoint's weights to load (see the module doc)
TRAINED_STATE = "current_model_state"  # where Lightning's WeightAveraging keeps the trained weights


def model_spec(checkpoint: dict[str, Any], path: str | os.PathLike) -> dict[str, Any]:
    """The `{"name", "preset", "overrides"}` entry of a checkpoint, checked; errors name the file."""
    hyper_parameters = checkpoint.get("hyper_parameters")
    spec = hyper_parameters.get("model") if isinstance(hyper_parameters, dict) else None
    if not isinstance(spec, dict) or not isinstance(spec.get("name"), str):
        raise CheckpointError(f"{path} does not name its model (hyper_parameters['model']['name'])")
    preset, overrides = spec.get("preset", "paper"), spec.get("overrides") or {}
    if not isinstance(preset, str):
        raise CheckpointError(f"{path}: hyper_parameters['model']['preset'] must be a preset name, not "
                              f"{reprlib.repr(preset)}")
    if not isinstance(overrides, dict) or not all(isinstance(key, str) for key in overrides):
        raise CheckpointError(f"{path}: hyper_parameters['model']['overrides'] must map option names to values "
                              f"(it is a {type(overrides).__name__})")
    return {"name": spec["name"], "preset": preset, "overrides": dict(overrides)}


def is_model_name(source: str | os.PathLike) -> bool:
    """Whether `load_model` reads `source` as a registered model name (else as a checkpoint path)."""
    return not Path(source).suffix and str(source) in models.list_models()


def model_from_checkpoint(checkpoint: dict[str, Any], path: str | os.PathLike,
                          weights: str = "ema") -> OccupancyFlowModel:
    """The model a read checkpoint names (`model_spec`), built as it was trained, with its `weights` (`WEIGHTS`);
    errors name the file `path` it came from."""
    if weights not in WEIGHTS:
        raise ConfigError(f"weights must be one of {', '.join(WEIGHTS)}, not {weights!r}")
    spec = model_spec(checkpoint, path)
    try:
        model = models.create(spec["name"], preset=spec["preset"], **spec["overrides"])
    except ConfigError as error:  # an unknown model, or options of another model that the builder refuses
        if error.__cause__ is None:
            raise CheckpointError(f"{path}: {error}") from error
        raise CheckpointError(f"{path} names model {spec['name']!r} with options {sorted(spec['overrides'])} that it "
                              f"does not take ({error.__cause__}); hyper_parameters['model'] must name the model "
                              f"that was trained") from error
    try:
        entry = TRAINED_STATE if weights == "trained" and TRAINED_STATE in checkpoint else "state_dict"
        model.load_state_dict(_model_weights(checkpoint[entry], model, path, entry))
    except RuntimeError as error:
        raise CheckpointError(f"weights in {path} do not fit model {spec['name']!r}: {error}") from error
    return model


def _model_weights(state: Any, model: OccupancyFlowModel, path: str | os.PathLike,
                   entry: str = "state_dict") -> dict[str, torch.Tensor]:
    """The model's tensors in a checkpoint's state dict (the checkpoint's `entry`; keys under STATE_PREFIX, the
    prefix dropped), checked to be `model`'s keys and shapes, of its kind of dtype (a half-precision copy of
    float weights loads; integers for floats or the reverse do not, nor does anything complex) and finite;
    errors name the file and the entry."""
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: {entry} is a {type(state).__name__}, not a dict of tensors")
    expected = model.state_dict()
    weights = {key[len(STATE_PREFIX):]: value for key, value in state.items()
               if isinstance(key, str) and key.startswith(STATE_PREFIX)}  # Lightning may keep other tensors
    missing, unexpected = sorted(expected.keys() - weights.keys()), sorted(weights.keys() - expected.keys())
    if missing or unexpected:
        raise CheckpointError(f"weights in {path} do not fit model {type(model).__name__}: "
                              f"{_some(missing)} missing, {_some(unexpected)} unexpected (another model's?)")
    for name, value in weights.items():
        where, wanted = f"{path}: {entry}[{STATE_PREFIX + name!r}]", expected[name]
        if not isinstance(value, torch.Tensor):
            raise CheckpointError(f"{where} is a {type(value).__name__}, not a tensor")
        if value.is_complex() or value.is_floating_point() != wanted.is_floating_point():
            raise CheckpointError(f"{where} is {value.dtype}; model {type(model).__name__} holds {wanted.dtype} there")
        if value.shape != wanted.shape:
            raise CheckpointError(f"{where} is {list(value.shape)}; model {type(model).__name__} holds "
                                  f"{list(wanted.shape)} there")
        if value.is_floating_point() and not torch.isfinite(value).all():
            raise CheckpointError(f"{where} holds NaN or inf (saved from a run that diverged?)")
    return weights


def _some(names: list[str], shown: int = 3) -> str:
    """`names` counted, the first few named: '2 (a, b)', '0'."""
    listed = ", ".join(names[:shown]) + (", ..." if len(names) > shown else "")
    return f"{len(names)} ({listed})" if names else "0"


def load_model(source: str | os.PathLike, *, preset: str = "paper", device: torch.device | str = "cpu",
               weights: str = "ema") -> OccupancyFlowModel:
    """A model in eval mode on `device`: `source` is a registered model name (built at `preset`) or the
    path of a checkpoint (built as it was trained, with its `weights`; `preset` is ignored)."""
    if is_model_name(source):
        model = models.create(str(source), preset=preset)
    else:
        model = model_from_checkpoint(read_checkpoint(source), source, weights)
    return model.to(device).eval()


def to_predictions(output: torch.Tensor) -> dict[str, torch.Tensor]:
    """Model output [B, K, 4 C, H, W] (logits, flow of C classes) -> the metrics' prediction grids of the
    vehicles (the challenge's class), float32: observed and occluded occupancy probabilities [B, K, H, W, 1]
    and flow [B, K, H, W, 2]."""
    output = vehicle_output(output).float()
    probabilities = torch.sigmoid(output[:, :, :2])
    return {
        "observed_occupancy": probabilities[:, :, 0, ..., None],
        "occluded_occupancy": probabilities[:, :, 1, ..., None],
        "flow": output[:, :, 2:].movedim(2, -1).contiguous(),
    }


PRECISIONS = ("fp32", "bf16")


class Predictor:
    """A model made ready to predict: eval mode, `inference_mode`, and with `precision="bf16"` bf16 autocast
    (on CPUs with AMX-BF16 and on GPUs, ~1.5x faster; the output stays float32), with `compile`
    `torch.compile` (CPU inductor needs gcc). Called on ModelInputs (moved to the model's device), it
    returns the float32 output [B, K, 4 C, H, W] of the model's C `output_classes` (`to_predictions` takes
    the vehicles')."""

    def __init__(self, model: OccupancyFlowModel, precision: str = "fp32", compile: bool = False) -> None:
        if precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {', '.join(PRECISIONS)}, not {precision!r}")
        self.model = model.eval()
        self.precision = precision
        weight = next(itertools.chain(model.parameters(), model.buffers()), None)  # cv has none
        self.device = torch.device("cpu") if weight is None else weight.device
        self._forward = torch.compile(model) if compile else model

    def __call__(self, inputs: ModelInputs) -> torch.Tensor:
        with torch.inference_mode(), torch.autocast(self.device.type, torch.bfloat16, enabled=self.precision == "bf16"):
            return self._forward(inputs.to(self.device)).float()


def predict(model: OccupancyFlowModel | Predictor, inputs: ModelInputs) -> dict[str, torch.Tensor]:
    """The predictions of a model (in fp32) or of a Predictor for a batch, as `to_predictions` gives them,
    on the model's device."""
    predictor = model if isinstance(model, Predictor) else Predictor(model)
    return to_predictions(predictor(inputs))


def read_scenario_ids(path: str | os.PathLike) -> frozenset[str]:
    """The scenario ids of a list file (one per line, as Waymo's `validation_scenario_ids.txt`)."""
    try:
        lines = Path(path).read_text().split()
    except OSError as error:
        raise OSError(f"cannot read scenario-id list {path}: {error}") from error
    if not lines:
        raise ConfigError(f"scenario-id list {path} is empty")
    return frozenset(lines)


def worker_error(error: BaseException) -> WorkerError | None:
    """The WorkerError of an exception by which torch's DataLoader reports a worker that died (raised in the
    main process wherever it was when it noticed), else None. torch says so in a RuntimeError, from its
    SIGCHLD handler or at the next batch; or, when the worker died in the middle of handing a batch over and
    was not reaped yet, the handover's ConnectionResetError or EOFError comes out of the loader as it is."""
    message = str(error)
    if isinstance(error, RuntimeError) and message.startswith("DataLoader worker"):
        detail = message.split(". Details are lost")[0].rstrip(". ")  # torch's advice to rerun is about bugs
    elif isinstance(error, (ConnectionResetError, EOFError)) and _raised_in_a_data_loader(error):
        detail = f"the batch it was handing over was cut off: {type(error).__name__}: {message or 'no data'}"
    else:
        return None
    return WorkerError(f"a data-loading worker process died ({detail}): killed, or short of memory "
                       f"(fewer workers use less)")


def _raised_in_a_data_loader(error: BaseException) -> bool:
    return any(Path(frame.f_code.co_filename).match("torch/utils/data/dataloader.py")
               for frame, _ in traceback.walk_tb(error.__traceback__))


def sample_batches(
    data: PathSpec,
    config: FeatureConfig,
    *,
    batch_size: int = 4,
    num_workers: int = 0,
    scenario_ids: frozenset[str] | None = None,
    with_targets: bool = True,
    rank: int = 0,
    world_size: int = 1,
    tagged: bool = False,
    device: torch.device | str | None = None,
) -> Iterator[Batch]:
    """Batches of every scene of `data` (record paths or globs) in file order, built at `config`: in
    `num_workers` DataLoader workers, or with a `device` on it, a batch at a time, the workers only parsing
    (`samples.BUILD_ON`); only the scenes in `scenario_ids` when given; with `world_size` > 1, this rank's
    share (`SceneShards`' split); `tagged`: with their `consumers` and `records` (where each scene's record
    is). Corrupt records are skipped and counted (logged by `SceneShards`)."""
    builder = SampleBuilder(config, with_targets=with_targets)
    dataset = SceneShards(data, builder if device is None else None, rank=rank, world_size=world_size,
                          scenario_ids=scenario_ids, tagged=tagged)
    dataset.prepare_for_workers(num_workers)
    for batch in DataLoader(dataset, batch_size=batch_size, num_workers=num_workers, collate_fn=collate):
        yield batch if device is None else builder.build(batch, device)


@dataclasses.dataclass(frozen=True)
class Loading:
    """How a prediction loop loads its scenes: `batch_size` scenes a batch, `num_workers` DataLoader workers,
    and where the samples are built (`build_on`, `samples.BUILD_ON`: in the workers, or on the model's
    device a batch at a time)."""

    batch_size: int = 4
    num_workers: int = 0
    build_on: str = "auto"

    def __post_init__(self) -> None:
        if self.build_on not in BUILD_ON:
            raise ConfigError(f"build_on must be one of {', '.join(BUILD_ON)}, not {self.build_on!r}")


def predict_scenes(
    predictors: Sequence[Predictor],
    data: PathSpec,
    config: FeatureConfig,
    *,
    scenario_ids: frozenset[str] | None = None,
    loading: Loading = Loading(),
    with_targets: bool = True,
    tagged: bool = False,
    bar: tqdm | None = None,
    shard: bool = True,
) -> Iterator[tuple[Batch, list[dict[str, torch.Tensor]]]]:
    """The one prediction loop (of evaluate, predict and visualize): `sample_batches` of `data` built at
    `config` as `loading` says (in the loader workers, or on the first predictor's device), with `shard` this
    process's share where torch.distributed is initialised (else every scene), each batch with every
    predictor's predictions (`predict`); each batch's scenes are counted on `bar` once the caller has taken
    it."""
    if not predictors:
        raise ValueError("predict_scenes needs at least one predictor")
    rank, world_size = rank_and_world_size() if shard else (0, 1)
    device = predictors[0].device if builds_on_device(loading.build_on, predictors[0].device) else None
    for batch in sample_batches(data, config, batch_size=loading.batch_size, num_workers=loading.num_workers,
                                scenario_ids=scenario_ids, with_targets=with_targets, rank=rank,
                                world_size=world_size, tagged=tagged, device=device):
        yield batch, [predict(predictor, batch.inputs) for predictor in predictors]
        if bar is not None:
            bar.update(len(batch.scenario_ids))


def scene_bar(description: str, scenario_ids: frozenset[str] | None = None, *, total: int | None = None,
              progress: bool = True) -> tqdm:
    """The progress bar of a prediction loop, in scenes: of `total`, else of the listed `scenario_ids`."""
    total = total if total is not None else (len(scenario_ids) if scenario_ids else None)
    return tqdm(total=total, desc=description, unit="scene", disable=not progress)


def no_scenes(files: Sequence[str], scenario_ids: frozenset[str] | None, purpose: str) -> NoScenesError:
    """The error of a selection that holds no scene to `purpose` ("evaluate"): the data, or the listed ids."""
    data = files[0] if len(files) == 1 else f"the {len(files)} files from {files[0]} on"
    if scenario_ids:
        return NoScenesError(f"none of the {len(scenario_ids)} listed scenario ids is in {data}: nothing to {purpose}")
    return NoScenesError(f"no scene to {purpose} in {data}")
