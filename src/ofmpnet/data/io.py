"""Reading and writing Scenes as TFRecord files of motion tf.Examples or Scenario protos."""

from __future__ import annotations

import glob
import logging
import os
from collections.abc import Callable, Iterable, Iterator

from google.protobuf import unknown_fields
from google.protobuf.message import DecodeError

from ofmpnet.data.errors import ErrorPolicy, OfmpnetDataError, RecordError
from ofmpnet.data.example import example_to_scene, scene_to_example
from ofmpnet.data.scenario import ConversionConfig, scenario_to_scene
from ofmpnet.data.scene import Scene, SceneError
from ofmpnet.data.tfrecord import Compression, OnError, TFRecordReader, TFRecordWriter
from ofmpnet.protos import example_pb2, scenario_pb2

logger = logging.getLogger(__name__)

PathSpec = str | os.PathLike | Iterable[str | os.PathLike]


def decode_record(payload: bytes) -> example_pb2.Example | scenario_pb2.Scenario:
    """Decodes a record as a tf.Example or a Scenario, telling them apart by content.

    A tf.Example is one field 1 holding a Features map; a Scenario's field 1 is its repeated double
    timestamps_seconds (fixed64 values, or one packed run) and it has fields 2-11 besides. Decoded as an
    Example, a Scenario keeps those as unknown fields and has an empty feature map (or, for packed
    timestamps, fails to decode). So: an Example with features and no unknown field is an Example;
    anything else is a Scenario if it decodes as one, and otherwise an Example if it had features.
    """
    try:
        example = example_pb2.Example.FromString(payload)
    except DecodeError:
        example = None
    has_features = example is not None and len(example.features.feature) > 0
    if has_features and not _has_unknown_fields(example):
        return example
    try:
        return scenario_pb2.Scenario.FromString(payload)
    except DecodeError:
        if has_features:
            return example
        raise SceneError("record is neither a tf.Example nor a Scenario proto (it decodes as neither)") from None


def _has_unknown_fields(example: example_pb2.Example) -> bool:
    return bool(len(unknown_fields.UnknownFieldSet(example)) or len(unknown_fields.UnknownFieldSet(example.features)))


def parse_scene(payload: bytes, config: ConversionConfig | None = None) -> Scene:
    """The validated Scene of one record, a motion tf.Example or a Scenario (converted with `config`)."""
    message = decode_record(payload)
    if isinstance(message, example_pb2.Example):
        return example_to_scene(message)
    return scenario_to_scene(message, config)


def expand_paths(paths: PathSpec) -> list[str]:
    """Files named by a path, a glob pattern, or a list of them; a name that matches nothing is an error."""
    specs = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    files: list[str] = []
    for spec in specs:
        spec = os.fspath(spec)
        if os.path.exists(spec) or not glob.has_magic(spec):
            if not os.path.isfile(spec):
                raise RecordError("no such file" if not os.path.exists(spec) else "not a file", path=spec)
            files.append(spec)
            continue
        matches = sorted(match for match in glob.glob(spec) if os.path.isfile(match))
        if not matches:
            raise RecordError("no file matches this pattern", path=spec)
        files.extend(matches)
    return files


class SceneReader:
    """Iterator over the Scenes of TFRecord files (see `read_scenes`); `skipped` counts skipped records."""

    def __init__(
        self,
        paths: PathSpec,
        *,
        on_error: OnError = "raise",
        config: ConversionConfig | None = None,
        compression: Compression = "auto",
    ):
        self._policy = ErrorPolicy(on_error, logger)
        self.files = expand_paths(paths)
        self._scenes = _iterate(self.files, compression, config, self._policy)

    @property
    def skipped(self) -> int:
        """Records skipped so far: unreadable ones and those that do not make a valid Scene."""
        return self._policy.skipped

    def __iter__(self) -> SceneReader:
        return self

    def __next__(self) -> Scene:
        return next(self._scenes)


def _iterate(
    files: list[str], compression: Compression, config: ConversionConfig | None, policy: ErrorPolicy
) -> Iterator[Scene]:
    for path in files:
        yield from (scene for _, scene in scenes_of_file(path, compression=compression, config=config, policy=policy))


def scenes_of_file(
    path: str,
    *,
    compression: Compression,
    config: ConversionConfig | None,
    policy: ErrorPolicy,
    wanted: Callable[[int], bool] | None = None,
) -> Iterator[tuple[int, Scene]]:
    """(record index, Scene) of each record of one TFRecord file, errors handed to `policy`; records whose
    index `wanted` rejects are framed (CRC-checked) but not parsed."""
    if os.path.getsize(path) == 0:
        # A valid TFRecord file of no records, but as a data shard almost surely a failed copy.
        policy.handle(RecordError("empty file (0 bytes, no records)", path=path), count=False)
        return
    with TFRecordReader(path, compression=compression, on_error=policy) as records:
        for record in records:
            if wanted is not None and not wanted(record.index):
                continue
            try:
                scene = parse_scene(record.data, config)
            except OfmpnetDataError as error:
                policy.handle(error.locate(path, record.index, record.offset))
                continue
            yield record.index, scene


def read_scenes(
    paths: PathSpec,
    *,
    on_error: OnError = "raise",
    config: ConversionConfig | None = None,
    compression: Compression = "auto",
) -> SceneReader:
    """Iterates over the Scenes in TFRecord files named by a path, a glob or a list of them.

    Each record may be a motion tf.Example or a Scenario proto (told apart per record; Scenarios are
    converted as Waymo's converter would, with `config`). Errors name the file, the record index and its
    byte offset. With on_error="skip", unreadable records and records that make no valid Scene are logged
    and counted in the reader's `skipped` instead. Files are opened one at a time, as iteration reaches them;
    a path that names no file fails at once, an empty (0-byte) file when reached.
    """
    return SceneReader(paths, on_error=on_error, config=config, compression=compression)


def write_scenes(path: str | os.PathLike, scenes: Iterable[Scene], *, compression: Compression = "auto") -> int:
    """Writes Scenes as motion tf.Examples into one TFRecord file, atomically (nothing is left at `path`
    if any scene fails); returns the number written. Compressed with GZIP for a .gz path by default."""
    if not isinstance(path, (str, os.PathLike)):  # write_scenes(scenes, path), the easy slip
        raise TypeError(f"write_scenes(path, scenes): the first argument is the file to write, got "
                        f"{type(path).__name__}")
    with TFRecordWriter(path, compression=compression) as writer:
        for index, scene in enumerate(scenes):
            try:
                payload = scene_to_example(scene).SerializeToString()
            except OfmpnetDataError as error:
                error.locate(path, index)
                raise
            writer.write(payload)
    return writer.count
