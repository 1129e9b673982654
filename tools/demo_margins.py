"""The demo's margins over constant velocity, across runs: `make demo` (or `ofmpnet demo --seed S --out D`)
on several world seeds, then

    .venv/bin/python tools/demo_margins.py runs/demo_s21 runs/demo_s22 runs/demo_s23

prints a markdown table: per run (its world seed from run/config.yaml, and the training steps its 9 minutes
reached, from run/checkpoints/last.ckpt: a slower or busier machine trains fewer) the model's and cv's seven
metrics and the margins that `MARGINS` asks for, each marked met or not; then the margins' mean and range over the
runs. `--json` prints the same as JSON. The exit status is 1 when a margin is missed in some run.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import yaml

from ofmpnet.checkpoint import read_checkpoint
from ofmpnet.evaluate import BASELINE
from ofmpnet.metrics import METRICS

# Margin over cv that a demo model must reach: metric -> (how it is measured, the least margin).
# "difference" is model - cv; "reduction" is 1 - model / cv (for EPE, lower is better).
MARGINS = {
    "vehicles_flow_epe": ("reduction", 0.10),
    "vehicles_observed_iou": ("difference", 0.06),
    "vehicles_flow_warped_occupancy_iou": ("difference", 0.05),
    "vehicles_flow_warped_occupancy_auc": ("difference", 0.10),
}
# The seven challenge metrics in the paper's order, by key: their labels (the project's one table of them).
LABELS = {metric.key: metric.label for metric in METRICS}


def margin(metric: str, model: float, baseline: float) -> float:
    """The model's margin over cv on `metric`, as `MARGINS` measures it."""
    kind, _ = MARGINS[metric]
    return 1 - model / baseline if kind == "reduction" else model - baseline


def read_run(folder: str | Path) -> dict[str, Any]:
    """A demo folder -> its seed, training steps, the model's and cv's metrics, and the margins
    (metric -> value, met)."""
    folder = Path(folder)
    metrics_path = folder / "metrics.json"
    if not metrics_path.is_file():
        raise SystemExit(f"{metrics_path}: no metrics.json; is {folder} the --out of a finished `ofmpnet demo`?")
    rows = json.loads(metrics_path.read_text())
    baseline = next((row for row in rows if row["model"] == BASELINE), None)
    models = [row for row in rows if row["model"] != BASELINE]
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
    return {"folder": str(folder), "seed": seed, "steps": steps, "model": {m: model[m] for m in LABELS},
            "cv": {m: baseline[m] for m in LABELS}, "margins": margins}


def _percent_or_points(metric: str, value: float) -> str:
    return f"{100 * value:.1f}%" if MARGINS[metric][0] == "reduction" else f"{value:+.3f}"


def format_markdown(runs: list[dict[str, Any]]) -> str:
    """Per run the two rows of metrics and a row of margins; then the margins' mean and range."""
    lines = ["| run | seed | steps | row | " + " | ".join(LABELS.values()) + " |",
             "| --- | ---: | ---: | --- |" + " ---: |" * len(LABELS)]
    for run in runs:
        run_cells = f"| {run['folder']} | {run['seed']} | {run['steps']} |"
        for row in ("model", "cv"):
            cells = [f"{run[row][metric]:.4f}" for metric in LABELS]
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
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", help="--out folders of finished demos")
    parser.add_argument("--json", action="store_true", help="print JSON instead of markdown")
    args = parser.parse_args(argv)
    runs = [read_run(folder) for folder in args.folders]
    print(json.dumps(runs, indent=2) if args.json else format_markdown(runs))
    return 0 if all(met for run in runs for _, met in run["margins"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
