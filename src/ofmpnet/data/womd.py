"""What WOMD's records and folders mean, in one place for the data layer, the features and the simulator:
roadgraph sample type codes, traffic-light states, the splits and a download's folder layout (which
`ofmpnet simulate` writes too).
"""

from __future__ import annotations

import os
from pathlib import Path

# Roadgraph sample types (`roadgraph_samples/type` of the motion tf.Examples, map.proto's features): a
# polyline's type is its kind's offset plus its map.proto sub-type, for sub-types below the kind's count.
POLYLINE_TYPE_OFFSETS = {"lane": 0, "road_line": 5, "road_edge": 14}
POLYLINE_SUBTYPE_COUNTS = {"lane": 4, "road_line": 9, "road_edge": 3}
STOP_SIGN_TYPE, CROSSWALK_TYPE, SPEED_BUMP_TYPE, DRIVEWAY_TYPE = 17, 18, 19, 20

# Traffic-light states (TrafficSignalLaneState.State): unknown, arrow stop/caution/go, stop/caution/go,
# flashing stop/caution.
(LIGHT_UNKNOWN, ARROW_STOP, ARROW_CAUTION, ARROW_GO, STOP, CAUTION, GO, FLASHING_STOP,
 FLASHING_CAUTION) = range(9)

SPLITS = ("training", "validation", "testing")
CHALLENGE_SPLITS = ("validation", "testing")  # the splits the challenge lists scenario ids of
RECORD_FORMATS = ("tf_example", "scenario")


def split_folder(root: str | os.PathLike, split: str, fmt: str = "tf_example") -> Path:
    """The folder of a split's record files in a WOMD download: ROOT/tf_example/<split>/ (or scenario/)."""
    return Path(root) / fmt / split


def split_glob(root: str | os.PathLike, split: str, fmt: str = "tf_example") -> str:
    """The glob of a split's record files, e.g. ROOT/tf_example/validation/*."""
    return os.path.join(split_folder(root, split, fmt), "*")


def shard_name(split: str, fmt: str, shard: int, shards: int) -> str:
    """A record file's name as WOMD names it: validation_tfexample.tfrecord-00000-of-00150 (or, for
    Scenario protos, validation.tfrecord-...)."""
    stem = f"{split}_tfexample" if fmt == "tf_example" else split
    return f"{stem}.tfrecord-{shard:05d}-of-{shards:05d}"


def scenario_ids_path(root: str | os.PathLike, split: str) -> Path:
    """The challenge's list of a split's scenario ids: ROOT/occupancy_flow_challenge/<split>_scenario_ids.txt."""
    return Path(root) / "occupancy_flow_challenge" / f"{split}_scenario_ids.txt"
