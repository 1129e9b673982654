"""A submission's metadata: who submits which method, with which data, from YAML or a mapping, checked."""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from typing import Any

import yaml
from google.protobuf.descriptor import FieldDescriptor

from ofmpnet import configs
from ofmpnet.errors import ConfigError, SubmissionError
from ofmpnet.protos import occupancy_flow_submission_pb2 as submission_pb2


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

