"""The submission format: shard names, the parameter count's spelling, and the byte layout of a scene's
prediction (quantisation, zlib), as waymo-open-dataset's `occupancy_flow_submission.proto` defines them."""

from __future__ import annotations

import zlib
from collections.abc import Mapping

import numpy as np
from google.protobuf.message import Message
from google.protobuf.unknown_fields import UnknownFieldSet

from ofmpnet.errors import SubmissionError
from ofmpnet.metrics import PRED_KEYS
from ofmpnet.protos import occupancy_flow_submission_pb2 as submission_pb2
from ofmpnet.task import TaskConfig

CHALLENGE_TASK = TaskConfig()  # the grid and waypoints the server scores
SHARD_PREFIX = "occupancy_flow_submission.binproto"
# Prediction grid -> its field of the submission proto's Waypoint, and its stored dtype.
SUBMISSION_FIELDS = {
    "observed_occupancy": "observed_vehicles_occupancy",
    "occluded_occupancy": "occluded_vehicles_occupancy",
    "flow": "all_vehicles_flow",
}
_DTYPES = {"observed_occupancy": np.uint8, "occluded_occupancy": np.uint8, "flow": np.int8}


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
    refuse_unknown_fields(prediction, "the ScenarioPrediction")
    if len(prediction.waypoints) != task.num_waypoints:
        raise SubmissionError(f"{len(prediction.waypoints)} waypoints, expected {task.num_waypoints}")
    h, w = task.grid_height_cells, task.grid_width_cells
    quantized = {key: np.empty((task.num_waypoints, h, w, PRED_KEYS[key]), _DTYPES[key]) for key in _DTYPES}
    for k, waypoint in enumerate(prediction.waypoints):
        refuse_unknown_fields(waypoint, f"waypoint {k}")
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


def refuse_unknown_fields(message: Message, what: str) -> None:
    """Raises SubmissionError when `message` holds fields its type does not have: bytes damaged on the way
    (a flipped tag moves a field there), or another proto."""
    unknown = sorted({field.field_number for field in UnknownFieldSet(message)})
    if unknown:
        raise SubmissionError(f"{what} holds field number(s) {unknown}, which {message.DESCRIPTOR.name} has not: "
                              "damaged, or another proto")

