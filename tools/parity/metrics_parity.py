"""Parity and speed of `ofmpnet.metrics` against Waymo's reference, side by side on this machine.

The reference (TensorFlow) and ofmpnet (PyTorch) live in different venvs, so this runs in stages:

    .venv/bin/python tools/parity/metrics_parity.py [--work DIR] [--cases 24] [--rounds 3]

first runs the `reference` stage with --ref-python (default /work/refvenv/bin/python, built by
../shared/tools/reference_setup.sh): it draws the cases (numpy only), scores them with
`wod_legacy.occupancy_flow_metrics_161.compute_occupancy_flow_metrics` and writes cases.npz and
reference.json to DIR. Then it scores the same cases with `ofmpnet.metrics.compute_metrics` and
reports the largest |diff| per metric and any waypoint count that differs. Last, it times one
challenge scene (the golden one, noisy-truth prediction) on one thread: rounds of the
`reference-timing` stage alternate with rounds of ours, so that both see the same load on a shared
machine. Prints JSON; exit status 1 when a diff exceeds --tolerance or a count differs.

Cases: the golden scene with the README's four predictions, Waymo's own unit case, and synthetic
scenes of realistic sparsity (a few % of cells occupied, sparser occlusion, rigid-motion flows),
single scenes and batches, both configs, against predictions of several kinds (noisy truth, uniform,
values outside [0, 1], exact bucket edges k/99 and their float neighbours, zeros, far-off flows,
empty waypoints).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
WOMD = Path(os.environ.get("OFMPNET_WOMD_SAMPLES", REPO.parent / "shared" / "data" / "womd"))
REF_PYTHON = "/work/refvenv/bin/python"
CONFIGS = {"challenge": WOMD / "challenge_config.textproto", "small": WOMD / "small_config.textproto"}
TRUE_KEYS = ("observed_occupancy", "occluded_occupancy", "flow", "flow_origin_occupancy")
PRED_KEYS = ("observed_occupancy", "occluded_occupancy", "flow")
METRICS = (
    "vehicles_observed_auc", "vehicles_occluded_auc", "vehicles_observed_iou", "vehicles_occluded_iou",
    "vehicles_flow_epe", "vehicles_flow_warped_occupancy_auc", "vehicles_flow_warped_occupancy_iou",
)
COUNTS = ("num_waypoints_with_observed_occupancy", "num_waypoints_with_occluded_occupancy", "num_waypoints_with_flow")
f32 = np.float32


# ----------------------------------------------------------------------------------------------
# Cases (numpy only: runs in either venv)

def _grid_size(config: str) -> int:
    return 256 if config == "challenge" else 128


def synthetic_truth(rng: np.random.Generator, batch: int, size: int, waypoints: int = 8) -> dict[str, np.ndarray]:
    """Truth grids [B,K,H,W,C]: rigidly moving boxes; flow points from a cell back to its origin."""
    shape = (batch, waypoints, size, size)
    obs, occ, origin = (np.zeros(shape, f32) for _ in range(3))
    flow = np.zeros(shape + (2,), f32)
    rows, cols = np.mgrid[0:size, 0:size].astype(f32)
    scale = size / 256
    for b in range(batch):
        for _ in range(rng.integers(5, 40)):
            center = rng.uniform(-0.1, 1.1, 2) * size
            heading = rng.uniform(0, 2 * np.pi)
            half = np.array([rng.uniform(6, 12), rng.uniform(2.5, 4.5)]) * scale
            velocity = rng.normal(0, 6, 2) * scale * rng.choice([0, 1], p=[0.3, 0.7])
            turn = rng.normal(0, 0.05)
            occluded_from = rng.integers(waypoints + 1) if rng.random() < 0.15 else waypoints

            def footprint(j: int) -> np.ndarray:
                c = center + velocity * (j + 1)
                a = heading + turn * (j + 1)
                u = (cols - c[0]) * np.cos(a) + (rows - c[1]) * np.sin(a)
                v = -(cols - c[0]) * np.sin(a) + (rows - c[1]) * np.cos(a)
                return (np.abs(u) <= half[0]) & (np.abs(v) <= half[1])

            for j in range(waypoints):
                now, before = footprint(j), footprint(j - 1)
                (occ if j >= occluded_from else obs)[b, j][now] = 1
                origin[b, j][before] = 1
                # Backward flow of a rigid motion: where each covered cell was one waypoint earlier.
                c1, c0 = center + velocity * (j + 1), center + velocity * j
                da = -turn
                x, y = cols[now] - c1[0], rows[now] - c1[1]
                flow[b, j, ..., 0][now] = (c0[0] + x * np.cos(da) - y * np.sin(da)) - cols[now]
                flow[b, j, ..., 1][now] = (c0[1] + x * np.sin(da) + y * np.cos(da)) - rows[now]
    return {"observed_occupancy": obs[..., None], "occluded_occupancy": occ[..., None], "flow": flow,
            "flow_origin_occupancy": origin[..., None]}


def _blur(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    out = x.copy()
    for axis in (-2, -3):
        out = (out + np.roll(out, 1, axis) + np.roll(out, -1, axis)) / f32(3)
    return np.roll(out, rng.integers(-2, 3, 2), axis=(-3, -2))


def synthetic_pred(rng: np.random.Generator, truth: dict[str, np.ndarray], kind: str) -> dict[str, np.ndarray]:
    """A prediction of one kind for `truth`."""
    shape, flow_shape = truth["observed_occupancy"].shape, truth["flow"].shape
    if kind == "noisy":
        obs = np.clip(0.8 * _blur(truth["observed_occupancy"], rng) + rng.uniform(0, 0.2, shape) ** 3, 0, 1)
        occ = np.clip(0.5 * _blur(truth["occluded_occupancy"], rng) + rng.uniform(0, 0.1, shape) ** 3, 0, 1)
        flow = truth["flow"] + rng.normal(0, 1, flow_shape) + rng.normal(0, 2, flow_shape[:2] + (1, 1, 2))
    elif kind == "uniform":
        obs, occ = rng.random(shape), rng.random(shape)
        flow = rng.uniform(-20, 20, flow_shape)
    elif kind == "out_of_range":
        obs, occ = rng.uniform(-0.5, 1.5, shape), rng.uniform(-0.5, 1.5, shape)
        flow = truth["flow"] * rng.uniform(0.5, 1.5) + rng.normal(0, 0.3, flow_shape)
    elif kind == "bucket_edges":
        # k/99 in float32 and its float neighbours: the cells whose Keras bucket is decided by rounding.
        edges = (np.arange(100, dtype=f32) / f32(99))[rng.integers(0, 100, (2,) + shape)]
        step = rng.integers(-1, 2, (2,) + shape)
        edges = np.where(step < 0, np.nextafter(edges, f32(-1)), np.where(step > 0, np.nextafter(edges, f32(2)), edges))
        obs, occ = edges
        flow = np.round(truth["flow"] * 2) / 2 + rng.integers(-1, 2, flow_shape) * f32(0.25)
    elif kind == "zeros":
        obs, occ, flow = np.zeros(shape), np.zeros(shape), np.zeros(flow_shape)
    elif kind == "far_flow":
        obs, occ = _blur(truth["observed_occupancy"], rng), rng.random(shape) * 0.1
        flow = rng.uniform(-400, 400, flow_shape)
    else:
        raise ValueError(kind)
    return {"observed_occupancy": obs.astype(f32), "occluded_occupancy": occ.astype(f32), "flow": flow.astype(f32)}


def golden_cases() -> list[tuple[str, str, dict, dict]]:
    """The README's four predictions of the golden scene, and Waymo's unit-test case."""
    cases = []
    grids = np.load(WOMD / "golden" / "one_example_challenge_grids.npz")
    stored = np.load(WOMD / "golden" / "one_example_challenge_predictions.npz")
    truth = {key: grids[f"waypoint/vehicles/{key}"][None] for key in TRUE_KEYS}
    obs, occ, flow = truth["observed_occupancy"], truth["occluded_occupancy"], truth["flow"]
    u8 = lambda key: stored[key][None].astype(f32) / f32(255)  # noqa: E731
    predictions = {
        "perfect": (obs, occ, flow),
        "constant": (np.full_like(obs, f32(0.1)), np.full_like(obs, f32(0.05)), np.zeros_like(flow)),
        "random": (u8("random_obs_u8"), u8("random_occ_u8"),
                   stored["random_flow_half_cells_i8"][None].astype(f32) / f32(2)),
        "noisy_truth": (np.clip(f32(0.7) * obs + f32(0.3) * u8("noisy_mix_u8"), 0, 1),
                        np.clip(f32(0.5) * occ + f32(0.5) * u8("random_occ_u8"), 0, 1), flow + f32(0.5)),
    }
    for name, arrays in predictions.items():
        cases.append((f"golden_{name}", "challenge", truth, dict(zip(PRED_KEYS, arrays))))
    box = np.zeros((4, 8, 256, 256, 1), f32)
    true_box, pred_box = box.copy(), box.copy()
    true_box[:, :, 100:120, 100:120] = 1
    pred_box[:, :, 110:130, 110:130] = 1
    unit_truth = {"observed_occupancy": true_box, "occluded_occupancy": f32(0.2) * true_box,
                  "flow": np.full((4, 8, 256, 256, 2), f32(0.5)), "flow_origin_occupancy": true_box}
    unit_pred = {"observed_occupancy": pred_box, "occluded_occupancy": f32(0.2) * pred_box,
                 "flow": np.full((4, 8, 256, 256, 2), f32(3.5))}
    cases.append(("waymo_unit_case", "challenge", unit_truth, unit_pred))
    return cases


def random_cases(seed: int, count: int) -> list[tuple[str, str, dict, dict]]:
    kinds = ("noisy", "uniform", "out_of_range", "bucket_edges", "zeros", "far_flow")
    rng = np.random.default_rng(seed)
    cases = []
    for i in range(count):
        config = "small" if i % 5 == 4 else "challenge"
        batch = 3 if i % 7 == 6 else 1
        truth = synthetic_truth(rng, batch, _grid_size(config))
        if i % 4 == 3:  # empty waypoints: no observed occupancy at some, no occluded at others
            truth["observed_occupancy"][:, rng.integers(8, size=3)] = 0
            truth["occluded_occupancy"][:, rng.integers(8, size=5)] = 0
        kind = kinds[i % len(kinds)]
        cases.append((f"random_{i}_{kind}_b{batch}_{config}", config, truth, synthetic_pred(rng, truth, kind)))
    return cases


def save_cases(path: Path, cases: list) -> None:
    arrays = {}
    for name, config, truth, pred in cases:
        arrays.update({f"{name}/config/{config}": np.zeros(0)})
        arrays.update({f"{name}/true/{key}": value for key, value in truth.items()})
        arrays.update({f"{name}/pred/{key}": value for key, value in pred.items()})
    np.savez(path, **arrays)


def load_cases(path: Path) -> list[tuple[str, str, dict, dict]]:
    cases: dict[str, list] = {}
    with np.load(path) as data:
        for key in data.files:
            name, role, field = key.split("/")
            case = cases.setdefault(name, [name, None, {}, {}])
            if role == "config":
                case[1] = field
            else:
                case[2 if role == "true" else 3][field] = data[key]
    return [tuple(case) for case in cases.values()]


def _timing(run, repeats: int) -> dict[str, float]:
    """Median and best wall-clock and process-CPU seconds of `run`, after a warm-up call."""
    run()
    wall, cpu = [], []
    for _ in range(repeats):
        start_wall, start_cpu = time.perf_counter(), time.process_time()
        run()
        wall.append(time.perf_counter() - start_wall)
        cpu.append(time.process_time() - start_cpu)
    return {"median_s": float(np.median(wall)), "min_s": float(np.min(wall)),
            "cpu_median_s": float(np.median(cpu)), "repeats": repeats}


def _timed_case(cases: list) -> tuple[str, dict, dict]:
    """The scene both sides are timed on: the golden scene, challenge config, noisy-truth prediction."""
    _, config, truth, pred = next(case for case in cases if case[0] == "golden_noisy_truth")
    return config, truth, pred


# ----------------------------------------------------------------------------------------------
# Stage 1: the reference (TensorFlow venv)

def reference_scorer():
    """`score(config_name, truth, pred) -> dict` of the reference metrics (imports TensorFlow; one thread)."""
    import tensorflow as tf
    from google.protobuf import text_format
    from waymo_open_dataset.protos import occupancy_flow_metrics_pb2
    from waymo_open_dataset.utils import occupancy_flow_grids
    from wod_legacy import occupancy_flow_metrics_161 as reference

    tf.config.threading.set_intra_op_parallelism_threads(1)
    tf.config.threading.set_inter_op_parallelism_threads(1)
    configs = {name: text_format.Parse(path.read_text(), occupancy_flow_metrics_pb2.OccupancyFlowTaskConfig())
               for name, path in CONFIGS.items()}

    def waypoint_grids(arrays: dict) -> occupancy_flow_grids.WaypointGrids:
        grids = occupancy_flow_grids.WaypointGrids()
        for key, value in arrays.items():
            getattr(grids.vehicles, key).extend(tf.constant(value[:, k]) for k in range(value.shape[1]))
        return grids

    def score(config: str, truth: dict, pred: dict) -> dict:
        result = reference.compute_occupancy_flow_metrics(configs[config], waypoint_grids(truth), waypoint_grids(pred))
        return {name: getattr(result, name) for name in METRICS + COUNTS}

    return score


def reference_stage(work: Path, seed: int, count: int, repeats: int, timing_only: bool) -> None:
    """Scores the cases with the reference (or, with `timing_only`, times it on the timed case)."""
    score = reference_scorer()
    if timing_only:
        config, truth, pred = _timed_case(load_cases(work / "cases.npz"))
        print(json.dumps(_timing(lambda: score(config, truth, pred), repeats)))
        return
    cases = golden_cases() + random_cases(seed, count)
    save_cases(work / "cases.npz", cases)
    results = {name: score(config, truth, pred) for name, config, truth, pred in cases}
    (work / "reference.json").write_text(json.dumps({"metrics": results}, indent=1))


# ----------------------------------------------------------------------------------------------
# Stage 2: ours (this venv), and the comparison

def compare_stage(work: Path, tolerance: float) -> dict:
    """Scores the cases with ofmpnet and compares with reference.json."""
    from ofmpnet.metrics import compute_metrics

    configs = _task_configs()
    reference = json.loads((work / "reference.json").read_text())["metrics"]
    cases = load_cases(work / "cases.npz")
    worst = dict.fromkeys(METRICS, 0.0)
    worst_case = dict.fromkeys(METRICS, "")
    count_mismatches = []
    for name, config, truth, pred in cases:
        ours, theirs = compute_metrics(truth, pred, configs[config]), reference[name]
        for metric in METRICS:
            diff = abs(ours[metric] - theirs[metric])
            if diff > worst[metric]:
                worst[metric], worst_case[metric] = diff, name
        count_mismatches += [f"{name}: {c} {ours[c]} != {theirs[c]}" for c in COUNTS if ours[c] != theirs[c]]
    return {
        "cases": len(cases),
        "max_abs_diff": worst,
        "max_abs_diff_case": worst_case,
        "max_abs_diff_overall": max(worst.values()),
        "tolerance": tolerance,
        "count_mismatches": count_mismatches,
        "passed": max(worst.values()) <= tolerance and not count_mismatches,
    }


def ours_timing(work: Path, repeats: int) -> dict[str, float]:
    """ofmpnet on the timed case, one thread, torch tensors in."""
    import torch

    from ofmpnet.metrics import compute_metrics

    torch.set_num_threads(1)
    config, truth, pred = _timed_case(load_cases(work / "cases.npz"))
    truth_t = {key: torch.from_numpy(value) for key, value in truth.items()}
    pred_t = {key: torch.from_numpy(value) for key, value in pred.items()}
    task = _task_configs()[config]
    return _timing(lambda: compute_metrics(truth_t, pred_t, task), repeats)


def _task_configs() -> dict:
    from ofmpnet.task import TaskConfig

    return {name: TaskConfig.from_textproto(path) for name, path in CONFIGS.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("stage", nargs="?", choices=("both", "reference", "reference-timing"), default="both")
    parser.add_argument("--work", type=Path, help="folder for cases.npz and reference.json (default: a temporary one)")
    parser.add_argument("--ref-python", default=REF_PYTHON)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cases", type=int, default=24, help="synthetic cases besides the golden ones")
    parser.add_argument("--repeats", type=int, default=10, help="reference calls per timing round (ours: 5x)")
    parser.add_argument("--rounds", type=int, default=3, help="timing rounds, alternating reference and ours")
    parser.add_argument("--tolerance", type=float, default=1e-5)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        if args.stage != "both":
            reference_stage(work, args.seed, args.cases, args.repeats, timing_only=args.stage == "reference-timing")
            return
        sys.path.insert(0, str(REPO))
        reference = [args.ref_python, __file__, "--work", str(work), "--repeats", str(args.repeats)]
        draw = ["reference", "--seed", str(args.seed), "--cases", str(args.cases)]
        subprocess.run(reference[:2] + draw + reference[2:], check=True)
        report = compare_stage(work, args.tolerance)
        # Alternate the two sides, so that both see the same load on a shared machine.
        rounds = []
        for _ in range(args.rounds):
            ref = subprocess.run(reference[:2] + ["reference-timing"] + reference[2:], check=True,
                                 capture_output=True, text=True)
            rounds.append({"reference": json.loads(ref.stdout.strip().splitlines()[-1]),
                           "ours": ours_timing(work, args.repeats * 5)})
    ratios = [r["reference"]["median_s"] / r["ours"]["median_s"] for r in rounds]
    report["one_scene_one_thread"] = {
        "rounds": rounds,
        "speedup_median_per_round": ratios,
        "speedup": float(np.median(ratios)),
        "speedup_cpu_time": float(np.median([r["reference"]["cpu_median_s"] / r["ours"]["cpu_median_s"]
                                             for r in rounds])),
    }
    print(json.dumps(report, indent=1))
    sys.exit(0 if report["passed"] else 1)


if __name__ == "__main__":
    main()
