"""The zoo on the synthetic world: every registered learned model, trained for the same wall-clock budget on
the same simulated world, scored beside the parameter-free baselines (`evaluate.REPORTED_BASELINES`) on the same
validation scenes.

    .venv/bin/python tools/zoo_table.py --minutes 10 [--out runs/zoo] [--seed 7]
        [--models ofmpnet_swin_t,ofmpnet_unext] [--train-scenes 600] [--val-scenes 200] [--curve-scenes 32]
        [--val-every 50] [--workers 1] [--reuse]

1. Simulates `--train-scenes` training and `--val-scenes` validation scenes (world seed `--seed`) into
   OUT/data, as `ofmpnet demo` does.
2. Trains each model with its config `src/ofmpnet/configs/small/<model>.yaml` (the small preset) for `--minutes` of wall
   clock (`trainer.max_time`; the in-training validations count in it), validating every `--val-every` steps
   on the first `--curve-scenes` validation scenes; runs go to OUT/runs/<model>. `--reuse` keeps the runs
   that already have a last checkpoint (an interrupted zoo run with the same flags).
3. Scores every last checkpoint and the baselines on all `--val-scenes` validation scenes (`evaluate_models`).
4. Writes OUT/zoo.md (the paper-style table, best per column in bold, then which metrics each model beats cv
   on, then steps, validations and parameters per model), OUT/zoo.json (rows, curves, machine, command) and
   OUT/zoo.png (validation flow-grounded AUC against training minutes, validation excluded, one line a model;
   `val/train_seconds`). The plot needs matplotlib (`make install` installs it with the dev extra).
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from ofmpnet import timing
from ofmpnet.atomic import atomic_path
from ofmpnet.checkpoint import read_checkpoint
from ofmpnet.data.womd import split_glob
from ofmpnet.evaluate import BASELINE, REPORTED_BASELINES, evaluate_models, format_table
from ofmpnet.inference import load_model
from ofmpnet.models.registry import count_parameters, learned_models
from ofmpnet.run_config import load_run_config
from ofmpnet.sim.writer import write_dataset
from ofmpnet.training import last_checkpoint, logged, train

REPO = Path(__file__).resolve().parents[1]
CURVE_METRIC = "vehicles_flow_warped_occupancy_auc"


def curve(run_dir: Path) -> list[tuple[float, float]]:
    """(training seconds, validation flow-grounded AUC) of every validation of a run, in order."""
    seconds, values = logged(run_dir, "val/train_seconds"), logged(run_dir, f"val/{CURVE_METRIC}")
    return [(seconds[step], values[step]) for step in sorted(seconds.keys() & values.keys())]


def plot(curves: dict[str, list[tuple[float, float]]], baseline: float, minutes: float, path: Path) -> None:
    """The PNG: one line per model, cv's value as a dashed line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(8, 5), dpi=120)
    for name, points in curves.items():
        if points:
            axes.plot([seconds / 60 for seconds, _ in points], [value for _, value in points], marker="o",
                      markersize=3, label=name)
    axes.axhline(baseline, color="black", linestyle="--", linewidth=1, label=f"{BASELINE} (all validation scenes)")
    axes.set_xlabel("training time, minutes (validation excluded)")
    axes.set_ylabel("validation flow-grounded AUC")
    axes.set_title(f"The zoo on the synthetic world: {minutes:g} minutes each")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8, loc="lower right")
    figure.tight_layout()
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png")
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, required=True, help="training wall-clock budget per model")
    parser.add_argument("--out", type=Path, default=Path("runs/zoo"))
    parser.add_argument("--seed", type=int, default=7, help="world and training seed")
    parser.add_argument("--models", default=None, help="comma-separated models (default: every learned model)")
    parser.add_argument("--train-scenes", type=int, default=600)
    parser.add_argument("--val-scenes", type=int, default=200)
    parser.add_argument("--curve-scenes", type=int, default=32, help="validation scenes of the in-training curve")
    parser.add_argument("--val-every", type=int, default=50, help="steps between in-training validations")
    parser.add_argument("--workers", type=int, default=1, help="data-loader workers and simulator processes")
    parser.add_argument("--reuse", action="store_true", help="keep runs in OUT that have a last checkpoint")
    args = parser.parse_args()
    learned = learned_models()
    names = args.models.split(",") if args.models else learned
    unknown = sorted(set(names) - set(learned))
    if unknown:
        parser.error(f"not registered learned models: {', '.join(unknown)}")
    try:
        import matplotlib  # noqa: F401  (checked now, not after the training)
    except ImportError:
        parser.error("the plot needs matplotlib: pip install matplotlib (make install has it)")
    started = time.monotonic()
    data = args.out / "data"
    print(f"simulating {args.train_scenes} training and {args.val_scenes} validation scenes into {data}", flush=True)
    for split, scenes, shards in (("training", args.train_scenes, 4), ("validation", args.val_scenes, 2)):
        write_dataset(data, seed=args.seed, num_scenes=scenes, shards=min(shards, scenes), splits=[split],
                      workers=max(args.workers, 1), overwrite=True)

    runs: dict[str, Path] = {}
    for number, name in enumerate(names, start=1):
        config = load_run_config(f"small/{name}", [
            f"name={name}", f"out_dir={args.out / 'runs'}", f"data.root={data}", f"data.num_workers={args.workers}",
            f"seed={args.seed}", f"data.val_scenes={args.curve_scenes}", f"trainer.val_check_interval={args.val_every}",
            "trainer.num_images=0",
        ])
        if args.reuse and last_checkpoint(config.run_dir).is_file():
            print(f"[{number}/{len(names)}] {name}: reusing {config.run_dir}", flush=True)
        else:
            print(f"[{number}/{len(names)}] training {name} for {args.minutes:g} minutes", flush=True)
            train(config, max_time=f"{args.minutes * 60:g}s", overwrite=True)
        runs[name] = config.run_dir

    print(f"scoring {len(runs)} models and {', '.join(REPORTED_BASELINES)} on the {args.val_scenes} validation "
          f"scenes", flush=True)
    checkpoints = [last_checkpoint(run_dir) for run_dir in runs.values()]
    rows = evaluate_models([*checkpoints, *REPORTED_BASELINES], split_glob(data, "validation"),
                           names=[*runs, *REPORTED_BASELINES], preset="small", num_workers=args.workers,
                           progress=True)
    curves = {name: curve(run_dir) for name, run_dir in runs.items()}
    training = {name: {"steps": int(read_checkpoint(path)["global_step"]), "validations": len(curves[name]),
                       "parameters": count_parameters(load_model(path))}
                for name, path in zip(runs, checkpoints)}
    command = " ".join(shlex.quote(part) for part in ["tools/zoo_table.py", *sys.argv[1:]])
    machine = timing.machine()

    lines = [f"# The zoo: {args.minutes:g} minutes of training each on the synthetic world (seed {args.seed})", "",
             f"`{command}`; {args.train_scenes} training scenes; scored on {args.val_scenes} validation scenes; "
             f"{machine['cpu']}, {machine['cores_used']} of {machine['cpu_count']} CPU cores, "
             f"{machine['torch_threads']} torch thread{'s' if machine['torch_threads'] > 1 else ''}, "
             f"torch {machine['torch']}.", "", format_table(rows),
             "| model | steps | in-training validations | parameters |", "| --- | ---: | ---: | ---: |"]
    lines += [f"| {name} | {entry['steps']} | {entry['validations']} | {entry['parameters']:,} |"
              for name, entry in training.items()]
    args.out.mkdir(parents=True, exist_ok=True)
    for path, text in ((args.out / "zoo.md", "\n".join(lines) + "\n"),
                       (args.out / "zoo.json", json.dumps({
                           "command": command, "machine": machine, "minutes": args.minutes, "seed": args.seed,
                           "rows": rows, "training": training,
                           "curves": {name: [list(point) for point in points] for name, points in curves.items()},
                       }, indent=2))):
        with atomic_path(path) as temporary:
            temporary.write_text(text)
    baseline = next(row for row in rows if row["model"] == BASELINE)
    plot(curves, baseline[CURVE_METRIC], args.minutes, args.out / "zoo.png")
    print("\n".join(lines))
    print(json.dumps({"table": str(args.out / "zoo.md"), "json": str(args.out / "zoo.json"),
                      "plot": str(args.out / "zoo.png"), "minutes": round((time.monotonic() - started) / 60, 1)}))


if __name__ == "__main__":
    main()
