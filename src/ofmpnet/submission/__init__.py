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

The modules: `format` (shard names, the byte layout of a scene, quantisation), `metadata` (who submits
what), `writing` (`write_submission`, one process or torchrun's) and `archive` (packing, reading and
checking the archive).
"""

from ofmpnet.submission.archive import SubmissionReport, check_submission, pack_submission, read_submission
from ofmpnet.submission.format import (
    CHALLENGE_TASK,
    SHARD_PREFIX,
    SUBMISSION_FIELDS,
    decode_scenario,
    dequantize,
    encode_scenario,
    format_parameter_count,
    quantize,
    shard_name,
)
from ofmpnet.submission.metadata import (
    METADATA_FIELDS,
    REQUIRED_METADATA,
    build_metadata,
    metadata_problems,
    read_metadata_file,
)
from ofmpnet.submission.writing import write_submission

__all__ = [
    "CHALLENGE_TASK", "METADATA_FIELDS", "REQUIRED_METADATA", "SHARD_PREFIX", "SUBMISSION_FIELDS", "SubmissionReport",
    "build_metadata", "check_submission", "decode_scenario", "dequantize", "encode_scenario", "format_parameter_count",
    "metadata_problems", "pack_submission", "quantize", "read_metadata_file", "read_submission", "shard_name",
    "write_submission",
]
