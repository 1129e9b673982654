"""Challenge submissions: `ofmpnet predict` writes a model's predictions as Waymo's `ChallengeSubmission`
shards, `ofmpnet submit` packs them into the archive the server takes, or checks an archive.

The format, as waymo-open-dataset's `occupancy_flow_submission.proto` and its occupancy-flow tutorial
define it:

- one binary proto per input shard, `occupancy_flow_submission.binproto-{i:05d}-of-{K:05d}` for the
  i-th of the K sorted input files: a `ChallengeSubmission` with the metadata (account, method, authors,
  ..., the required `uses_*` flags and `num_model_parameters`) and a `ScenarioPrediction` per scene;
- a `ScenarioPrediction` holds `num_waypoints` (8) `Waypoint`s, each three zlib-compressed row-major
  arrays on the task grid (256 x 256): observed and occluded occupancy [H, W, 1] uint8 = round(p * 255),
  flow [H, W, 2] int8 = clip(round(flow), -128, 127), (dx, dy) interleaved;
- the archive is a gzip tar of the shards at its top level (the tutorial: `tar czf ... -C testing .`).

The shards do not record their grid: `read_submission` and `check_submission` decode against a task
config, the challenge's unless told otherwise; `predict` refuses models of any other task unless asked.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import lzma
import math
import os
import re
import tarfile
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import torch.distributed as dist
import yaml
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError, Message
from google.protobuf.unknown_fields import UnknownFieldSet
from tqdm import tqdm

from ofmpnet import configs
from ofmpnet.atomic import atomic_path
from ofmpnet.data.io import expand_paths
from ofmpnet.distributed import rank_and_world_size
from ofmpnet.errors import ConfigError, OfmpnetError, SubmissionError
from ofmpnet.inference import (
    Predictor,
    predict,
    sample_batches,
)
from ofmpnet.metrics import PRED_KEYS
from ofmpnet.model_inputs import FeatureConfig
from ofmpnet.models.base import OccupancyFlowModel
from ofmpnet.protos import occupancy_flow_submission_pb2 as submission_pb2
from ofmpnet.task import TaskConfig

logger = logging.getLogger(__name__)

CHALLENGE_TASK = TaskConfig()  # the grid and waypoints the server scores
SHARD_PREFIX = "occupancy_flow_submission.binproto"
_SHARD_NAME = re.compile(rf"{re.escape(SHARD_PREFIX)}-(\d{{5}})-of-(\d{{5}})")
# Prediction grid -> its field of the submission proto's Waypoint, and its stored dtype.
SUBMISSION_FIELDS = {
    "observed_occupancy": "observed_vehicles_occupancy",
    "occluded_occupancy": "occluded_vehicles_occupancy",
    "flow": "all_vehicles_flow",
}
_DTYPES = {"observed_occupancy": np.uint8, "occluded_occupancy": np.uint8, "flow": np.int8}


def _metadata_fields() -> dict[str, tuple[type, bool]]:
    """ChallengeSubmission's fields other than the predictions -> (value type, repeated); each is text or
    true/false, one or a list. Repeated is read off an empty message: protobuf 7 has no descriptor label."""
    empty = submission_pb2.ChallengeSubmission()
    return {field.name: (bool if field.type == FieldDescriptor.TYPE_BOOL else str,
                         not isinstance(getattr(empty, field.name), (bool, str)))
            for field in empty.DESCRIPTOR.fields if field.name != "scenario_predictions"}


METADATA_FIELDS = _metadata_fields()
# What a valid submission must set: the four fields the proto marks REQUIRED, and who submits what (the
# server files the result under them).
REQUIRED_METADATA = ("account_name", "unique_method_name", "authors", "uses_lidar_data", "uses_camera_data",
                     "uses_public_model_pretraining", "num_model_parameters")
_PARAMETER_COUNT = re.compile(r"[0-9]+[KMBT]")  # the proto's "integer number followed by a multiplier suffix"
_EXAMPLES = 5  # ids named per kind of problem in a check report
_MAX_SHARD_BYTES = 2**31 - 1  # protobuf's limit on a serialised message


def shard_name(index: int, count: int) -> str:
    """The file name of shard `index` of `count`, as Waymo names them."""
    return f"{SHARD_PREFIX}-{index:05d}-of-{count:05d}"


def format_parameter_count(count: int) -> str:
    """A parameter count as the proto wants it, a rounded integer with a suffix: 13_245_000 -> "13M",
    999_600 -> "1M", 0 -> "0K"."""
    for power, suffix in ((4, "T"), (3, "B"), (2, "M")):
        if round(count / 1000**power) >= 1:
            return f"{round(count / 1000**power)}{suffix}"
    return f"{round(count / 1000)}K"


# Metadata.

def build_metadata(values: Mapping[str, Any]) -> submission_pb2.ChallengeSubmission:
    """A ChallengeSubmission holding only the metadata `values` (keyed by proto field name; None means
    not given); raises SubmissionError naming unknown keys, wrong types and every required field missing."""
    unknown = sorted(set(values) - set(METADATA_FIELDS))
    if unknown:
        raise SubmissionError(f"unknown submission metadata field(s) {unknown}; known: {', '.join(METADATA_FIELDS)}")
    message = submission_pb2.ChallengeSubmission()
    for name, value in values.items():
        if value is None:
            continue
        expected, repeated = METADATA_FIELDS[name]
        items = [value] if not repeated or isinstance(value, str) else value  # one author may be a string
        if not isinstance(items, list) or not all(isinstance(item, expected) for item in items):
            kind = "true or false" if expected is bool else "text"
            raise SubmissionError(f"submission metadata {name!r} must be {'a list of ' if repeated else ''}{kind}, "
                                  f"got {value!r}")
        if repeated:
            getattr(message, name).extend(items)
        else:
            setattr(message, name, value)
    problems = metadata_problems(message)
    missing = _missing_metadata(message)
    if missing:  # the first problem: say where the fields come from
        flags = ", ".join("--" + name.replace("_", "-") for name in missing)
        problems[0] += ("; give them in the YAML of --metadata (`ofmpnet configs show submission.example` prints "
                        f"one) or as flags ({flags})")
    if problems:
        raise SubmissionError("submission metadata: " + "; ".join(problems))
    return message


def _missing_metadata(submission: submission_pb2.ChallengeSubmission) -> list[str]:
    """The required fields not set (proto2 presence, so an explicit `false` counts as set; text and lists:
    non-empty)."""
    def is_set(name: str) -> bool:
        kind, repeated = METADATA_FIELDS[name]
        return bool(getattr(submission, name)) if repeated or kind is str else submission.HasField(name)

    return [name for name in REQUIRED_METADATA if not is_set(name)]


def metadata_problems(submission: submission_pb2.ChallengeSubmission) -> list[str]:
    """What makes a shard's metadata invalid: required fields not set, text that is not UTF-8 (a parsed
    proto2 string holds any bytes), a malformed parameter count, public-model pre-training with no model
    named."""
    missing = _missing_metadata(submission)
    problems = [f"required field(s) missing: {', '.join(missing)}"] if missing else []
    undecodable = [name for name, (kind, repeated) in METADATA_FIELDS.items() if kind is str and any(
        isinstance(value, bytes) for value in (getattr(submission, name) if repeated else [getattr(submission, name)]))]
    if undecodable:
        problems.append(f"{', '.join(undecodable)}: not UTF-8 text")
    count = submission.num_model_parameters
    if isinstance(count, str) and count and not _PARAMETER_COUNT.fullmatch(count):
        problems.append(f"num_model_parameters {count!r} is not an integer with a suffix K, M, B or T (e.g. '200K')")
    if submission.uses_public_model_pretraining and not submission.public_model_names:
        problems.append("uses_public_model_pretraining is true but public_model_names is empty")
    return problems


def read_metadata_file(path: str | os.PathLike) -> dict[str, Any]:
    """The metadata mapping of a YAML file or built-in name (keys: the proto's field names, as the built-in
    `submission.example`)."""
    try:
        data = yaml.safe_load(configs.find(path, what="submission metadata").read_text())
    except ConfigError as error:  # says the file and why already
        raise SubmissionError(str(error)) from error
    except (OSError, yaml.YAMLError) as error:
        raise SubmissionError(f"cannot read submission metadata {path}: {error}") from error
    if not isinstance(data, dict):
        raise SubmissionError(f"{path}: expected a mapping of submission metadata fields")
    return data


# Quantisation and the byte layout.

def quantize(grids: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Prediction grids -> the stored integers: occupancy round(p * 255) uint8 (p clipped to [0, 1]), flow
    clip(round(flow), -128, 127) int8; numpy's round, half to even, as Waymo's tutorial."""
    out = {}
    for key, dtype in _DTYPES.items():
        value = np.asarray(grids[key], dtype=np.float32)
        if not np.isfinite(value).all():
            raise SubmissionError(f"{key} holds NaN or infinite values")
        if dtype is np.uint8:
            out[key] = np.round(np.clip(value, 0, 1) * 255).astype(np.uint8)
        else:
            out[key] = np.clip(np.round(value), -128, 127).astype(np.int8)
    return out


def dequantize(quantized: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Stored integers -> float32 prediction grids: occupancy q / 255, flow as is."""
    return {key: np.asarray(quantized[key], np.float32) / (255 if dtype is np.uint8 else 1)
            for key, dtype in _DTYPES.items()}


def encode_scenario(scenario_id: str, grids: Mapping[str, np.ndarray]) -> submission_pb2.ScenarioPrediction:
    """The ScenarioPrediction of one scene's grids (`inference.predict`'s, without the batch axis:
    occupancy [K, H, W, 1], flow [K, H, W, 2])."""
    for key, channels in PRED_KEYS.items():
        shape = np.shape(grids[key])
        if len(shape) != 4 or shape[-1] != channels:
            raise SubmissionError(f"scenario {scenario_id}: {key} has shape {shape}, expected [K, H, W, {channels}]")
    try:
        quantized = quantize(grids)
    except SubmissionError as error:
        raise SubmissionError(f"scenario {scenario_id}: {error}") from error
    prediction = submission_pb2.ScenarioPrediction(scenario_id=scenario_id)
    for k in range(quantized["flow"].shape[0]):
        prediction.waypoints.add(**{field: zlib.compress(quantized[key][k].tobytes())
                                    for key, field in SUBMISSION_FIELDS.items()})
    return prediction


def decode_scenario(prediction: submission_pb2.ScenarioPrediction,
                    task: TaskConfig = CHALLENGE_TASK) -> dict[str, np.ndarray]:
    """One ScenarioPrediction -> float32 grids [K, H, W, C] of `task`'s size (`dequantize`d); raises
    SubmissionError saying what is wrong: no id or one not UTF-8, fields no ScenarioPrediction has, the
    waypoint count, a field missing, not zlib, bytes after the zlib stream, or a size other than the grid's."""
    if not prediction.scenario_id:
        raise SubmissionError("no scenario_id")
    if isinstance(prediction.scenario_id, bytes):
        raise SubmissionError("scenario_id is not UTF-8 text")
    _refuse_unknown_fields(prediction, "the ScenarioPrediction")
    if len(prediction.waypoints) != task.num_waypoints:
        raise SubmissionError(f"{len(prediction.waypoints)} waypoints, expected {task.num_waypoints}")
    h, w = task.grid_height_cells, task.grid_width_cells
    quantized = {key: np.empty((task.num_waypoints, h, w, PRED_KEYS[key]), _DTYPES[key]) for key in _DTYPES}
    for k, waypoint in enumerate(prediction.waypoints):
        _refuse_unknown_fields(waypoint, f"waypoint {k}")
        for key, field in SUBMISSION_FIELDS.items():
            size = quantized[key][k].nbytes
            where = f"waypoint {k} {field}"
            if not waypoint.HasField(field):
                raise SubmissionError(f"{where}: missing")
            stream = zlib.decompressobj()
            try:
                raw = stream.decompress(getattr(waypoint, field), size + 1)  # bounded: no zlib bomb
            except zlib.error as error:
                raise SubmissionError(f"{where}: not zlib data ({error})") from error
            expected = f"expected {size} ({h}x{w}x{PRED_KEYS[key]})"
            if len(raw) > size:
                raise SubmissionError(f"{where}: decodes to more than {size} bytes, {expected}")
            if not stream.eof:
                raise SubmissionError(f"{where}: truncated zlib stream")
            if len(raw) != size:
                raise SubmissionError(f"{where}: decodes to {len(raw)} bytes, {expected}")
            if stream.unused_data:
                raise SubmissionError(f"{where}: {len(stream.unused_data)} bytes after the zlib stream")
            quantized[key][k] = np.frombuffer(raw, _DTYPES[key]).reshape(h, w, -1)
    return dequantize(quantized)


def _refuse_unknown_fields(message: Message, what: str) -> None:
    """Raises SubmissionError when `message` holds fields its type does not have: bytes damaged on the way
    (a flipped tag moves a field there), or another proto."""
    unknown = sorted({field.field_number for field in UnknownFieldSet(message)})
    if unknown:
        raise SubmissionError(f"{what} holds field number(s) {unknown}, which {message.DESCRIPTOR.name} has not: "
                              "damaged, or another proto")


# Writing.

_Predictions = list[tuple[int, submission_pb2.ScenarioPrediction]]  # (record index in its file, prediction)


def write_submission(
    model: OccupancyFlowModel,
    data: str | os.PathLike | Iterable[str | os.PathLike],
    out: str | os.PathLike,
    metadata: submission_pb2.ChallengeSubmission,
    *,
    scenario_ids: frozenset[str] | None = None,
    batch_size: int = 4,
    num_workers: int = 0,
    allow_any_task: bool = False,
    precision: str = "fp32",
    progress: bool = False,
) -> dict[str, Any]:
    """Writes OUT/`shard_name(i, K)` for the i-th of the K sorted input files (paths or globs): `metadata`
    plus the model's predictions of its scenes (only those in `scenario_ids` when given), in the file's
    record order. Each shard is written atomically, so an error leaves complete shards only. Returns a
    summary: shards, scenarios, requested ids not found (counted, and logged; `check_submission` judges
    the result).

    Under torchrun (torch.distributed initialised), every rank predicts its share of each file's scenes
    (`SceneShards`' split) and the first gathers them, file by file, and writes the shards one process
    would write; every rank returns the same summary and raises the same errors."""
    task = model.feature_config.task
    if task != CHALLENGE_TASK and not allow_any_task:
        differ = ", ".join(f"{name}={getattr(task, name)} (challenge: {getattr(CHALLENGE_TASK, name)})"
                           for name in task.differing_fields(CHALLENGE_TASK))
        raise SubmissionError(f"the model predicts for another task than the challenge's: {differ}; the server "
                              "scores only the challenge's grid (allow_any_task / --allow-any-task writes it anyway)")
    files = sorted(set(expand_paths(data)))
    predictor = Predictor(model, precision)
    out = Path(out)
    names = [shard_name(i, len(files)) for i in range(len(files))]
    rank, world_size = rank_and_world_size()
    stale = [_stale_shards(out, names) if rank == 0 else None]
    if world_size > 1:  # the first rank writes the shards: its folder decides, on every rank
        dist.broadcast_object_list(stale, src=0)
    if stale[0]:
        raise SubmissionError(f"{out} holds shards of another submission ({stale[0][0]}, ...): use an empty folder")
    found: set[str] = set()
    written = 0
    with tqdm(total=len(scenario_ids) if scenario_ids else None, desc="predict", unit="scene",
              disable=not progress) as bar:
        for path, name in zip(files, names):
            failure: OfmpnetError | None = None
            predictions: _Predictions = []
            try:
                predictions = _predict_file(predictor, path, model.feature_config, scenario_ids, batch_size,
                                            num_workers, rank, world_size, bar)
            except OfmpnetError as error:  # raised below, on every rank
                failure = error
            ids = [prediction.scenario_id for _, prediction in predictions]
            if world_size > 1:
                own = len(ids)
                predictions, ids, failure = _merge_ranks(predictions, failure)
                bar.update(len(ids) - own)
            if failure is not None:
                raise failure
            found.update(ids)
            written += len(ids)
            if rank == 0:
                submission = submission_pb2.ChallengeSubmission()
                submission.CopyFrom(metadata)
                ordered = sorted(predictions, key=lambda item: item[0])  # the ranks' shares back in record order
                submission.scenario_predictions.extend(prediction for _, prediction in ordered)
                with atomic_path(out / name) as temp:
                    temp.write_bytes(submission.SerializeToString())
    if not written:  # shards with no scenario would only be rejected by the server
        if rank == 0:
            for name in names:
                (out / name).unlink(missing_ok=True)
        data_text = files[0] if len(files) == 1 else f"the {len(files)} files from {files[0]} on"
        wanted = f"none of the {len(scenario_ids)} listed scenario ids is" if scenario_ids else "no scene is"
        raise SubmissionError(f"{wanted} in {data_text}: nothing to submit")
    missing = len(scenario_ids - found) if scenario_ids else 0
    if missing and rank == 0:
        logger.warning("%d of the %d requested scenario ids are not in the data", missing, len(scenario_ids))
    return {"shards": len(files), "scenarios": written, "missing": missing, "out": str(out)}


def _stale_shards(out: Path, names: Sequence[str]) -> list[str]:
    """The shard files in `out` that are not among `names`: another submission's."""
    return sorted(path.name for path in out.glob(f"{SHARD_PREFIX}*") if path.name not in names) if out.is_dir() else []


def _predict_file(predictor: Predictor, path: str, features: FeatureConfig, scenario_ids: frozenset[str] | None,
                  batch_size: int, num_workers: int, rank: int, world_size: int, bar: tqdm) -> _Predictions:
    """This rank's share of the (selected) scenes of one file, predicted and encoded, with their record
    indices."""
    predictions: _Predictions = []
    for batch in sample_batches(path, features, batch_size=batch_size, num_workers=num_workers,
                               scenario_ids=scenario_ids, with_targets=False, rank=rank, world_size=world_size,
                               tagged=True):
        grids = {key: value.cpu().numpy() for key, value in predict(predictor, batch.inputs).items()}
        for j, scenario_id in enumerate(batch.scenario_ids):
            predictions.append((int(batch.records[j, 1]),
                                encode_scenario(scenario_id, {key: value[j] for key, value in grids.items()})))
        bar.update(len(batch))
    return predictions


def _merge_ranks(predictions: _Predictions, failure: OfmpnetError | None,
                 ) -> tuple[_Predictions, list[str], OfmpnetError | None]:
    """One file's predictions of every rank, on the first (the others keep none); and, on every rank, the
    scenario ids of them all and the error of the first rank that failed, if any (then nothing is gathered)."""
    rank, world_size = rank_and_world_size()
    statuses: list[tuple[OfmpnetError | None, list[str]] | None] = [None] * world_size
    dist.all_gather_object(statuses, (failure, [prediction.scenario_id for _, prediction in predictions]))
    ids = [scenario_id for _, share in statuses for scenario_id in share]
    failure = next((error for error, _ in statuses if error is not None), None)
    if failure is not None:
        return [], ids, failure
    shares: list[_Predictions | None] | None = [None] * world_size if rank == 0 else None
    dist.gather_object(predictions, shares, dst=0)
    return ([item for share in shares for item in share] if shares is not None else []), ids, None


def pack_submission(folder: str | os.PathLike, archive: str | os.PathLike) -> list[str]:
    """Writes the gzip tar the server takes, atomically: the shards of `folder`, flat. Refuses a folder
    whose shards are not one complete set i-of-K. Returns the shard names."""
    folder = Path(folder)
    names = sorted(path.name for path in folder.glob(f"{SHARD_PREFIX}*") if path.is_file())
    problems = _shard_set_problems(names)
    if problems:
        raise SubmissionError(f"{folder}: " + "; ".join(problems))
    with atomic_path(archive) as temp:
        with tarfile.open(temp, "w:gz") as tar:
            for name in names:
                tar.add(folder / name, arcname=name)
    return names


# Reading and checking.

def _is_gzip(path: str | os.PathLike) -> bool:
    """Whether a file starts as gzip does."""
    with open(path, "rb") as file:
        return file.read(2) == b"\x1f\x8b"


def _shard_set_problems(names: Sequence[str]) -> list[str]:
    """What keeps shard names from being one complete set i-of-K, each once, at the top level."""
    if not names:
        return [f"no submission shards ({SHARD_PREFIX}-iiiii-of-kkkkk)"]
    problems = [f"{name}: not a shard name ({SHARD_PREFIX}-iiiii-of-kkkkk at the archive's top level)"
                for name in names if not _SHARD_NAME.fullmatch(name)]
    problems += [f"{name}: appears {count} times" for name, count in collections.Counter(names).items() if count > 1]
    indices = {name: tuple(map(int, match.groups())) for name in names if (match := _SHARD_NAME.fullmatch(name))}
    totals = {count: name for name, (_, count) in sorted(indices.items())}  # a shard of each total
    if len(totals) > 1:
        problems.append(f"shards of different totals: {', '.join(sorted(totals.values()))}")
    elif totals:
        (total,) = totals
        present = {index for index, _ in indices.values()}
        absent = [shard_name(i, total) for i in range(total) if i not in present]
        if absent:
            problems.append(f"{len(absent)} of {total} shards missing: {', '.join(absent[:_EXAMPLES])}")
        problems += [f"{name}: shard index beyond the total" for name, (index, _) in indices.items() if index >= total]
    return problems


def _members(source: str | os.PathLike) -> Iterator[tuple[str, bytes | SubmissionError]]:
    """(name, bytes) of every file of an archive (names relative to its top, `./` dropped; folders
    skipped; links, special files and files too large for a shard as (name, the SubmissionError naming
    it)), or of every shard-named file of a folder. An archive is read to the end of its stream, so that a
    gzip, bzip2 or xz checksum is checked; raises SubmissionError naming the archive where it cannot be read."""
    source = Path(source)
    if source.is_dir():
        for path in sorted(source.glob(f"{SHARD_PREFIX}*")):
            if path.is_file():
                yield path.name, path.read_bytes()
        return
    try:
        with tarfile.open(source, "r:*") as tar:
            for member in tar:
                name = str(PurePosixPath(member.name))
                if member.isdir():
                    continue
                if not member.isfile():
                    kind = ("a symbolic link" if member.issym() else "a hard link" if member.islnk() else
                            "a FIFO" if member.isfifo() else "a device" if member.isdev() else "a special file")
                    yield name, SubmissionError(f"{name}: {kind}, not a regular file")
                    continue
                if member.size > _MAX_SHARD_BYTES:
                    yield name, SubmissionError(f"{name}: declares {member.size} bytes, more than a "
                                                f"ChallengeSubmission can hold ({_MAX_SHARD_BYTES})")
                    continue
                yield name, tar.extractfile(member).read()
            while tar.fileobj.read(1 << 20):  # the rest of the stream: its end holds the checksum
                pass
    except (tarfile.TarError, EOFError, zlib.error, lzma.LZMAError, OSError) as error:  # OSError: bad gzip, bzip2
        raise SubmissionError(f"{source}: not a readable tar archive: {error}") from error


def _parse_shard(name: str, payload: bytes | SubmissionError) -> submission_pb2.ChallengeSubmission:
    """The ChallengeSubmission of a shard's bytes; raises SubmissionError naming the shard when they are not
    one (fields at its top level that it has not included), or `_members`' error for a member it could not
    take."""
    if isinstance(payload, SubmissionError):
        raise payload
    submission = submission_pb2.ChallengeSubmission()
    try:
        submission.ParseFromString(payload)
        _refuse_unknown_fields(submission, "it")
    except (DecodeError, SubmissionError) as error:
        raise SubmissionError(f"{name}: not a ChallengeSubmission proto: {error}") from error
    return submission


def _id_text(scenario_id: str | bytes) -> str:
    """A parsed scenario id as text: one that is not UTF-8 (which a parsed proto2 string may be) with its
    undecodable bytes escaped."""
    return scenario_id if isinstance(scenario_id, str) else scenario_id.decode("utf-8", "backslashreplace")


def read_submission(source: str | os.PathLike, task: TaskConfig = CHALLENGE_TASK) -> dict[str, dict[str, np.ndarray]]:
    """Every scenario of a submission archive or shard folder, decoded: scenario id -> float32 grids
    [K, H, W, C] (`decode_scenario`), all in memory (8 MB a scenario at the challenge's size). Raises
    SubmissionError on an unreadable shard, a malformed or a duplicate scenario; `check_submission`
    reports them all instead, holding one shard at a time. Each error names the archive or folder, and the
    shard, scenario and field at fault."""
    decoded: dict[str, dict[str, np.ndarray]] = {}
    shards: dict[str, str] = {}  # scenario id -> the shard that holds it
    for name, payload in _members(source):
        try:
            _read_shard(name, payload, task, decoded, shards)
        except SubmissionError as error:
            raise SubmissionError(f"{source}: {error}") from error
    if not decoded:
        raise SubmissionError(f"{source}: no scenario predictions")
    return decoded


def _read_shard(name: str, payload: bytes | SubmissionError, task: TaskConfig,
                decoded: dict[str, dict[str, np.ndarray]], shards: dict[str, str]) -> None:
    """Decodes one shard's scenarios into `decoded` (and their shard into `shards`); raises SubmissionError
    naming the shard and the scenario."""
    for prediction in _parse_shard(name, payload).scenario_predictions:
        scenario_id = _id_text(prediction.scenario_id)
        if scenario_id in decoded:
            raise SubmissionError(f"{name}: scenario {scenario_id!r} appears twice (also in {shards[scenario_id]})")
        try:
            decoded[scenario_id] = decode_scenario(prediction, task)
        except SubmissionError as error:
            raise SubmissionError(f"{name}: scenario {scenario_id!r}: {error}") from error
        shards[scenario_id] = name


@dataclasses.dataclass
class SubmissionReport:
    """What `check_submission` found; `ok` when nothing is wrong."""

    shards: int = 0
    scenarios: int = 0
    missing: list[str] = dataclasses.field(default_factory=list)
    extra: list[str] = dataclasses.field(default_factory=list)
    duplicate: list[str] = dataclasses.field(default_factory=list)
    malformed: dict[str, str] = dataclasses.field(default_factory=dict)
    problems: list[str] = dataclasses.field(default_factory=list)  # of the archive and its shards

    @property
    def ok(self) -> bool:
        return not (self.missing or self.extra or self.duplicate or self.malformed or self.problems)

    def to_dict(self, examples: int = _EXAMPLES) -> dict[str, Any]:
        """JSON-ready: counts and the first `examples` ids of each kind of problem."""
        def listed(ids: list[str]) -> dict[str, Any]:
            return {"count": len(ids), "examples": ids[:examples]}

        return {
            "ok": self.ok, "shards": self.shards, "scenarios": self.scenarios,
            "missing": listed(self.missing), "extra": listed(self.extra), "duplicate": listed(self.duplicate),
            "malformed": {"count": len(self.malformed), "examples": dict(list(self.malformed.items())[:examples])},
            "problems": self.problems,
        }


_DECODED_SIZE = re.compile(r"decodes to (more than )?(\d+) bytes, expected \d+ \(\d+x\d+x1\)")


def _another_grid(report: SubmissionReport, task: TaskConfig) -> list[str]:
    """Why, in one problem, where every scenario is malformed by one size of its grids, smaller or larger
    than the task's: an archive that `predict --allow-any-task` wrote for another task, checked against
    this one."""
    sizes = {match.groups() if (match := _DECODED_SIZE.search(text)) else None for text in report.malformed.values()}
    if not report.malformed or len(report.malformed) != report.scenarios or len(sizes) != 1 or None in sizes:
        return []
    larger, cells = sizes.pop()
    side, grid = math.isqrt(int(cells)), f"{task.grid_height_cells}x{task.grid_width_cells}"
    if larger:
        held = f"grids larger than the task's {grid}"
    else:
        held = f"{side}x{side} grids where the task's are {grid}" if side * side == int(cells) else (
            f"grids smaller than the task's {grid}")
    return [f"every scenario holds {held}: an archive written for another grid (`predict --allow-any-task`) is "
            "checked with that grid's --task (the built-in small_grid is the small preset's)"]


def check_submission(source: str | os.PathLike, scenario_ids: frozenset[str] | None = None,
                     task: TaskConfig = CHALLENGE_TASK) -> SubmissionReport:
    """Decodes every scenario of an archive (or shard folder) and reports missing and extra scenarios
    (against `scenario_ids`, when given), duplicates, malformed ones (why, by id), and problems of the
    archive: not gzip-compressed, shard names, special files, unreadable shards, invalid or differing
    metadata. Each problem names the archive or the shard at fault. Holds one shard at a time."""
    report = SubmissionReport()
    seen: collections.Counter[str] = collections.Counter()
    names = []
    reference: tuple[str, submission_pb2.ChallengeSubmission] | None = None
    try:
        for name, payload in _members(source):
            names.append(name)
            try:
                shard = _parse_shard(name, payload)
            except SubmissionError as error:
                report.problems.append(str(error))
                continue
            report.shards += 1
            for prediction in shard.scenario_predictions:
                scenario_id = _id_text(prediction.scenario_id)
                seen[scenario_id] += 1
                try:
                    decode_scenario(prediction, task)
                except SubmissionError as error:
                    report.malformed[scenario_id] = f"{error} (in {name})"
            shard.ClearField("scenario_predictions")  # what is left is the metadata
            if reference is None:
                reference = (name, shard)
                report.problems.extend(f"{name}: {problem}" for problem in metadata_problems(shard))
            elif shard != reference[1]:
                report.problems.append(f"{name}: metadata differs from {reference[0]}'s")
    except SubmissionError as error:  # the archive itself is unreadable (from where it broke)
        report.problems.append(str(error))
    report.problems[:0] = _shard_set_problems(names)
    if Path(source).is_file() and not _is_gzip(source):
        report.problems.insert(0, f"{source}: not gzip-compressed; the server takes a gzip tar (tar czf)")
    report.scenarios = sum(seen.values())
    report.problems.extend(_another_grid(report, task))
    report.duplicate = sorted(scenario for scenario, count in seen.items() if count > 1)
    if scenario_ids is not None:
        report.missing = sorted(scenario_ids - seen.keys())
        report.extra = sorted(seen.keys() - scenario_ids)
    return report
