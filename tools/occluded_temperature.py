"""What dividing a trained model's occluded-occupancy logits by a temperature does to its metrics, paired on
the same weights: the measurement behind the small Swin-T config's `occluded_temperature` (docs/ablation.md).

    .venv/bin/python tools/occluded_temperature.py --run CHECKPOINT:DATA [--run ...] [--temperatures 1,1.5,2,3]
        [--out runs/occluded_temperature]

Each `--run` is a checkpoint and the data folder (WOMD's layout) whose validation split scores it, e.g. an
ablation's `runs/base_s101/checkpoints/last.ckpt:data/seed_101`. The model predicts each batch once, with its
occluded logits undivided; each temperature divides them as `OFMPNetSwin(occluded_temperature=T)` does when it
predicts (`models.swin.divide_occluded_logits`), and is scored on every metric. It prints, and writes to OUT as
markdown and JSON, every run's rows and each temperature's paired difference against 1 over the runs: mean,
sample standard deviation, and in how many runs it is better.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import ablate  # tools/ablate.py, this script's neighbour: its paired differences and their cells
from tqdm import tqdm

from ofmpnet import timing
from ofmpnet.atomic import atomic_path
from ofmpnet.data.io import expand_paths, read_scenes
from ofmpnet.data.womd import split_glob
from ofmpnet.inference import Predictor, load_model, to_predictions
from ofmpnet.metrics import METRICS, MetricsAccumulator
from ofmpnet.models.swin import divide_occluded_logits
from ofmpnet.samples import build_sample

BATCH = 20


def score(checkpoint: str, data: str, temperatures: list[float]) -> dict[float, dict[str, float]]:
    """Temperature -> the metrics of the checkpoint's model (its default weights) on the data's validation split."""
    model = load_model(checkpoint)
    model.occluded_temperature = 1.0  # the undivided logits; each temperature divides them below
    predictor = Predictor(model)
    config = model.feature_config
    accumulators = {temperature: MetricsAccumulator(config.task) for temperature in temperatures}
    scenes = list(read_scenes(expand_paths(split_glob(data, "validation"))))
    for start in tqdm(range(0, len(scenes), BATCH), desc=Path(checkpoint).parent.parent.name, unit="batch"):
        sample = build_sample(scenes[start:start + BATCH], config)
        output = predictor(sample.inputs)
        truth = sample.targets.truth_grids()
        for temperature, accumulator in accumulators.items():
            accumulator.update(truth, to_predictions(divide_occluded_logits(output, temperature)))
    return {temperature: accumulator.compute() for temperature, accumulator in accumulators.items()}


def report(rows: dict[str, dict[float, dict[str, float]]], temperatures: list[float]) -> str:
    """The markdown: every run's row per temperature, then the paired differences against 1."""
    header = "| " + " | ".join(metric.label for metric in METRICS) + " |"
    lines = ["| run | temperature " + header, "| --- | ---: |" + " ---: |" * len(METRICS)]
    for run, scores in rows.items():
        for temperature in temperatures:
            lines.append(f"| {run} | {temperature:g} | "
                         + " | ".join(f"{scores[temperature][metric.key]:.4f}" for metric in METRICS) + " |")
    lines += ["", "Paired against temperature 1 (the same weights): mean ± sample standard deviation over the runs, "
                  "and (k/n) in k of the n runs the temperature is better:", "",
              "| temperature " + header, "| --- |" + " --- |" * len(METRICS)]
    by_name = {run: {str(temperature): row for temperature, row in scores.items()} for run, scores in rows.items()}
    for temperature in temperatures:
        if temperature != 1.0:
            lines.append(f"| {temperature:g} | " + " | ".join(
                ablate.cell(ablate.paired(by_name, str(temperature), "1.0", metric)) for metric in METRICS) + " |")
    return "\n".join(lines) + "\n"


def _run(text: str) -> tuple[str, str]:
    checkpoint, separator, data = text.rpartition(":")
    if not separator or not Path(checkpoint).is_file() or not Path(data).is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is not CHECKPOINT:DATA, an existing checkpoint and data folder")
    return checkpoint, data


def _temperatures(text: str) -> list[float]:
    try:
        values = sorted({1.0, *(float(part) for part in text.split(",") if part)})
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not comma-separated numbers") from None
    if not all(0 < value < float("inf") for value in values):
        raise argparse.ArgumentTypeError(f"temperatures must be finite numbers above 0, not {text!r}")
    return values


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--run", type=_run, action="append", required=True, metavar="CHECKPOINT:DATA")
    parser.add_argument("--temperatures", type=_temperatures, default=_temperatures("1.5,2,3"),
                        help="temperatures to score besides 1, comma-separated (default: 1.5,2,3)")
    parser.add_argument("--out", type=Path, default=Path("runs/occluded_temperature"))
    args = parser.parse_args(argv)
    rows = {f"{Path(checkpoint).parent.parent.name}": score(checkpoint, data, args.temperatures)
            for checkpoint, data in args.run}
    markdown = report(rows, args.temperatures)
    args.out.mkdir(parents=True, exist_ok=True)
    with atomic_path(args.out / "occluded_temperature.md") as temporary:
        temporary.write_text(markdown)
    record = {"command": shlex.join(["tools/occluded_temperature.py", *(argv or sys.argv[1:])]),
              "machine": timing.machine(),
              "runs": {run: {str(t): scores for t, scores in by_t.items()} for run, by_t in rows.items()}}
    with atomic_path(args.out / "occluded_temperature.json") as temporary:
        temporary.write_text(json.dumps(record, indent=2))
    print(markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
