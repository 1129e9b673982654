"""`ofmpnet simulate` run as a user would: writing a data set, describing it, refusing bad arguments."""

from __future__ import annotations

import contextlib
import json

import pytest

from ofmpnet.cli import main
from ofmpnet.data import read_scenes


def test_simulate_writes_a_dataset_and_describes_it(tmp_path, capsys):
    out = tmp_path / "world"
    code = main([
        "simulate", "--out", str(out), "--scenes", "2", "--seed", "1", "--splits", "validation,testing", "--quiet"
    ])
    assert code == 0
    assert json.loads(capsys.readouterr().out) == {
        "written": {"validation": 2, "testing": 2}, "out": str(out), "format": "tf_example"}
    assert (out / "tf_example" / "validation" / "validation_tfexample.tfrecord-00000-of-00001").is_file()
    assert len((out / "occupancy_flow_challenge" / "testing_scenario_ids.txt").read_text().split()) == 2
    assert main(["simulate", "--stats", str(out), "--real", str(out / "tf_example" / "testing" / "*")]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["synthetic"]["scenes"] == figures["real"]["scenes"] == 2
    assert figures["real"]["moving_vehicles_within_8s"]["counted"] == 0  # the testing split has no future
    assert abs(sum(figures["synthetic"]["speed_histogram"]["share"]) - 1) < 1e-3


@pytest.mark.parametrize("arguments, message", [
    (["--scenes", "2"], "needs --out and --scenes"),
    (["--out", "X", "--scenes", "2", "--shards", "3"], "3 shards for 2 scenes"),
    (["--out", "X", "--scenes", "2", "--splits", "train"], "unknown or no splits"),
    (["--out", "X", "--scenes", "0"], "argument --scenes: must be at least 1, got 0"),
])
def test_simulate_rejects_bad_arguments(tmp_path, capsys, arguments, message):
    arguments = [str(tmp_path / a) if a == "X" else a for a in arguments]
    argparse_refuses = "needs" in message or message.startswith("argument")
    with pytest.raises(SystemExit) if argparse_refuses else contextlib.nullcontext() as usage:
        assert main(["simulate", *arguments, "--quiet"]) == 2
    assert usage is None or usage.value.code == 2  # a usage error exits as argparse's do
    assert message in capsys.readouterr().err


def test_a_used_folder_is_refused_and_overwrite_replaces_only_what_a_simulation_wrote(tmp_path, capsys):
    out = tmp_path / "world"
    first = ["simulate", "--out", str(out), "--scenes", "4", "--shards", "2", "--splits", "validation", "--quiet"]
    assert main(first) == 0
    (out / "notes.txt").write_text("mine")
    again = ["simulate", "--out", str(out), "--scenes", "2", "--seed", "9", "--splits", "validation", "--quiet"]
    assert main(again) == 2
    err = capsys.readouterr().err
    assert "already holds a data set of these splits (" in err and "validation_tfexample.tfrecord-00000-of-00002" in err
    assert "--overwrite to replace those files" in err
    assert len(list((out / "tf_example" / "validation").iterdir())) == 2  # nothing was written or removed
    assert main([*again, "--overwrite"]) == 0
    shards = sorted(path.name for path in (out / "tf_example" / "validation").iterdir())
    assert shards == ["validation_tfexample.tfrecord-00000-of-00001"]  # the earlier run's shards are gone
    ids = (out / "occupancy_flow_challenge" / "validation_scenario_ids.txt").read_text().split()
    scenes = read_scenes(str(out / "tf_example" / "validation" / "*"))
    assert sorted(scene.scenario_id for scene in scenes) == sorted(ids)  # the id list is this run's
    assert (out / "notes.txt").read_text() == "mine"  # what a simulation does not write is left alone
