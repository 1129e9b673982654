"""The `ofmpnet` command line, run as a user would."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ofmpnet.cli import main
from ofmpnet.data import write_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.grids import TRAINING_KEYS, build_grids
from ofmpnet.task import TaskConfig


def test_grids_command_writes_one_npz_per_scenario(tmp_path, capsys):
    scenes = [random_scene(seed) for seed in (21, 22)]
    write_scenes(tmp_path / "scenes.tfrecord", scenes)
    (tmp_path / "task.yaml").write_text(
        "task:\n  grid_height_cells: 128\n  grid_width_cells: 128\n  sdc_y_in_grid: 96\n  sdc_x_in_grid: 64\n"
    )
    code = main([
        "grids", str(tmp_path / "*.tfrecord"), "--task", str(tmp_path / "task.yaml"),
        "--out", str(tmp_path / "out"), "--keys", "training", "--quiet",
    ])
    assert code == 0
    assert json.loads(capsys.readouterr().out) == {"written": 2, "skipped": 0, "out": str(tmp_path / "out")}
    config = TaskConfig.from_yaml(tmp_path / "task.yaml")
    for scene in scenes:
        with np.load(tmp_path / "out" / f"{scene.scenario_id}.npz") as written:
            assert sorted(written.files) == sorted(TRAINING_KEYS)
            expected = build_grids(scene, config, TRAINING_KEYS).to_numpy(0)
            for key in TRAINING_KEYS:
                np.testing.assert_array_equal(written[key], expected[key], err_msg=key)
    assert not list((tmp_path / "out").glob(".*")), "no temporary files may be left behind"


def test_grids_command_reports_bad_input(tmp_path, capsys, womd_dir):
    (tmp_path / "broken.tfrecord").write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00garbage")
    code = main([
        "grids", str(tmp_path / "broken.tfrecord"), "--task", str(womd_dir / "challenge_config.textproto"),
        "--out", str(tmp_path / "out"), "--quiet",
    ])
    assert code == 2
    error = capsys.readouterr().err
    assert "broken.tfrecord" in error and "record 0" in error
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_metrics_command_prints_the_golden_perfect_scores(tmp_path, capsys, womd_dir):
    golden = np.load(womd_dir / "golden" / "one_example_challenge_grids.npz")
    truth = {key: golden[key] for key in golden.files if key.startswith("waypoint/vehicles/")}
    np.savez(tmp_path / "truth.npz", **truth)
    np.savez(
        tmp_path / "pred.npz",
        observed_occupancy=truth["waypoint/vehicles/observed_occupancy"],
        occluded_occupancy=truth["waypoint/vehicles/occluded_occupancy"],
        flow=truth["waypoint/vehicles/flow"],
    )
    code = main([
        "metrics", "--truth", str(tmp_path / "truth.npz"), "--pred", str(tmp_path / "pred.npz"),
        "--task", str(womd_dir / "challenge_config.textproto"),
    ])
    assert code == 0
    metrics = json.loads(capsys.readouterr().out)
    expected = json.loads((womd_dir / "golden" / "one_example_challenge_metrics.json").read_text())["perfect"]
    for name, value in expected.items():
        assert abs(metrics[name] - value) <= 1e-5, name


def test_errors_are_one_line_unless_debug(tmp_path, capsys):
    from ofmpnet.errors import MetricsError

    config = Path(__file__).resolve().parents[1] / "configs" / "challenge.yaml"
    args = ["metrics", "--truth", str(tmp_path / "none.npz"), "--pred", str(tmp_path / "none.npz"), "--task",
            str(config)]
    assert main(args) == 2
    assert "none.npz: not a readable npz file" in capsys.readouterr().err
    with pytest.raises(MetricsError, match="none.npz"):
        main(["--debug", *args])


def test_a_bug_shows_its_traceback_not_one_line(tmp_path, monkeypatch):
    """Only user errors (OfmpnetError, OSError) become one line; a ValueError from inside is a bug."""
    def bug(cls, path):
        raise ValueError("an internal mistake")

    monkeypatch.setattr(TaskConfig, "load", classmethod(bug))
    with pytest.raises(ValueError, match="an internal mistake"):
        main(["grids", str(tmp_path / "none.tfrecord"), "--task", "x.yaml", "--out", str(tmp_path)])


@pytest.mark.parametrize("command", ["evaluate", "predict", "visualize"])
def test_a_checkpoint_named_like_a_model_is_read_as_a_file(command, tmp_path, monkeypatch, capsys):
    """`--checkpoint cv` is the file ./cv, not the registered baseline, in every command that takes one."""
    monkeypatch.chdir(tmp_path)
    Path("cv").write_bytes(b"not a checkpoint")
    Path("empty.tfrecord").write_bytes(b"")
    extra = {"evaluate": [], "predict": ["--out", "out"], "visualize": ["--out", "out"]}[command]
    assert main([command, "--checkpoint", "cv", "--data", "empty.tfrecord", *extra]) == 2
    err = capsys.readouterr().err
    assert "checkpoint cv is unreadable (truncated, corrupt, or not a checkpoint)" in err
    assert "weights_only" not in err  # torch's advice to load it as code is not passed on
