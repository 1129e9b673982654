"""Fuzzing `ofmpnet submit --check`'s inputs: a small valid submission (2 shards of 3 scenarios on an 8 x 6
grid) as a gzip, bzip2, xz or plain tar, or a shard folder, damaged in its bytes (cut, flipped, replaced,
emptied), in its members (dropped, doubled, renamed, joined by foreign files, folders, links and special
files, a shard's bytes damaged) or in its shards' protos (scenario ids, waypoints, grids and metadata).

`check_submission` returns a report whose every problem names the archive or the shard at fault (and a
malformed scenario's, its shard), `read_submission` finite grids or a SubmissionError naming the archive;
an input that checks OK decodes, and one damaged in its bytes that checks OK decodes to the undamaged grids.
Anything else (another exception, a hang, a silent change) fails. `pytest -s` prints how the cases ended."""

from __future__ import annotations

import bz2
import dataclasses
import gzip
import json
import lzma
import tarfile
import tempfile
import zlib
from pathlib import Path

import numpy as np
import pytest
import yaml
from fuzzing import FuzzOutcomes, byte_flips
from hypothesis import given, settings
from hypothesis import strategies as st

from ofmpnet import submission
from ofmpnet.configs import ROOT as BUILTIN_CONFIGS
from ofmpnet.errors import SubmissionError
from ofmpnet.protos import occupancy_flow_submission_pb2 as submission_pb2
from ofmpnet.submission import (
    METADATA_FIELDS,
    build_metadata,
    check_submission,
    decode_scenario,
    encode_scenario,
    read_submission,
    shard_name,
)
from ofmpnet.task import TaskConfig

pytestmark = pytest.mark.usefixtures("one_thread")

TASK = TaskConfig(grid_height_cells=8, grid_width_cells=6, sdc_y_in_grid=4, sdc_x_in_grid=3)
IDS = [f"scenario-{i}" for i in range(6)]  # of one length, so that a byte edit can swap one for another
NAMES = [shard_name(0, 2), shard_name(1, 2)]
CONTAINERS = ("gzip", "gzip", "plain", "bzip2", "xz")  # gzip, what the server takes, twice as often
NOT_GZIP = "not gzip-compressed"  # the one problem of a valid submission packed otherwise


class Payload(bytes):
    def __repr__(self) -> str:
        return f"Payload({len(self)} bytes)"


class Base:
    """The undamaged submission: each shard's bytes, and the grids it decodes to (a plain class: hypothesis
    would print a dataclass' fields)."""

    def __init__(self, shards: dict[str, bytes], decoded: dict[str, dict[str, np.ndarray]]) -> None:
        self.shards, self.decoded = shards, decoded

    def __repr__(self) -> str:
        return "Base()"

    def proto(self, name: str) -> submission_pb2.ChallengeSubmission:
        return submission_pb2.ChallengeSubmission.FromString(self.shards[name])


def example_grids(index: int) -> dict[str, np.ndarray]:
    """Noise for even indices (long zlib streams), a few occupied cells and small flows for odd ones."""
    rng = np.random.default_rng(index)
    shape = (TASK.num_waypoints, TASK.grid_height_cells, TASK.grid_width_cells)
    if index % 2 == 0:
        return {"observed_occupancy": rng.uniform(size=(*shape, 1)),
                "occluded_occupancy": rng.uniform(size=(*shape, 1)), "flow": rng.uniform(-150, 150, size=(*shape, 2))}
    occupied = (rng.uniform(size=(*shape, 1)) > 0.9).astype(np.float32)
    return {"observed_occupancy": occupied, "occluded_occupancy": occupied[::-1].copy(),
            "flow": np.round(rng.normal(0, 2, size=(*shape, 2)))}


@pytest.fixture(scope="module")
def base() -> Base:
    values = yaml.safe_load((BUILTIN_CONFIGS / "submission.example.yaml").read_text())
    shards = {}
    for index, name in enumerate(NAMES):
        shard = build_metadata(values | {"num_model_parameters": "1K"})
        shard.scenario_predictions.extend(encode_scenario(IDS[i], example_grids(i))
                                          for i in range(3 * index, 3 * index + 3))
        shards[name] = shard.SerializeToString()
    decoded = {prediction.scenario_id: decode_scenario(prediction, TASK) for payload in shards.values()
               for prediction in submission_pb2.ChallengeSubmission.FromString(payload).scenario_predictions}
    return Base(shards, decoded)


# Packing.

Member = tuple[str, bytes] | tuple[str, bytes, int] | tarfile.TarInfo


def tar_bytes(members: list[Member]) -> bytes:
    """A plain tar, block by block, of (name, bytes) files, (name, bytes, n) files whose header declares n
    more bytes than they have (so that reading runs into the next header, or past the end), and bare
    TarInfos (folders, links, special files)."""
    out = bytearray()
    for member in members:
        info, payload = member, b""
        if not isinstance(member, tarfile.TarInfo):
            info, payload = tarfile.TarInfo(member[0]), member[1]
            info.size, info.mode = len(payload) + (member[2] if len(member) == 3 else 0), 0o644
        out += info.tobuf(tarfile.GNU_FORMAT, "utf-8", "surrogateescape") + payload
        out += bytes(-len(out) % tarfile.BLOCKSIZE)
    return bytes(out + bytes(2 * tarfile.BLOCKSIZE))


def compress(tar: bytes, container: str) -> Payload:
    packers = {"gzip": lambda: gzip.compress(tar, mtime=0), "plain": lambda: tar, "bzip2": lambda: bz2.compress(tar),
               "xz": lambda: lzma.compress(tar)}
    return Payload(packers[container]())


def special(name: str, kind: bytes, linkname: str = "") -> tarfile.TarInfo:
    info = tarfile.TarInfo(name)
    info.type, info.linkname = kind, linkname
    return info


# Judging.

def member_names(path: Path) -> list[str]:
    """The names `check_submission` sees, up to where the archive breaks."""
    names = []
    try:
        for name, _ in submission.archive._members(path):
            names.append(name)
    except SubmissionError:
        pass
    return names


def names_its_file(problem: str, path: Path, names: list[str]) -> bool:
    """A problem names the archive, or starts with the member it is about, or (for the set of shards as a
    whole) names the shards missing or at odds, or says there are none."""
    return (problem.startswith(f"{path}: ") or any(problem.startswith(f"{name}: ") for name in names)
            or problem.startswith("no submission shards") or " shards missing: " in problem
            or problem.startswith("shards of different totals: "))


def check_and_read(path: Path, base: Base, outcomes: FuzzOutcomes, test: str, *, same_as_base: bool) -> bool:
    """Checks and reads `path` against the base's ids; asserts the contract of the module's docstring (with
    `same_as_base`: an input that checks OK decodes to the base's grids) and counts how the case ended.
    Returns whether it checked OK, but for not being gzip-compressed."""
    report = check_submission(path, frozenset(IDS), TASK)
    json.dumps(report.to_dict())  # what `submit --check` prints
    names = member_names(path)
    for problem in report.problems:
        assert names_its_file(problem, path, names), f"names no file: {problem!r} (members {names})"
    for scenario_id, reason in report.malformed.items():
        assert any(reason.endswith(f"(in {name})") for name in names), f"{scenario_id}: names no shard: {reason!r}"
    passed = dataclasses.replace(report, problems=[p for p in report.problems if NOT_GZIP not in p]).ok
    try:
        decoded = read_submission(path, TASK)
    except SubmissionError as error:
        assert str(error).startswith(f"{path}: "), f"names not the archive: {error}"
        assert not passed, f"checked OK but not read: {error}"
        outcomes.count(test, "problems named and read refused")
        return passed
    assert not (report.malformed or report.duplicate), report.to_dict()
    for scenario_id, grids in decoded.items():
        for key, value in grids.items():
            assert np.isfinite(value).all(), (scenario_id, key)
    if passed:
        assert sorted(decoded) == IDS
    if passed and same_as_base:  # damage that every check let through must not have changed a value
        for scenario_id, grids in base.decoded.items():
            for key, value in grids.items():
                assert np.array_equal(decoded[scenario_id][key], value), (scenario_id, key)
    outcomes.count(test, "checked OK and decoded" if passed else "problems named and decoded")
    return passed



def write_folder(folder: Path, shards: dict[str, bytes]) -> Path:
    folder.mkdir()
    for name, payload in shards.items():
        (folder / name).write_bytes(payload)
    return folder


# Bytes.

def damaged_bytes(payload: bytes, empties: list[bytes]) -> st.SearchStrategy[bytes]:
    """`payload` bit-flipped (1-4 bytes), cut, spliced into, or replaced by random bytes or one of `empties`."""
    size = len(payload)
    if not size:
        return st.one_of(st.binary(max_size=64), st.sampled_from(empties)).map(Payload)

    return st.one_of(byte_flips(payload), st.integers(0, size - 1).map(lambda n: payload[:n]),
                     st.tuples(st.integers(0, size), st.binary(min_size=1, max_size=16)).map(
                         lambda t: payload[: t[0]] + t[1] + payload[t[0]:]),
                     st.binary(max_size=64), st.sampled_from(empties)).map(Payload)


EMPTY_ARCHIVES = [b"", tar_bytes([]), gzip.compress(b"", mtime=0), gzip.compress(tar_bytes([]), mtime=0),
                  bz2.compress(b""), lzma.compress(tar_bytes([]))]


def test_the_undamaged_submission_checks_ok(base, fuzz_outcomes, tmp_path):
    """The base case of every test below checks OK and decodes to its grids, in each container."""
    for container in sorted(set(CONTAINERS)):
        path = tmp_path / f"submission.{container}"
        path.write_bytes(compress(tar_bytes(list(base.shards.items())), container))
        assert check_and_read(path, base, fuzz_outcomes, "base", same_as_base=True)
        problems = check_submission(path, frozenset(IDS), TASK).problems
        not_gzip = [f"{path}: {NOT_GZIP}; the server takes a gzip tar (tar czf)"]
        assert problems == ([] if container == "gzip" else not_gzip)
    check_and_read(write_folder(tmp_path / "shards", base.shards), base, fuzz_outcomes, "base", same_as_base=True)
    assert fuzz_outcomes["base"] == {"checked OK and decoded": len(set(CONTAINERS)) + 1}


@settings(max_examples=100)
@given(data=st.data())
def test_archives_damaged_in_their_bytes(base, fuzz_outcomes, data):
    container = data.draw(st.sampled_from(CONTAINERS))
    payload = data.draw(damaged_bytes(compress(tar_bytes(list(base.shards.items())), container), EMPTY_ARCHIVES))
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "submission.tar.gz"
        path.write_bytes(payload)
        passed = check_and_read(path, base, fuzz_outcomes, "archive bytes", same_as_base=True)
        if passed and container != "plain":  # behind a checksum nothing may change: the shards are the base's
            assert dict(submission.archive._members(path)) == base.shards


@settings(max_examples=80)
@given(data=st.data())
def test_shards_damaged_in_their_bytes(base, fuzz_outcomes, data):
    name = data.draw(st.sampled_from(NAMES))
    shards = dict(base.shards)
    shards[name] = data.draw(damaged_bytes(shards[name], [b"", b"\x00" * 16, b"\n"]))
    in_archive = data.draw(st.booleans())
    with tempfile.TemporaryDirectory() as folder:
        if in_archive:  # intact tar headers and gzip: the shard's parser sees the damage
            path = Path(folder) / "submission.tar.gz"
            path.write_bytes(compress(tar_bytes(list(shards.items())), "gzip"))
        else:
            path = write_folder(Path(folder) / "shards", shards)
        check_and_read(path, base, fuzz_outcomes, "shard bytes", same_as_base=True)


# The archive's members.

def edit_members(members: list[Member], base: Base, data: st.DataObject) -> None:
    """One edit of an archive's member list: a member dropped, doubled, renamed, moved, or its bytes damaged;
    a foreign file, folder, link or special file added; a member declaring more bytes than it has."""
    edit = data.draw(st.sampled_from(["move", "drop", "double", "rename", "foreign", "folder", "link", "special",
                                      "bytes", "size"]))
    index = data.draw(st.integers(0, len(members) - 1)) if members else None
    if index is None or edit == "foreign":
        name = data.draw(st.sampled_from(["README", "metadata.yaml", NAMES[0], shard_name(2, 3), ".hidden"]))
        members.append((name, data.draw(st.sampled_from([b"hello\n", b"", b"\x00" * 600, base.shards[NAMES[1]]]))))
    elif edit == "move":
        members.insert(0, members.pop(index))
    elif edit == "drop":
        del members[index]
    elif edit == "double":
        members.insert(index, members[index])
    elif edit == "rename":
        name, payload = members[index][:2] if isinstance(members[index], tuple) else (members[index].name, b"")
        renamed = data.draw(st.sampled_from([f"./{name}", f"testing/{name}", f"/{name}", f"{name}.bak", name.upper(),
                                             shard_name(5, 2), shard_name(1, 3), "", "a/../" + name, name + "\udcff"]))
        members[index] = (renamed, payload)
    elif edit == "folder":
        members.insert(index, special(data.draw(st.sampled_from([".", "testing", NAMES[0]])), tarfile.DIRTYPE))
    elif edit == "link":
        kind = data.draw(st.sampled_from([tarfile.SYMTYPE, tarfile.LNKTYPE]))
        name = data.draw(st.sampled_from(["link", NAMES[0], NAMES[1]]))
        members.insert(index, special(name, kind, data.draw(st.sampled_from(NAMES + ["/etc/passwd", "missing"]))))
    elif edit == "special":
        kind = data.draw(st.sampled_from([tarfile.FIFOTYPE, tarfile.CHRTYPE, tarfile.BLKTYPE]))
        members.insert(index, special(data.draw(st.sampled_from(["fifo", NAMES[0]])), kind))
    elif edit == "bytes" and isinstance(members[index], tuple):
        members[index] = (members[index][0], data.draw(damaged_bytes(members[index][1], [b""])))
    elif edit == "size" and isinstance(members[index], tuple):
        members[index] = (*members[index][:2], data.draw(st.sampled_from([2**40, 2**31, 10**6, 1])))


@settings(max_examples=100)
@given(data=st.data())
def test_archives_with_members_edited(base, fuzz_outcomes, data):
    members = list(base.shards.items())
    for _ in range(data.draw(st.integers(1, 3))):
        edit_members(members, base, data)
    container = data.draw(st.sampled_from(CONTAINERS))
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "submission.tar.gz"
        path.write_bytes(compress(tar_bytes(members), container))
        check_and_read(path, base, fuzz_outcomes, "archive members", same_as_base=True)


# The shards' protos.

ODD_TEXT = ["", " ", "\n", "x" * 100_000, "\x00", "scenario-0\n", "é"]
ODD_PARAMETER_COUNTS = ["", "13.2M", "-1K", "1e6", "M", "200", "9" * 1000 + "T", "13M\n", "\u0661\u0662M", "0K"]
ODD_GRIDS = {
    "missing": None, "empty": b"", "not zlib": b"\x00not zlib at all",
    "one byte short": zlib.compress(bytes(47)), "one byte long": zlib.compress(bytes(49)),
    "float32": zlib.compress(np.zeros(48, np.float32).tobytes()),
    "int16": zlib.compress(np.zeros(48, np.int16).tobytes()),
    "truncated": zlib.compress(bytes(48))[:-3], "trailing bytes": zlib.compress(bytes(48)) + b"\x00",
    "bomb": zlib.compress(bytes(10**7)), "raw deflate": zlib.compress(bytes(48))[2:-4],
}


def edit_shard(shard: submission_pb2.ChallengeSubmission, other: submission_pb2.ChallengeSubmission,
               data: st.DataObject) -> None:
    """One edit of a shard's proto: a scenario id, the waypoints, a grid, a metadata field, unknown fields."""
    edit = data.draw(st.sampled_from(["id", "waypoints", "grid", "metadata", "flag", "scenarios", "unknown"]))
    predictions = shard.scenario_predictions
    prediction = predictions[data.draw(st.integers(0, len(predictions) - 1))] if predictions else None
    if edit == "id" and prediction is not None:
        how = data.draw(st.sampled_from(["clear", "odd", "duplicate", "other shard's"]))
        if how == "clear":
            prediction.ClearField("scenario_id")
        elif how == "odd":
            prediction.scenario_id = data.draw(st.sampled_from(ODD_TEXT))
        else:
            source = predictions if how == "duplicate" or not other.scenario_predictions else other.scenario_predictions
            prediction.scenario_id = source[0].scenario_id
    elif edit == "waypoints" and prediction is not None:
        how = data.draw(st.sampled_from(["drop", "add", "clear", "many", "empty waypoint"]))
        waypoints = prediction.waypoints
        if how == "drop" and waypoints:
            del waypoints[data.draw(st.integers(0, len(waypoints) - 1))]
        elif how == "add" and waypoints:
            waypoints.add().CopyFrom(waypoints[0])
        elif how == "clear":
            prediction.ClearField("waypoints")
        elif how == "many":
            for _ in range(1000):
                waypoints.add()
        else:
            waypoints.add()
            del waypoints[0]
    elif edit == "grid" and prediction is not None and prediction.waypoints:
        waypoint = prediction.waypoints[data.draw(st.integers(0, len(prediction.waypoints) - 1))]
        field = data.draw(st.sampled_from(sorted(submission.SUBMISSION_FIELDS.values())))
        value = ODD_GRIDS[data.draw(st.sampled_from(sorted(ODD_GRIDS)))]
        if value is None:
            waypoint.ClearField(field)
        else:
            setattr(waypoint, field, value)
    elif edit == "metadata":
        name = data.draw(st.sampled_from(sorted(METADATA_FIELDS)))
        kind, repeated = METADATA_FIELDS[name]
        if kind is bool or data.draw(st.booleans()):
            shard.ClearField(name)
        elif name == "num_model_parameters":
            shard.num_model_parameters = data.draw(st.sampled_from(ODD_PARAMETER_COUNTS))
        elif repeated:
            getattr(shard, name)[:] = data.draw(st.lists(st.sampled_from(ODD_TEXT), max_size=3))
        else:
            setattr(shard, name, data.draw(st.sampled_from(ODD_TEXT)))
    elif edit == "flag":
        name = data.draw(st.sampled_from([name for name, (kind, _) in METADATA_FIELDS.items() if kind is bool]))
        setattr(shard, name, not getattr(shard, name))
    elif edit == "scenarios":
        how = data.draw(st.sampled_from(["clear", "reverse", "other shard's"]))
        if how == "clear":
            shard.ClearField("scenario_predictions")
        elif how == "reverse":
            predictions.reverse()
        else:
            predictions.extend(other.scenario_predictions)
    elif edit == "unknown":
        target = data.draw(st.sampled_from(["shard", "scenario", "waypoint"]))
        field = data.draw(st.sampled_from([b"\x68\x05", b"\x18\x01", b"\x22\x02ab", b"\xf8\x07\x01"]))  # varint, bytes
        if target == "shard" or prediction is None:
            shard.MergeFromString(field)
        elif target == "scenario" or not prediction.waypoints:
            prediction.MergeFromString(field)
        else:
            prediction.waypoints[0].MergeFromString(field)


NOT_UTF8 = [None, b"me@example.com", b"scenario-", b"OFMPNet-SwinT", b"Author One", b"1K"]  # None: no such edit


@settings(max_examples=100)
@given(data=st.data())
def test_shards_with_their_protos_edited(base, fuzz_outcomes, data):
    shards = {name: base.proto(name) for name in NAMES}
    for _ in range(data.draw(st.integers(1, 3))):
        name = data.draw(st.sampled_from(NAMES))
        edit_shard(shards[name], shards[NAMES[1 - NAMES.index(name)]], data)
    payloads = {name: shards[name].SerializeToString() for name in NAMES}
    text, name = data.draw(st.sampled_from(NOT_UTF8)), data.draw(st.sampled_from(NAMES))
    if text is not None:  # in the bytes, as no proto setter writes it: text that is not UTF-8
        payloads[name] = payloads[name].replace(text, text[:-1] + b"\xff", 1)
    in_archive = data.draw(st.booleans())
    with tempfile.TemporaryDirectory() as folder:
        if in_archive:
            path = Path(folder) / "submission.tar.gz"
            path.write_bytes(compress(tar_bytes(list(payloads.items())), "gzip"))
        else:
            path = write_folder(Path(folder) / "shards", payloads)
        check_and_read(path, base, fuzz_outcomes, "shard protos", same_as_base=False)
