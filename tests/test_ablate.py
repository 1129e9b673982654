"""tools/ablate.py end to end on a tiny world and budget: arms that share a run train once, every arm is scored
on every seed beside the baselines, and the paired differences are those of the scores."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
from pathlib import Path

import pytest
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import ablate  # noqa: E402  (a script of tools/, imported for its helpers)


def test_arms_parse_and_share_their_runs():
    base, ema, other = ablate.with_runs([
        ablate.parse_arm(["base", "trainer.ema_decay=0.9", "weights=trained"], "small/ofmpnet_swin_t"),
        ablate.parse_arm(["ema", "trainer.ema_decay=0.9"], "small/ofmpnet_swin_t"),
        ablate.parse_arm(["unext", "config=small/ofmpnet_unext", "trainer.ema_decay=0.9"], "small/ofmpnet_swin_t"),
    ])
    assert (base.weights, ema.weights, base.run, ema.run, other.run) == ("trained", "ema", "base", "base", "unext")
    assert other.config == "small/ofmpnet_unext" and other.overrides == ("trainer.ema_decay=0.9",)
    for tokens, message in ((["bad", "loss.flow_weight"], "not key=value"), (["bad", "weights=raw"], "weights=raw"),
                            (["(cv)"], "not an arm's name"), (["a/b"], "not an arm's name")):
        with pytest.raises(ValueError, match=message):
            ablate.parse_arm(tokens, "small/ofmpnet_swin_t")


@pytest.mark.parametrize("flags", [["--steps", "0"], ["--steps", "2", "--seeds", "x"], ["--minutes", "-1"],
                                   ["--steps", "2", "--pair", "a:nobody"], ["--steps", "2", "--arm", "a"]])
def test_bad_flags_are_usage_errors(flags, capsys):
    with pytest.raises(SystemExit) as stop:
        ablate.parse_args(["--out", "unused", "--arm", "a", "--arm", "b", "loss.flow_weight=1", *flags])
    assert stop.value.code == 2 and "error:" in capsys.readouterr().err


def test_ablation_trains_each_run_once_and_pairs_the_scores(tmp_path: Path):
    out = tmp_path / "ablation"
    command = [sys.executable, "tools/ablate.py", "--out", str(out), "--seeds", "1,2", "--steps", "2",
               "--train-scenes", "6", "--val-scenes", "4", "--jobs", "2",
               "--arm", "base", "trainer.ema_decay=0.9", "weights=trained", "data.batch_size=2",
               "--arm", "ema", "trainer.ema_decay=0.9", "data.batch_size=2",
               "--arm", "no_time_weights", "loss.time_weighting=none", "data.batch_size=2",
               "--pair", "no_time_weights:ema"]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert sorted(path.name for path in (out / "runs").iterdir()) == [
        "base_s1", "base_s2", "no_time_weights_s1", "no_time_weights_s2"]  # ema is base's run, scored averaged
    report = json.loads((out / "ablation.json").read_text())
    assert report["budget"] == {"max_steps": 2} and report["seeds"] == [1, 2]
    rows = {int(seed): value for seed, value in report["scores"].items()}
    expected = ["base", "ema", "no_time_weights", "(cv)", "(cv_halo)", "(cv_lanes)", "(cv_follow)"]
    assert all(list(value) == expected for value in rows.values())
    assert all(value[arm]["steps"] == 2 and value[arm]["num_scenes"] == 4 for value in rows.values()
               for arm in ("base", "ema", "no_time_weights"))
    assert rows[1]["base"]["vehicles_flow_epe"] != rows[1]["ema"]["vehicles_flow_epe"]  # the average differs
    differences = [rows[seed]["no_time_weights"]["vehicles_flow_epe"] - rows[seed]["base"]["vehicles_flow_epe"]
                   for seed in (1, 2)]
    better = sum(difference < 0 for difference in differences)
    expected = f"{statistics.fmean(differences):+.4f} ± {statistics.stdev(differences):.4f} ({better}/2)"
    table = (out / "ablation.md").read_text()
    line = next(line for line in table.splitlines() if line.startswith("| no_time_weights |")
                and "±" in line)
    assert line.split(" | ")[5] == expected  # EPE, the fifth metric
    assert report["pairs"] == [["no_time_weights", "ema"]] and "| no_time_weights - ema | " in table
    assert "| (cv) |" in table and "2 runs at a time, one torch thread each" in table
    with Image.open(out / "ablation.png") as image:
        assert image.format == "PNG" and image.size[0] > 400
    assert not list(out.glob(".*")), "no temporary files may be left behind"

    # One more arm with --reuse trains that arm alone; a run cut short (no done mark) is trained again.
    (out / "runs" / "no_time_weights_s2" / "ablation_done.json").unlink()
    again = subprocess.run([*command, "--arm", "flow_weight_1", "loss.flow_weight=1", "data.batch_size=2", "--reuse"],
                           cwd=REPO, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout[-3000:] + again.stderr[-3000:]
    assert "6 runs, 3 reused, 3 to train" in again.stdout
    rerun = json.loads((out / "ablation.json").read_text())["scores"]
    assert rerun["1"]["base"] == report["scores"]["1"]["base"]  # the reused run scores as before
