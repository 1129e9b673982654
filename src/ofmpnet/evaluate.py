"""The seven Waymo occupancy-flow metrics (and any registered in `metrics.METRICS`) of trained models and
baselines over a data set (`ofmpnet evaluate`), overall and per waypoint, as one table with a row per model
(shaped like the paper's: observed AUC and soft IoU, occluded AUC and soft IoU, EPE, flow-grounded AUC and
soft IoU, then one's own).

Protocol: the challenge's. Every scene is scored alone and each metric is averaged over the scenes
(`MetricsAccumulator`'s default). A per-waypoint value is the mean over the scenes in which that
waypoint counts for the metric, as `compute_metrics` counts waypoints (see
`MetricsAccumulator.compute_per_waypoint`); each per-waypoint entry also says over how many scenes.
Several GPUs: `torchrun --nproc-per-node G -m ofmpnet.cli evaluate ...` splits the scenes across them
and reduces the metrics' states; each row says how many processes scored it (`processes`).

Task config: every model predicts on the grid of its own task (`model.feature_config.task`), and the
truth is built at that task, so all models of one table must share it; `config`, when given, is
checked against it (a clear error otherwise), and it defaults to the models' task.

A result row (`evaluate_models`, `metrics.json` is a list of them), JSON-ready:

    {"name": "ofmpnet_swin_t (best)", "model": "ofmpnet_swin_t", "source": "runs/x/best.ckpt",
     <each key of METRICS>: float, <the 3 COUNT_NAMES>: int (summed over scenes), "num_scenes": int,
     "processes": int (1, or the torchrun world size),
     "per_waypoint": [{<each key of METRICS>: float | None (no scene counts it), <the 3 WAYPOINT_COUNT_NAMES>: int},
                      ...one per waypoint]}

`format_table` / `format_report` render rows as markdown; a row whose "model" is `BASELINE` ("cv", the
box extrapolation with its flow spread, `models.baseline`) is the constant-velocity baseline that the other rows
are compared with. `REPORTED_BASELINES` are the parameter-free predictions that the demo's and the tools'
tables report: cv, and beside it each one that beats it on a metric.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from ofmpnet.atomic import atomic_path
from ofmpnet.data.io import PathSpec, expand_paths
from ofmpnet.distributed import rank_and_world_size
from ofmpnet.errors import EvaluationError
from ofmpnet.inference import (
    WEIGHTS,
    Loading,
    Predictor,
    is_model_name,
    load_model,
    no_scenes,
    predict_scenes,
    scene_bar,
)
from ofmpnet.metrics import METRICS, WAYPOINT_COUNT_NAMES, Metric, MetricsAccumulator
from ofmpnet.model_inputs import FeatureConfig
from ofmpnet.models.base import OccupancyFlowModel, feature_config_for
from ofmpnet.models.registry import PRESETS
from ofmpnet.task import TaskConfig

logger = logging.getLogger(__name__)

BASELINE = "cv"  # the registered model that the table compares every other row with
# cv, cv_halo, which beats it on both AUCs, cv_lanes, which beats it on EPE, and cv_follow, which beats it on all
# but the occluded metrics (docs/demo.md, "Baselines"); cv_grid beats it on none.
REPORTED_BASELINES = (BASELINE, "cv_halo", "cv_lanes", "cv_follow")
RESULTS_JSON, RESULTS_MARKDOWN = "metrics.json", "metrics.md"


@dataclasses.dataclass
class _Candidate:
    """A loaded model and the labels of its row."""

    name: str
    model_name: str  # its registered model
    source: str  # the model name or checkpoint path it came from
    model: OccupancyFlowModel
    predictor: Predictor


def _load(source: str | os.PathLike, preset: str, device: torch.device | str, name: str | None,
          precision: str, weights: str) -> _Candidate:
    """The model of `source` (a registered name, built at `preset`, or a checkpoint path with its `weights`,
    as `load_model` reads it), predicting at `precision`; its row is called `name`, by default the model name
    (plus the file stem for a checkpoint, and which weights where they are the trained ones)."""
    model = load_model(source, preset=preset, device=device, weights=weights)
    model_name = model.spec.name
    label = Path(source).stem + (", trained weights" if weights == "trained" else "")
    default = model_name if is_model_name(source) else f"{model_name} ({label})"
    return _Candidate(name or default, model_name, os.fspath(source), model, Predictor(model, precision))


def _distinct_names(candidates: Sequence[_Candidate], given: bool) -> None:
    """Makes the rows' default names distinct: checkpoints of one name get their run folder in it (the
    folder above `checkpoints/`); names still alike, or given alike, are an error that suggests `--name`."""
    def alike() -> list[str]:
        counts = collections.Counter(candidate.name for candidate in candidates)
        return sorted(name for name, count in counts.items() if count > 1)

    if not given:
        shared = alike()
        for candidate in candidates:
            if candidate.name in shared and not is_model_name(candidate.source):
                path = Path(candidate.source)
                run = path.parent.parent if path.parent.name == "checkpoints" else path.parent
                candidate.name = f"{candidate.model_name} ({run.name}/{path.stem})"
    if alike():
        raise EvaluationError(f"two rows would be called {alike()[0]!r}: give each model a --name (in order)")


def _task_differences(first: TaskConfig, second: TaskConfig) -> str:
    """The fields in which two task configs differ, as `name first vs second, ...`."""
    return ", ".join(f"{field} {getattr(first, field)} vs {getattr(second, field)}"
                     for field in first.differing_fields(second))


def _fitting_preset(task: TaskConfig | None) -> str | None:
    """The preset whose models predict on `task`; None where none does or no task is known."""
    return next((preset for preset in PRESETS if task is not None and feature_config_for(preset).task == task), None)


def _common_task(candidates: Sequence[_Candidate], given: tuple[TaskConfig, str] | None) -> TaskConfig:
    """The task all candidates predict on; they and the `given` task (with its label), when there is one,
    must agree on it."""
    if given is None:
        reference, label = candidates[0].model.feature_config.task, f"model {candidates[0].name!r}"
    else:
        reference, label = given
    for candidate in candidates:
        task = candidate.model.feature_config.task
        if task != reference:
            hint = ""
            if is_model_name(candidate.source) and (fitting := _fitting_preset(reference)) is not None:
                hint = f"; --preset {fitting} builds --model {candidate.source} on that task"
            raise EvaluationError(f"model {candidate.name!r} predicts on another task than {label} (its value "
                                  f"vs that one): {_task_differences(task, reference)}{hint}")
    return reference


def _by_features(candidates: Sequence[_Candidate]) -> list[tuple[FeatureConfig, list[int]]]:
    """Candidates grouped by the inputs they take (indices, in order), so one pass over the data builds
    the inputs of a group once."""
    groups: list[tuple[FeatureConfig, list[int]]] = []
    for index, candidate in enumerate(candidates):
        features = candidate.model.feature_config
        group = next((members for config, members in groups if config == features), None)
        if group is None:
            groups.append((features, [index]))
        else:
            group.append(index)
    return groups


def _score(
    group: Sequence[_Candidate], accumulators: Sequence[MetricsAccumulator], files: list[str],
    features: FeatureConfig, scenario_ids: frozenset[str] | None, loading: Loading, progress: bool,
) -> set[str]:
    """Scores each selected scene of `files` with every model of `group` into its accumulator; returns
    the scenario ids scored (by every rank)."""
    seen: set[str] = set()
    description = ", ".join(candidate.name for candidate in group)
    with scene_bar(description, scenario_ids, progress=progress) as bar:
        for batch, predictions in predict_scenes([candidate.predictor for candidate in group], files, features,
                                                 scenario_ids=scenario_ids, loading=loading, bar=bar):
            truth = batch.targets.truth_grids()
            for accumulator, prediction in zip(accumulators, predictions):
                accumulator.update(truth, prediction)
            seen.update(batch.scenario_ids)
    world_size = rank_and_world_size()[1]
    if world_size > 1:  # every rank reports the whole selection
        shares: list[set[str] | None] = [None] * world_size
        dist.all_gather_object(shares, seen)
        seen = set().union(*shares)
    return seen


def _report_selection(seen: set[str], files: list[str], scenario_ids: frozenset[str] | None) -> None:
    """Raises when no scene was scored; warns how many listed scenario ids the data lacks."""
    if not seen:
        raise no_scenes(files, scenario_ids, "evaluate")
    missing = sorted(scenario_ids - seen) if scenario_ids else []
    if missing:
        logger.warning("%d of the %d listed scenario ids are not in the data (e.g. %s); evaluating the other %d",
                       len(missing), len(scenario_ids), ", ".join(missing[:3]), len(scenario_ids) - len(missing))


def evaluate_models(
    sources: Sequence[str | os.PathLike],
    data: PathSpec,
    *,
    names: Sequence[str] | None = None,
    config: TaskConfig | str | os.PathLike | None = None,
    preset: str | None = None,
    scenario_ids: frozenset[str] | None = None,
    batch_size: int = 4,
    num_workers: int = 0,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    progress: bool = False,
    build_on: str = "auto",
    weights: str | Sequence[str] = "ema",
) -> list[dict[str, Any]]:
    """One result row (see the module doc) per source, in the order given: the metrics of each model over
    the scenes of `data` (record paths or globs), only those in `scenario_ids` when given, predicted at
    `precision` (`inference.Predictor`), the samples built as `build_on` says (`samples.BUILD_ON`), the
    checkpoints with their `weights` (`inference.WEIGHTS`; one for all, or one per source).

    `sources` are registered model names (built at `preset`; by default the preset of the checkpoints' task,
    or of `config`, else paper) or checkpoint paths; `names` override the rows' names, one per source.
    Models that take the same inputs share one pass over the data. Errors: no source, data that matches no
    file, unreadable checkpoints, a task mismatch (`config` against the models, or between them) and an empty
    selection; listed scenario ids missing from the data are a warning.
    """
    loading = Loading(batch_size, num_workers, build_on)
    if not sources:
        raise EvaluationError("nothing to evaluate: give at least one model or checkpoint")
    if names is not None and len(names) != len(sources):
        raise EvaluationError(f"{len(names)} row name(s) for {len(sources)} model(s): give one per model or none")
    files = expand_paths(data)
    given = None
    if isinstance(config, TaskConfig):
        given = (config, "the given config")
    elif config is not None:  # read once
        given = (TaskConfig.load(config), f"config {os.fspath(config)}")
    weights = [weights] * len(sources) if isinstance(weights, str) else list(weights)
    if len(weights) != len(sources) or not set(weights) <= set(WEIGHTS):
        raise EvaluationError(f"weights {weights} for {len(sources)} model(s): give one of {', '.join(WEIGHTS)} for "
                              f"all, or one per model")
    loaded = {index: _load(source, "paper", device, None if names is None else names[index], precision,
                           weights[index])
              for index, source in enumerate(sources) if not is_model_name(source)}
    if preset is None:
        checkpoint_task = next((c.model.feature_config.task for c in loaded.values()), None)
        preset = _fitting_preset(checkpoint_task or (None if given is None else given[0])) or "paper"
    candidates = [loaded[index] if index in loaded
                  else _load(source, preset, device, None if names is None else names[index], precision,
                             weights[index])
                  for index, source in enumerate(sources)]
    _distinct_names(candidates, given=names is not None)
    task = _common_task(candidates, given)
    accumulators = [MetricsAccumulator(task, device=device) for _ in candidates]
    for number, (features, members) in enumerate(_by_features(candidates)):
        seen = _score([candidates[i] for i in members], [accumulators[i] for i in members], files, features,
                      scenario_ids, loading, progress)
        if number == 0:  # every pass reads the same scenes
            _report_selection(seen, files, scenario_ids)
    return [_result_row(candidate, accumulator) for candidate, accumulator in zip(candidates, accumulators)]


def _result_row(candidate: _Candidate, accumulator: MetricsAccumulator) -> dict[str, Any]:
    """The row of one evaluated model."""
    return {
        "name": candidate.name, "model": candidate.model_name, "source": candidate.source,
        **accumulator.compute(), "num_scenes": accumulator.num_scenes(), "processes": rank_and_world_size()[1],
        "per_waypoint": accumulator.compute_per_waypoint(),
    }


def _markdown_row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _columns(rows: Sequence[dict[str, Any]]) -> list[Metric]:
    """The metrics of `METRICS` that every row holds, in order (a metric registered after the rows were
    scored is not among them)."""
    return [metric for metric in METRICS if all(metric.key in row for row in rows)]


def _header(first: str, columns: Sequence[Metric], last: str) -> list[str]:
    """A table's header and rule lines: `first`, the metric columns, `last`."""
    headers = [first, *(column.label for column in columns), last]
    return [_markdown_row(headers), _markdown_row(["---"] + ["---:"] * (len(headers) - 1))]


def _escape(name: str) -> str:
    return name.replace("|", "\\|")


def _beats(row: dict[str, Any], baseline: dict[str, Any], columns: Sequence[Metric]) -> list[Metric]:
    """The columns on which `row` is strictly better than `baseline`."""
    def better(column: Metric) -> bool:
        value, reference = row[column.key], baseline[column.key]
        return value > reference if column.higher_is_better else value < reference

    return [column for column in columns if better(column)]


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: a line per row with its metrics (`METRICS`: the paper's seven in its order, then one's own;
    with several rows, the best value of each column in bold, by `Metric.higher_is_better`) and its number of
    scenes; then, when a `BASELINE` row is present, on which metrics each other row beats it."""
    columns = _columns(rows)
    best = {}
    for column in columns:
        values = [row[column.key] for row in rows]
        best[column.key] = max(values) if column.higher_is_better else min(values)
    lines = _header("model", columns, "scenes")
    for row in rows:
        cells = []
        for column in columns:
            text = f"{row[column.key]:.4f}"
            cells.append(f"**{text}**" if len(rows) > 1 and row[column.key] == best[column.key] else text)
        lines.append(_markdown_row([_escape(row["name"]), *cells, str(row["num_scenes"])]))
    baseline = next((row for row in rows if row["model"] == BASELINE), None)
    others = [row for row in rows if row is not baseline]
    if baseline is not None and others:
        lines += ["", f"Against the constant-velocity baseline ({_escape(baseline['name'])}):", ""]
        for row in others:
            beaten = _beats(row, baseline, columns)
            verdict = ", ".join(column.label for column in beaten) if beaten else "none"
            rest = [column.label for column in columns if column not in beaten]
            lines.append(f"- {_escape(row['name'])} beats it on {verdict}"
                         + (f"; not on {', '.join(rest)}." if rest else "."))
    return "\n".join(lines) + "\n"


def _waypoint_table(row: dict[str, Any]) -> str:
    """Markdown: the row's metrics per waypoint, `-` where no scene counts the waypoint."""
    columns = _columns([row])
    lines = [f"### {_escape(row['name'])}, per waypoint", "",
             *_header("waypoint", columns, "scenes (obs. / occ. / flow)")]
    for number, waypoint in enumerate(row["per_waypoint"], start=1):
        cells = [f"{waypoint[column.key]:.4f}" if waypoint[column.counted_by] else "-" for column in columns]
        counts = " / ".join(str(waypoint[name]) for name in WAYPOINT_COUNT_NAMES)
        lines.append(_markdown_row([str(number), *cells, counts]))
    return "\n".join(lines) + "\n"


def format_report(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: `format_table`, then each row's per-waypoint table."""
    sections = ["## Occupancy and flow metrics\n", format_table(rows), *map(_waypoint_table, rows)]
    return "\n".join(sections)


def write_results(rows: Sequence[dict[str, Any]], out_dir: str | os.PathLike) -> tuple[Path, Path]:
    """Writes the rows as `out_dir/metrics.json` (a list of rows) and `format_report` as
    `out_dir/metrics.md`, each atomically; returns both paths."""
    paths = Path(out_dir) / RESULTS_JSON, Path(out_dir) / RESULTS_MARKDOWN
    for path, text in zip(paths, (json.dumps(list(rows), indent=2) + "\n", format_report(rows))):
        with atomic_path(path) as temp:
            temp.write_text(text)
    return paths
