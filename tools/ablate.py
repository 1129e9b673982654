"""Paired ablations on the synthetic world: each arm (a config and its overrides) trained on each world seed
for the same budget, all scored beside the parameter-free baselines on that seed's validation scenes, and
each metric's paired difference against the base arm over the seeds.

    .venv/bin/python tools/ablate.py --out runs/ablate/wl --seeds 0,1,2 --steps 600 \\
        --arm base --arm no_time_weights loss.time_weighted=false [--config small/ofmpnet_swin_t] \\
        [--train-scenes 600] [--val-scenes 200] [--jobs 2] [--reuse]

- An arm is `--arm NAME [key=value ...]`: the run config's overrides (`config=NAME` takes another config,
  `weights=trained` scores the run's trained weights instead of its moving average, so an arm that differs
  from another by it alone reuses that one's run). The first arm is the base.
- Pairing: on a seed every arm trains on the same simulated world (`seed` is the world's and the run's: the
  same initial weights and data order), stops at the same `--steps` (comparable across machines) or
  `--minutes` (not), and is scored on the same `--val-scenes`.
- `--jobs` runs that many trainings at once, one torch thread each (one a core).
- Writes OUT/ablation.md: per arm and the baselines, each metric's mean over seeds; then per arm the paired
  difference against the base (mean, sample standard deviation, and in how many seeds the arm is better),
  OUT/ablation.json (every score of every seed, the command, the machine) and OUT/ablation.png (the paired
  differences, a dot a seed). `--reuse` keeps the runs that ended within the same budget (an interrupted
  ablation with the same flags, or one with more arms). `--pair ARM:BASE` adds the paired differences of
  ARM against another arm.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import ctypes
import dataclasses
import json
import logging
import math
import multiprocessing
import os
import shlex
import signal
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

from ofmpnet import timing
from ofmpnet.atomic import atomic_path
from ofmpnet.checkpoint import read_checkpoint
from ofmpnet.data.womd import split_glob
from ofmpnet.evaluate import REPORTED_BASELINES, evaluate_models
from ofmpnet.inference import WEIGHTS
from ofmpnet.metrics import METRICS, Metric
from ofmpnet.run_config import load_run_config
from ofmpnet.signals import Interrupted
from ofmpnet.sim.writer import write_dataset
from ofmpnet.training import last_checkpoint, train

DEFAULT_CONFIG = "small/ofmpnet_swin_t"
BASELINE_ARMS = tuple(f"({name})" for name in REPORTED_BASELINES)  # how the baselines' rows are named


@dataclasses.dataclass(frozen=True)
class Arm:
    """One arm: a config, its overrides, and which of its checkpoint's weights are scored."""

    name: str
    config: str
    overrides: tuple[str, ...]
    weights: str = "ema"
    run: str = ""  # its run's name: that of the first arm with its run key (`with_runs`)

    @property
    def run_key(self) -> tuple[str, tuple[str, ...]]:
        """What its training depends on: arms that share it share one run a seed."""
        return self.config, self.overrides


def parse_arm(tokens: list[str], default_config: str) -> Arm:
    """`NAME [key=value ...]` -> an Arm; `config=` and `weights=` are the tool's own keys."""
    name, *pairs = tokens
    if "=" in name or "/" in name or name.startswith("("):
        raise ValueError(f"{name!r} is not an arm's name: it comes first, without '=', '/' or a leading '('")
    config, weights, overrides = default_config, "ema", []
    for pair in pairs:
        key, separator, value = pair.partition("=")
        if not separator:
            raise ValueError(f"arm {name}: {pair!r} is not key=value")
        if key == "config":
            config = value
        elif key == "weights":
            if value not in WEIGHTS:
                raise ValueError(f"arm {name}: weights={value}, not one of {', '.join(WEIGHTS)}")
            weights = value
        else:
            overrides.append(pair)
    return Arm(name, config, tuple(sorted(overrides)), weights)


def with_runs(arms: list[Arm]) -> list[Arm]:
    """The arms with their runs named: arms that train alike share the first one's run."""
    return [dataclasses.replace(arm, run=next(other.name for other in arms if other.run_key == arm.run_key))
            for arm in arms]


PR_SET_PDEATHSIG = 1  # prctl(2): the signal a process gets when its parent dies
DONE = "ablation_done.json"  # in a run or data folder: what it was made of (what --reuse compares)


def _die_with_the_parent() -> None:
    """A worker's initializer: on Linux, SIGTERM when the ablation's process dies (the run saves and stops, as
    `ofmpnet train` does on SIGTERM, and `_train_one` then exits), so that no orphan trains on into a folder
    that a rerun uses."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def _exit_if_orphaned(parent: int) -> None:
    if os.getppid() != parent:
        os._exit(1)


def _train_one(config_name: str, overrides: list[str], budget: dict[str, Any], parent: int) -> str:
    """A training job in a worker process of one torch thread, Lightning's INFO lines off; returns its run
    folder, marked done with what it was trained on. A worker whose ablation (`parent`) is gone takes no
    further job."""
    _exit_if_orphaned(parent)
    torch.set_num_threads(1)
    logging.getLogger("lightning").setLevel(logging.WARNING)
    config = load_run_config(config_name, overrides)
    try:
        run_dir = train(config, overwrite=True, **budget)
    except Interrupted:
        _exit_if_orphaned(parent)
        raise
    _mark_done(run_dir, _made_of(config_name, overrides, budget))
    return str(run_dir)


def _made_of(config_name: str, overrides: list[str], budget: dict[str, Any]) -> dict[str, Any]:
    return {"config": config_name, "overrides": list(overrides), "budget": budget}


def _mark_done(folder: Path, made_of: dict[str, Any]) -> None:
    with atomic_path(folder / DONE) as temporary:
        temporary.write_text(json.dumps(made_of))


def _done(folder: Path, made_of: dict[str, Any]) -> bool:
    """Whether `folder` was finished from what `made_of` says (a run cut short, or of another config, arm or
    budget, was not; nor data of other sizes)."""
    try:
        return json.loads((folder / DONE).read_text()) == made_of
    except (OSError, ValueError):
        return False


def _overrides(arm: Arm, seed: int, out: Path) -> list[str]:
    """The run config's overrides of an arm's run on a seed: its own, then where it reads and writes, its seed,
    and no validation, pictures or progress bar (the scores come after)."""
    return [*arm.overrides, f"name={arm.run}_s{seed}", f"out_dir={out / 'runs'}",
            f"data.root={out / 'data' / f'seed_{seed}'}", f"seed={seed}", "data.num_workers=0", "trainer.num_images=0",
            "trainer.progress_bar=false", "trainer.val_every_n_epochs=1000000"]


def train_all(arms: list[Arm], seeds: list[int], out: Path, budget: dict[str, Any], jobs: int,
              reuse: bool) -> dict[tuple[str, int], Path]:
    """(run name, seed) -> its last checkpoint, training what is missing, `jobs` at a time."""
    runs: dict[tuple[str, int], tuple[Arm, Path]] = {}
    for arm in arms:
        for seed in seeds:
            runs.setdefault((arm.run, seed), (arm, out / "runs" / f"{arm.run}_s{seed}"))
    todo = {(name, seed): arm for (name, seed), (arm, run_dir) in runs.items()
            if not (reuse and _done(run_dir, _made_of(arm.config, _overrides(arm, seed, out), budget)))}
    print(f"{len(runs)} runs, {len(runs) - len(todo)} reused, {len(todo)} to train, {jobs} at a time", flush=True)
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(max_workers=jobs, mp_context=context,
                                                initializer=_die_with_the_parent) as pool:
        futures = {pool.submit(_train_one, arm.config, _overrides(arm, seed, out), budget, os.getpid()): (name, seed)
                   for (name, seed), arm in todo.items()}
        for done, future in enumerate(concurrent.futures.as_completed(futures), start=1):
            name, seed = futures[future]
            future.result()
            print(f"  [{done}/{len(futures)}] trained {name} on seed {seed}", flush=True)
    return {key: last_checkpoint(run_dir) for key, (_, run_dir) in runs.items()}


def score_seed(arms: list[Arm], seed: int, checkpoints: dict[tuple[str, int], Path], data: Path
               ) -> dict[str, dict[str, Any]]:
    """Arm name (and the baselines') -> its row on the seed's validation scenes."""
    sources = [checkpoints[(arm.run, seed)] for arm in arms] + list(REPORTED_BASELINES)
    weights = [arm.weights for arm in arms] + ["ema"] * len(REPORTED_BASELINES)
    names = [arm.name for arm in arms] + list(BASELINE_ARMS)
    rows = evaluate_models(sources, split_glob(data, "validation"), names=names, weights=weights,
                           progress=True)
    steps = {arm.run: int(read_checkpoint(checkpoints[(arm.run, seed)])["global_step"]) for arm in arms}
    for arm, row in zip(arms, rows):
        row["steps"] = steps[arm.run]
    return {row["name"]: row for row in rows}


def paired(scores: dict[int, dict[str, dict[str, Any]]], name: str, base: str, metric: Metric) -> dict[str, Any]:
    """The paired difference `name` - `base` on `metric` over the seeds: mean, sample standard deviation
    (0 for one seed), the per-seed values, and in how many seeds `name` is better."""
    differences = [rows[name][metric.key] - rows[base][metric.key] for rows in scores.values()]
    better = sum((value > 0) if metric.higher_is_better else (value < 0) for value in differences)
    spread = statistics.stdev(differences) if len(differences) > 1 else 0.0
    return {"mean": statistics.fmean(differences), "std": spread, "per_seed": differences, "better": better,
            "seeds": len(differences)}


def cell(difference: dict[str, Any]) -> str:
    """A paired difference as `+x ± y (k/n)`: mean ± sample standard deviation, and in k of n seeds better."""
    return f"{difference['mean']:+.4f} ± {difference['std']:.4f} ({difference['better']}/{difference['seeds']})"


def report(arms: list[Arm], scores: dict[int, dict[str, dict[str, Any]]], header: str,
           pairs: list[tuple[str, str]] = ()) -> str:
    """The markdown: means per arm and baseline, then the paired differences against the base arm, then those
    of the other `pairs` (arm, its base)."""
    names = [arm.name for arm in arms] + list(BASELINE_ARMS)
    lines = [header, "", "Means over the seeds:", "",
             "| arm | " + " | ".join(metric.label for metric in METRICS) + " | steps |",
             "| --- |" + " ---: |" * (len(METRICS) + 1)]
    for name in names:
        means = [statistics.fmean(rows[name][metric.key] for rows in scores.values()) for metric in METRICS]
        steps = [rows[name].get("steps") for rows in scores.values()]
        lines.append(f"| {name} | " + " | ".join(f"{value:.4f}" for value in means)
                     + f" | {'-' if steps[0] is None else '/'.join(str(step) for step in steps)} |")
    base = arms[0].name
    lines += ["", f"Paired against `{base}`: arm - base, mean ± sample standard deviation over the seeds, and "
                  f"(k/n) in k of the n seeds the arm is better (lower EPE, higher otherwise):", "",
              *_paired_table(scores, "arm", [(name, base, name) for name in names[1:]])]
    if pairs:
        lines += ["", "Other pairs, the same way:", "",
                  *_paired_table(scores, "arm - base", [(name, other, f"{name} - {other}") for name, other in pairs])]
    return "\n".join(lines) + "\n"


def _paired_table(scores: dict[int, dict[str, dict[str, Any]]], heading: str,
                  pairs: list[tuple[str, str, str]]) -> list[str]:
    """Markdown lines: a row per (arm, its base, the row's label) of each metric's paired difference."""
    lines = [f"| {heading} | " + " | ".join(metric.label for metric in METRICS) + " |",
             "| --- |" + " --- |" * len(METRICS)]
    for name, base, label in pairs:
        lines.append(f"| {label} | " + " | ".join(cell(paired(scores, name, base, metric)) for metric in METRICS)
                     + " |")
    return lines


def plot(arms: list[Arm], scores: dict[int, dict[str, dict[str, Any]]], path: Path) -> None:
    """One panel a metric: each arm's paired difference against the base, a dot a seed, a bar at the mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [arm.name for arm in arms[1:]] + list(BASELINE_ARMS)
    columns = 4
    rows = math.ceil(len(METRICS) / columns)
    figure, axes = plt.subplots(rows, columns, figsize=(4 * columns, 0.5 * len(names) * rows + 2), squeeze=False)
    for axis, metric in zip(axes.flat, METRICS):
        for position, name in enumerate(names):
            difference = paired(scores, name, arms[0].name, metric)
            axis.scatter(difference["per_seed"], [position] * difference["seeds"], s=14, color="tab:blue")
            axis.plot([difference["mean"]] * 2, [position - 0.3, position + 0.3], color="black")
        axis.axvline(0, color="grey", linewidth=0.8)
        axis.set_yticks(range(len(names)), names, fontsize=7)
        axis.set_title(f"{metric.label} ({'higher' if metric.higher_is_better else 'lower'} is better)", fontsize=8)
    for axis in list(axes.flat)[len(METRICS):]:
        axis.axis("off")
    figure.suptitle(f"paired against {arms[0].name}: a dot a seed, a bar at the mean", fontsize=9)
    figure.tight_layout()
    with atomic_path(path) as temporary:
        figure.savefig(temporary, format="png", dpi=110)
    plt.close(figure)


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text} is not a positive whole number")
    return value


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, list[Arm], list[tuple[str, str]], list[int]]:
    """The flags, the arms (runs named), the extra pairs and the seeds; a usage error for bad ones."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--config", default=DEFAULT_CONFIG, help=f"the arms' config (default: {DEFAULT_CONFIG})")
    parser.add_argument("--arm", nargs="+", action="append", required=True, metavar="NAME_OR_KEY=VALUE",
                        help="an arm and its overrides; repeatable, the first is the base")
    parser.add_argument("--seeds", default="0,1,2", help="world (and training) seeds, comma-separated")
    budget = parser.add_mutually_exclusive_group(required=True)
    budget.add_argument("--steps", type=_positive_int, help="training steps per run (comparable across machines)")
    budget.add_argument("--minutes", type=float, help="training wall-clock minutes per run")
    parser.add_argument("--train-scenes", type=_positive_int, default=600)
    parser.add_argument("--val-scenes", type=_positive_int, default=200)
    parser.add_argument("--jobs", type=_positive_int, default=len(os.sched_getaffinity(0)),
                        help="trainings at once, one torch thread each (default: one a core)")
    parser.add_argument("--pair", action="append", default=[], metavar="ARM:BASE",
                        help="a paired difference to report besides those against the first arm; repeatable")
    parser.add_argument("--reuse", action="store_true",
                        help="keep the runs (and data) in OUT made as these flags would make them")
    args = parser.parse_args(argv)
    try:
        arms = with_runs([parse_arm(tokens, args.config) for tokens in args.arm])
        seeds = [int(part) for part in args.seeds.split(",") if part]
    except ValueError as error:
        parser.error(str(error))
    if len({arm.name for arm in arms}) != len(arms) or len(arms) < 2 or not seeds:
        parser.error("give at least two arms, each its own name, and a seed")
    if args.minutes is not None and not args.minutes > 0:
        parser.error("--minutes must be more than 0")
    pairs = [tuple(pair.split(":", 1)) for pair in args.pair]
    known = {arm.name for arm in arms} | set(BASELINE_ARMS)
    if any(len(pair) != 2 or not set(pair) <= known for pair in pairs):
        parser.error(f"--pair takes ARM:BASE of the arms ({', '.join(sorted(known))})")
    return args, arms, pairs, seeds


def simulate(out: Path, seeds: list[int], train_scenes: int, val_scenes: int, reuse: bool) -> None:
    """Each seed's world into OUT/data/seed_S (kept with `reuse` where made with these sizes)."""
    for seed in seeds:
        data = out / "data" / f"seed_{seed}"
        made_of = {"seed": seed, "training": train_scenes, "validation": val_scenes}
        if reuse and _done(data, made_of):
            continue
        for split, scenes, shards in (("training", train_scenes, 4), ("validation", val_scenes, 2)):
            write_dataset(data, seed=seed, num_scenes=scenes, shards=min(shards, scenes), splits=[split],
                          overwrite=True)
        _mark_done(data, made_of)


def main(argv: list[str] | None = None) -> int:
    args, arms, pairs, seeds = parse_args(argv)
    started = time.monotonic()
    simulate(args.out, seeds, args.train_scenes, args.val_scenes, args.reuse)
    bound = {"max_steps": args.steps} if args.steps is not None else {"max_time": f"{args.minutes * 60:g}s"}
    checkpoints = train_all(arms, seeds, args.out, bound, args.jobs, args.reuse)
    scores = {seed: score_seed(arms, seed, checkpoints, args.out / "data" / f"seed_{seed}") for seed in seeds}

    command = " ".join(shlex.quote(part) for part in ["tools/ablate.py", *(argv if argv is not None else sys.argv[1:])])
    machine = timing.machine()
    budget_words = f"{args.steps} steps" if args.steps is not None else f"{args.minutes:g} minutes"
    header = (f"# Ablation: {budget_words} a run, seeds {', '.join(map(str, seeds))}\n\n`{command}`; "
              f"{args.train_scenes} training and {args.val_scenes} validation scenes a seed; {machine['cpu']}, "
              f"{machine['cores_used']} of {machine['cpu_count']} cores, {args.jobs} "
              f"{'runs' if args.jobs > 1 else 'run'} at a time, one torch thread each; torch {machine['torch']}.")
    text = report(arms, scores, header, pairs)
    args.out.mkdir(parents=True, exist_ok=True)
    payload = {"command": command, "machine": machine, "budget": bound, "seeds": seeds, "pairs": pairs,
               "arms": [dataclasses.asdict(arm) for arm in arms],
               "scores": {str(seed): {name: {key: value for key, value in row.items() if key != "per_waypoint"}
                                      for name, row in rows.items()} for seed, rows in scores.items()}}
    for path, content in ((args.out / "ablation.md", text),
                          (args.out / "ablation.json", json.dumps(payload, indent=2))):
        with atomic_path(path) as temporary:
            temporary.write_text(content)
    plot(arms, scores, args.out / "ablation.png")
    print(text)
    print(json.dumps({"table": str(args.out / "ablation.md"), "minutes": round((time.monotonic() - started) / 60, 1)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
