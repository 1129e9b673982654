"""`ofmpnet evaluate` against Waymo's reference metrics on the real WOMD sample, for a model's predictions.

    .venv/bin/python tools/parity/evaluate_parity.py [--model cv] [--ref-python /work/refvenv/bin/python]

Ours: `evaluate_models([model], the WOMD records)`, which averages per-scene metrics over scenes; the
same truth and predictions, scene by scene, go to cases.npz. The reference (in its own venv) scores each
scene with `compute_occupancy_flow_metrics` and the mean is compared, metric by metric. Prints JSON;
exit status 1 when a difference exceeds --tolerance.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from metrics_parity import METRICS, REF_PYTHON, REPO, WOMD, load_cases, reference_scorer, save_cases  # noqa: E402

RECORDS = ("motion_data_one_example.tfrecord", "motion_data_one_scenario.tfrecord")


def ours(work: Path, model: str) -> dict:
    """Our evaluate row for `model` on the WOMD records; writes each scene's truth and prediction."""
    sys.path.insert(0, str(REPO))
    from ofmpnet.evaluate import evaluate_models
    from ofmpnet.inference import load_model, predict, sample_batches

    records = [str(WOMD / name) for name in RECORDS]
    network = load_model(model)
    cases = []
    for batch in sample_batches(records, network.feature_config, batch_size=1):
        truth = {key: value.numpy() for key, value in batch.targets.truth_grids().items()}
        pred = {key: value.numpy() for key, value in predict(network, batch.inputs).items()}
        cases.append((batch.scenario_ids[0], "challenge", truth, pred))
    save_cases(work / "cases.npz", cases)
    return evaluate_models([model], records)[0]


def reference(work: Path) -> None:
    score = reference_scorer()
    results = {name: score(config, truth, pred) for name, config, truth, pred in load_cases(work / "cases.npz")}
    (work / "reference.json").write_text(json.dumps(results, indent=1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stage", nargs="?", choices=("both", "reference"), default="both")
    parser.add_argument("--work", type=Path)
    parser.add_argument("--model", default="cv", help="a registered model or a checkpoint (challenge grid)")
    parser.add_argument("--ref-python", default=REF_PYTHON)
    parser.add_argument("--tolerance", type=float, default=1e-5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        if args.stage == "reference":
            reference(work)
            return
        row = ours(work, args.model)
        subprocess.run([args.ref_python, __file__, "reference", "--work", str(work)], check=True)
        scenes = json.loads((work / "reference.json").read_text())
    expected = {name: float(np.mean([scene[name] for scene in scenes.values()])) for name in METRICS}
    differences = {name: abs(row[name] - expected[name]) for name in METRICS}
    report = {"model": args.model, "scenes": sorted(scenes), "ours": {name: row[name] for name in METRICS},
              "reference_mean_over_scenes": expected, "max_abs_difference": max(differences.values()),
              "passed": max(differences.values()) <= args.tolerance}
    print(json.dumps(report, indent=1))
    sys.exit(0 if report["passed"] else 1)


if __name__ == "__main__":
    main()
