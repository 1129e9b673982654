"""ofmpnet.data.womd against Waymo's own definitions: the light states are map.proto's TrafficSignalLaneState
codes, the polyline sub-type counts its enums', and the folder layout that of a WOMD download."""

from __future__ import annotations

from pathlib import Path

from ofmpnet.data import womd
from ofmpnet.protos import map_pb2


def test_the_light_states_are_map_protos():
    states = dict(map_pb2.TrafficSignalLaneState.State.items())
    for name in ("UNKNOWN", "ARROW_STOP", "ARROW_CAUTION", "ARROW_GO", "STOP", "CAUTION", "GO", "FLASHING_STOP",
                 "FLASHING_CAUTION"):
        ours = getattr(womd, "LIGHT_UNKNOWN" if name == "UNKNOWN" else name)
        assert ours == states[f"LANE_STATE_{name}"], name


def test_the_polyline_subtypes_are_map_protos_and_their_codes_do_not_overlap():
    counts = {"lane": len(map_pb2.LaneCenter.LaneType.items()), "road_line": len(map_pb2.RoadLine.RoadLineType.items()),
              "road_edge": len(map_pb2.RoadEdge.RoadEdgeType.items())}
    assert womd.POLYLINE_SUBTYPE_COUNTS == counts
    codes = [womd.POLYLINE_TYPE_OFFSETS[kind] + sub for kind, count in counts.items() for sub in range(count)]
    codes += [womd.STOP_SIGN_TYPE, womd.CROSSWALK_TYPE, womd.SPEED_BUMP_TYPE, womd.DRIVEWAY_TYPE]
    assert len(codes) == len(set(codes)) and sorted(codes) == [c for c in range(21) if c != 4]  # 4: no type


def test_the_folder_layout_is_a_downloads():
    assert womd.split_glob("/d", "validation") == "/d/tf_example/validation/*"
    assert womd.split_folder("/d", "training", "scenario") == Path("/d/scenario/training")
    assert womd.shard_name("validation", "tf_example", 3, 150) == "validation_tfexample.tfrecord-00003-of-00150"
    assert womd.shard_name("testing", "scenario", 0, 1) == "testing.tfrecord-00000-of-00001"
    assert womd.scenario_ids_path("/d", "testing") == Path("/d/occupancy_flow_challenge/testing_scenario_ids.txt")
