"""The demo's margins over constant velocity, across runs: `make demo` (or `ofmpnet demo --seed S --out D`)
on several world seeds, then

    .venv/bin/python tools/demo_margins.py runs/demo_s21 runs/demo_s22 runs/demo_s23

prints a markdown table: per run (its world seed from run/config.yaml, and the training steps it reached, from
run/checkpoints/last.ckpt: the demo's 900, or fewer where a slower or busier machine hit its time cap first) the
model's, cv's and the other reported baselines' seven metrics and the margins over cv that `MARGINS` asks for
(issue 29), each marked met or not; then the margins' mean and range over the runs; then, for every world seed run
more than once, the largest difference between its runs on each metric, which `RERUN_TOLERANCE` bounds. `--json`
prints the same as JSON.
The exit status is 1 when a margin is missed in some run or reruns differ by more than the tolerance.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

from ofmpnet.checkpoint import read_checkpoint
from ofmpnet.evaluate import BASELINE, REPORTED_BASELINES
from ofmpnet.metrics import METRICS

# Margin over cv that a demo model must reach: metric -> (how it is measured, the least margin).
# "difference" is model - cv; "reduction" is 1 - model / cv (for EPE, lower is better).
MARGINS = {
    "vehicles_flow_epe": ("reduction", 0.15),
    "vehicles_observed_iou": ("difference", 0.06),
    "vehicles_flow_warped_occupancy_iou": ("difference", 0.05),
    "vehicles_flow_warped_occupancy_auc": ("difference", 0.15),
}
# The most two demos of one world seed may differ by on any metric (absolute).
RERUN_TOLERANCE = 0.005
# The seven challenge metrics in the paper's order, by key: their labels (the project's one table of them).
LABELS = {metric.key: metric.label for metric in METRICS}


def margin(metric: str, model: float, baseline: float) -> float:
    """The model's margin over cv on `metric`, as `MARGINS` measures it."""
    kind, _ = MARGINS[metric]
    return 1 - model / baseline if kind == "reduction" else model - baseline


def read_run(folder: str | Path) -> dict[str, Any]:
    """A demo folder -> its seed, training steps, the model's, cv's and the other baselines' metrics, and the
    margins over cv (metric -> value, met)."""
    folder = Path(folder)
    metrics_path = folder / "metrics.json"
    if not metrics_path.is_file():
        raise SystemExit(f"{metrics_path}: no metrics.json; is {folder} the --out of a finished `ofmpnet demo`?")
    rows = json.loads(metrics_path.read_text())
    baseline = next((row for row in rows if row["model"] == BASELINE), None)
    models = [row for row in rows if row["model"] not in REPORTED_BASELINES]
    if baseline is None or len(models) != 1:
        raise SystemExit(f"{metrics_path}: expected one model row and one {BASELINE!r} row, got "
                         f"{[row['name'] for row in rows]}")
    config_path = folder / "run" / "config.yaml"
    seed = yaml.safe_load(config_path.read_text()).get("seed") if config_path.is_file() else None
    checkpoint_path = folder / "run" / "checkpoints" / "last.ckpt"
    steps = read_checkpoint(checkpoint_path)["global_step"] if checkpoint_path.is_file() else None
    model = models[0]
    margins = {metric: (value := margin(metric, model[metric], baseline[metric]), value >= least)
               for metric, (_, least) in MARGINS.items()}
    others = {row["model"]: {m: row[m] for m in LABELS} for row in rows
              if row["model"] in REPORTED_BASELINES and row["model"] != BASELINE}
    return {"folder": str(folder), "seed": seed, "steps": steps, "model": {m: model[m] for m in LABELS},
            "cv": {m: baseline[m] for m in LABELS}, "baselines": others, "margins": margins}


def rerun_differences(runs: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """World seed -> its runs' folders, the largest difference between them on each metric, and whether all
    are within `RERUN_TOLERANCE`; for the seeds run more than once."""
    by_seed: dict[str, list[dict[str, Any]]] = {}
    for run in runs:
        by_seed.setdefault(str(run["seed"]), []).append(run)
    differences = {}
    for seed, same in by_seed.items():
        if len(same) > 1:
            spread = {m: max(run["model"][m] for run in same) - min(run["model"][m] for run in same) for m in LABELS}
            differences[seed] = {"folders": [run["folder"] for run in same], "differences": spread,
                                 "within": all(value <= RERUN_TOLERANCE for value in spread.values())}
    return differences


def _percent_or_points(metric: str, value: float) -> str:
    return f"{100 * value:.1f}%" if MARGINS[metric][0] == "reduction" else f"{value:+.3f}"


def format_markdown(runs: list[dict[str, Any]]) -> str:
    """Per run the two rows of metrics and a row of margins; then the margins' mean and range."""
    lines = ["| run | seed | steps | row | " + " | ".join(LABELS.values()) + " |",
             "| --- | ---: | ---: | --- |" + " ---: |" * len(LABELS)]
    for run in runs:
        run_cells = f"| {run['folder']} | {run['seed']} | {run['steps']} |"
        for row, metrics in (("model", run["model"]), ("cv", run["cv"]), *run["baselines"].items()):
            cells = [f"{metrics[metric]:.4f}" for metric in LABELS]
            lines.append(f"{run_cells} {row} | " + " | ".join(cells) + " |")
        cells = [(_percent_or_points(metric, run["margins"][metric][0]) + (" met" if run["margins"][metric][1]
                  else " **missed**")) if metric in MARGINS else "" for metric in LABELS]
        lines.append(f"{run_cells} margin | " + " | ".join(cells) + " |")
    lines += ["", "| margin | target | mean | min | max | met in |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for metric, (_, least) in MARGINS.items():
        values = [run["margins"][metric][0] for run in runs]
        met = sum(run["margins"][metric][1] for run in runs)
        shown = [_percent_or_points(metric, v) for v in (least, sum(values) / len(values), min(values), max(values))]
        lines.append(f"| {LABELS[metric]} | " + " | ".join(shown) + f" | {met} of {len(runs)} |")
    reruns = rerun_differences(runs)
    if reruns:
        lines += ["", f"Reruns of one seed, the largest difference on each metric (tolerance {RERUN_TOLERANCE}):", "",
                  "| seed | runs | " + " | ".join(LABELS.values()) + " | within |",
                  "| ---: | --- |" + " ---: |" * len(LABELS) + " --- |"]
        for seed, rerun in reruns.items():
            cells = [f"{rerun['differences'][metric]:.4f}" for metric in LABELS]
            lines.append(f"| {seed} | {', '.join(rerun['folders'])} | " + " | ".join(cells)
                         + f" | {'yes' if rerun['within'] else '**no**'} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", help="--out folders of finished demos")
    parser.add_argument("--json", action="store_true", help="print JSON instead of markdown")
    args = parser.parse_args(argv)
    runs = [read_run(folder) for folder in args.folders]
    reruns = rerun_differences(runs)
    print(json.dumps({"runs": runs, "reruns": reruns}, indent=2) if args.json else format_markdown(runs))
    met = all(met for run in runs for _, met in run["margins"].values())
    return 0 if met and all(rerun["within"] for rerun in reruns.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
