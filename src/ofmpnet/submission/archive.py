"""The archive the server takes: packing shards into it, and reading and checking one as the server would
(shard names, protos, metadata, scenario ids, grids)."""

from __future__ import annotations

import collections
import dataclasses
import lzma
import math
import os
import re
import tarfile
import zlib
from collections.abc import Iterator, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
from google.protobuf.message import DecodeError

from ofmpnet.atomic import atomic_path
from ofmpnet.errors import SubmissionError
from ofmpnet.protos import occupancy_flow_submission_pb2 as submission_pb2
from ofmpnet.submission.format import CHALLENGE_TASK, SHARD_PREFIX, decode_scenario, refuse_unknown_fields, shard_name
from ofmpnet.submission.metadata import metadata_problems
from ofmpnet.task import TaskConfig

_SHARD_NAME = re.compile(rf"{re.escape(SHARD_PREFIX)}-(\d{{5}})-of-(\d{{5}})")
_EXAMPLES = 5  # ids named per kind of problem in a check report
_MAX_SHARD_BYTES = 2**31 - 1  # protobuf's limit on a serialised message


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
        refuse_unknown_fields(submission, "it")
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
