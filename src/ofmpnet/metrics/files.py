"""Metrics in files: ground truth from `build_grids` output, and the metrics of a prediction npz against a
truth npz (`ofmpnet metrics`), every member checked before it is read."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from ofmpnet.errors import MetricsError
from ofmpnet.grids import waypoint_key
from ofmpnet.metrics.definitions import compute_metrics
from ofmpnet.metrics.inputs import PRED_KEYS, TRUE_KEYS, GridMapping
from ofmpnet.task import TaskConfig


def truth_from_grids(grids: GridMapping) -> dict[str, np.ndarray | torch.Tensor]:
    """`compute_metrics`' truth from `grids.build_grids` output (or a golden grid npz): the
    `waypoint/vehicles/*` grids under the short keys of `TRUE_KEYS`. (A `samples.Targets` gives the same
    with `truth_grids()`.)"""
    missing = [waypoint_key(key) for key in TRUE_KEYS if waypoint_key(key) not in grids]
    if missing:
        raise MetricsError(f"the grids lack {missing}: build them with keys including these (grids.ALL_KEYS does)")
    return {key: grids[waypoint_key(key)] for key in TRUE_KEYS}


def metrics_of_files(
    truth_path: str | os.PathLike, pred_path: str | os.PathLike, config: TaskConfig | str | os.PathLike
) -> dict[str, float | int]:
    """The metrics of a prediction npz against a truth npz, as a JSON-ready dict (`ofmpnet metrics`).

    TRUTH holds `waypoint/vehicles/{observed_occupancy,occluded_occupancy,flow,flow_origin_occupancy}`
    (the golden grid layout), PRED holds `observed_occupancy`, `occluded_occupancy` and `flow`; with
    or without the batch axis. `config` is a TaskConfig or the path of one (textproto or YAML).
    """
    if not isinstance(config, TaskConfig):
        config = TaskConfig.load(config)
    true = _read_npz(truth_path, {waypoint_key(key): key for key in TRUE_KEYS})
    pred = _read_npz(pred_path, {key: key for key in PRED_KEYS})
    try:
        return compute_metrics(true, pred, config)
    except MetricsError as error:  # it names the array as true[...] or pred[...]: name the files too
        raise MetricsError(f"{truth_path} (true) against {pred_path} (pred): {error}") from error


def _read_npz(path: str | os.PathLike, keys: dict[str, str]) -> dict[str, np.ndarray]:
    """The arrays stored in `path` under the keys of `keys`, named by its values; every member is checked
    against its CRC-32 first (numpy does not always: a flip in a header can make it read less than the whole
    member, and a flip in the data would give other values)."""
    try:
        loaded = np.load(Path(path))
    except Exception as error:  # numpy reports a damaged file through many exception types
        raise MetricsError(f"{path}: not a readable npz file: {error}") from error
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise MetricsError(f"{path}: not an npz file")
    with loaded as arrays:
        missing = [key for key in keys if key not in arrays.files]
        if missing:
            found = ", ".join(arrays.files[:6]) or "none"
            raise MetricsError(f"{path}: missing array(s) {missing} (it holds {found}; a truth file holds "
                               f"`ofmpnet grids`' {waypoint_key('*')} keys, a prediction file the short keys)")
        try:
            damaged = arrays.zip.testzip()
        except Exception as error:  # zipfile and zlib report damage through several exception types
            raise MetricsError(f"{path}: not a readable npz file: {error}") from error
        if damaged is not None:
            raise MetricsError(f"{path}: its member {damaged!r} fails its CRC check (a damaged copy?)")
        read = {}
        for key, name in keys.items():
            try:
                read[name] = arrays[key]
            except Exception as error:  # numpy's header parser, too, fails in many ways
                raise MetricsError(f"{path}: array {key!r} cannot be read: {error}") from error
        return read


