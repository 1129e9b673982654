"""The data layer: WOMD records (TFRecord files of motion tf.Examples or Scenario protos) <-> `Scene`, and
`SceneShards`, the Scenes of record files split over DataLoader workers and DDP ranks."""

from ofmpnet.data.errors import OfmpnetDataError, RecordError
from ofmpnet.data.example import example_to_scene, parse_example, scene_to_example
from ofmpnet.data.io import SceneReader, decode_record, parse_scene, read_scenes, write_scenes
from ofmpnet.data.scenario import ConversionConfig, parse_scenario, scenario_to_scene
from ofmpnet.data.scene import Scene, SceneError
from ofmpnet.data.shards import SceneShards, Tagged
from ofmpnet.data.tfrecord import Record, TFRecordReader, TFRecordWriter, write_records

__all__ = [
    "ConversionConfig", "OfmpnetDataError", "Record", "RecordError", "Scene", "SceneError", "SceneReader",
    "SceneShards", "TFRecordReader", "TFRecordWriter", "Tagged", "decode_record", "example_to_scene", "parse_example",
    "parse_scenario", "parse_scene", "read_scenes", "scenario_to_scene", "scene_to_example", "write_records",
    "write_scenes",
]
