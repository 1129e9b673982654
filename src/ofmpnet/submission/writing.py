"""`write_submission`: a model's predictions of every input file's scenes as one shard each, written
atomically, on one process or shared over torchrun's."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import torch.distributed as dist
from tqdm import tqdm

from ofmpnet.atomic import atomic_path
from ofmpnet.data.io import expand_paths
from ofmpnet.distributed import rank_and_world_size
from ofmpnet.errors import OfmpnetError, SubmissionError
from ofmpnet.inference import Loading, Predictor, no_scenes, predict_scenes, scene_bar
from ofmpnet.model_inputs import FeatureConfig
from ofmpnet.models.base import OccupancyFlowModel
from ofmpnet.protos import occupancy_flow_submission_pb2 as submission_pb2
from ofmpnet.submission.format import CHALLENGE_TASK, SHARD_PREFIX, encode_scenario, shard_name
from ofmpnet.task import TaskConfig

logger = logging.getLogger(__name__)

_Predictions = list[tuple[int, submission_pb2.ScenarioPrediction]]  # (record index in its file, prediction)


def write_submission(
    model: OccupancyFlowModel,
    data: str | os.PathLike | Iterable[str | os.PathLike],
    out: str | os.PathLike,
    metadata: submission_pb2.ChallengeSubmission,
    *,
    scenario_ids: frozenset[str] | None = None,
    batch_size: int = 4,
    num_workers: int = 0,
    allow_any_task: bool = False,
    precision: str = "fp32",
    progress: bool = False,
    build_on: str = "auto",
) -> dict[str, Any]:
    """Writes OUT/`shard_name(i, K)` for the i-th of the K sorted input files (paths or globs): `metadata`
    plus the model's predictions of its scenes (only those in `scenario_ids` when given), in the file's
    record order. Each shard is written atomically, so an error leaves complete shards only. Returns a
    summary: shards, scenarios, requested ids not found (counted, and logged; `check_submission` judges
    the result).

    Under torchrun (torch.distributed initialised), every rank predicts its share of each file's scenes
    (`SceneShards`' split) and the first gathers them, file by file, and writes the shards one process
    would write; every rank returns the same summary and raises the same errors."""
    _check_task(model.feature_config.task, allow_any_task)
    loading = Loading(batch_size, num_workers, build_on)
    files = sorted(set(expand_paths(data)))
    predictor = Predictor(model, precision)
    out = Path(out)
    names = [shard_name(i, len(files)) for i in range(len(files))]
    _refuse_stale_shards(out, names)
    first = rank_and_world_size()[0] == 0  # the rank that writes the shards and says what is missing
    found: set[str] = set()
    written = 0
    with scene_bar("predict", scenario_ids, progress=progress) as bar:
        for path, name in zip(files, names):
            predictions, ids = _predict_file_on_every_rank(predictor, path, model.feature_config, scenario_ids,
                                                           loading, bar)
            found.update(ids)
            written += len(ids)
            if first:
                _write_shard(out / name, metadata, predictions)
    if not written:  # shards with no scenario would only be rejected by the server
        if first:
            for name in names:
                (out / name).unlink(missing_ok=True)
        raise no_scenes(files, scenario_ids, "submit")
    missing = len(scenario_ids - found) if scenario_ids else 0
    if missing and first:
        logger.warning("%d of the %d requested scenario ids are not in the data", missing, len(scenario_ids))
    return {"shards": len(files), "scenarios": written, "missing": missing, "out": str(out)}


def _check_task(task: TaskConfig, allow_any_task: bool) -> None:
    """Refuses a model of another task than the challenge's, unless `allow_any_task`."""
    if task != CHALLENGE_TASK and not allow_any_task:
        differ = ", ".join(f"{name}={getattr(task, name)} (challenge: {getattr(CHALLENGE_TASK, name)})"
                           for name in task.differing_fields(CHALLENGE_TASK))
        raise SubmissionError(f"the model predicts for another task than the challenge's: {differ}; the server "
                              "scores only the challenge's grid (allow_any_task / --allow-any-task writes it anyway)")


def _refuse_stale_shards(out: Path, names: Sequence[str]) -> None:
    """Refuses an `out` that holds another submission's shards; the first rank, which writes the shards,
    decides on every rank."""
    rank, world_size = rank_and_world_size()
    stale = [_stale_shards(out, names) if rank == 0 else None]
    if world_size > 1:
        dist.broadcast_object_list(stale, src=0)
    if stale[0]:
        raise SubmissionError(f"{out} holds shards of another submission ({stale[0][0]}, ...): use an empty folder")


def _predict_file_on_every_rank(predictor: Predictor, path: str, features: FeatureConfig,
                                scenario_ids: frozenset[str] | None, loading: Loading,
                                bar: tqdm) -> tuple[_Predictions, list[str]]:
    """One file's predictions (all ranks' on the first, none on the others) and, on every rank, all their
    scenario ids; an error of any rank is raised on every rank."""
    failure: OfmpnetError | None = None
    predictions: _Predictions = []
    try:
        predictions = _predict_file(predictor, path, features, scenario_ids, loading, bar)
    except OfmpnetError as error:  # raised below, on every rank
        failure = error
    ids = [prediction.scenario_id for _, prediction in predictions]
    if rank_and_world_size()[1] > 1:
        own = len(ids)
        predictions, ids, failure = _merge_ranks(predictions, failure)
        bar.update(len(ids) - own)
    if failure is not None:
        raise failure
    return predictions, ids


def _write_shard(path: Path, metadata: submission_pb2.ChallengeSubmission, predictions: _Predictions) -> None:
    """One shard, atomically: `metadata` and the predictions in their record order."""
    submission = submission_pb2.ChallengeSubmission()
    submission.CopyFrom(metadata)
    ordered = sorted(predictions, key=lambda item: item[0])  # the ranks' shares back in record order
    submission.scenario_predictions.extend(prediction for _, prediction in ordered)
    with atomic_path(path) as temp:
        temp.write_bytes(submission.SerializeToString())


def _stale_shards(out: Path, names: Sequence[str]) -> list[str]:
    """The shard files in `out` that are not among `names`: another submission's."""
    return sorted(path.name for path in out.glob(f"{SHARD_PREFIX}*") if path.name not in names) if out.is_dir() else []


def _predict_file(predictor: Predictor, path: str, features: FeatureConfig, scenario_ids: frozenset[str] | None,
                  loading: Loading, bar: tqdm) -> _Predictions:
    """This rank's share of the (selected) scenes of one file, predicted and encoded, with their record
    indices."""
    predictions: _Predictions = []
    for batch, (predicted,) in predict_scenes([predictor], path, features, scenario_ids=scenario_ids,
                                              loading=loading, with_targets=False, tagged=True, bar=bar):
        grids = {key: value.cpu().numpy() for key, value in predicted.items()}
        for j, scenario_id in enumerate(batch.scenario_ids):
            predictions.append((int(batch.records[j, 1]),
                                encode_scenario(scenario_id, {key: value[j] for key, value in grids.items()})))
    return predictions


def _merge_ranks(predictions: _Predictions, failure: OfmpnetError | None,
                 ) -> tuple[_Predictions, list[str], OfmpnetError | None]:
    """One file's predictions of every rank, on the first (the others keep none); and, on every rank, the
    scenario ids of them all and the error of the first rank that failed, if any (then nothing is gathered)."""
    rank, world_size = rank_and_world_size()
    statuses: list[tuple[OfmpnetError | None, list[str]] | None] = [None] * world_size
    dist.all_gather_object(statuses, (failure, [prediction.scenario_id for _, prediction in predictions]))
    ids = [scenario_id for _, share in statuses for scenario_id in share]
    failure = next((error for error, _ in statuses if error is not None), None)
    if failure is not None:
        return [], ids, failure
    shares: list[_Predictions | None] | None = [None] * world_size if rank == 0 else None
    dist.gather_object(predictions, shares, dst=0)
    return ([item for share in shares for item in share] if shares is not None else []), ids, None

