"""The `ofmpnet` command line, run as a user would."""

from __future__ import annotations

import json
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest
import torch

import ofmpnet
from ofmpnet.cli import main, parse_args
from ofmpnet.configs import ROOT as BUILTIN_CONFIGS
from ofmpnet.data import write_scenes
from ofmpnet.data.random_scenes import random_scene
from ofmpnet.errors import MetricsError
from ofmpnet.grids import TRAINING_KEYS, build_grids
from ofmpnet.task import TaskConfig

REPO = Path(__file__).resolve().parents[1]
CHALLENGE_YAML = BUILTIN_CONFIGS / "challenge.yaml"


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
    args = ["metrics", "--truth", str(tmp_path / "none.npz"), "--pred", str(tmp_path / "none.npz"), "--task",
            str(CHALLENGE_YAML)]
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


def _one_line_error(argv: list[str], capsys) -> str:
    """Runs a mistake through the CLI: exit status 2, no traceback, one error line; returns that line."""
    try:
        code = main(argv)
    except SystemExit as usage:  # argparse's way: the usage, then the error line
        code = usage.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if "error:" in line]
    assert len(errors) == 1, err
    return errors[0]


def _record(tmp_path: Path) -> str:
    write_scenes(tmp_path / "scenes.tfrecord", [random_scene(31)])
    return str(tmp_path / "scenes.tfrecord")


@pytest.mark.skipif(torch.cuda.is_available(), reason="the mistake is asking for CUDA where there is none")
@pytest.mark.parametrize("command", ["grids", "evaluate", "visualize", "predict"])
def test_a_device_this_machine_lacks_is_one_line(command, tmp_path, capsys):
    record = _record(tmp_path)
    source = {"grids": [record, "--task", str(CHALLENGE_YAML), "--out", str(tmp_path / "out")],
              "evaluate": ["--model", "cv", "--data", record],
              "visualize": ["--model", "cv", "--data", record, "--out", str(tmp_path / "out")],
              "predict": ["--model", "cv", "--data", record, "--out", str(tmp_path / "out")]}[command]
    line = _one_line_error([command, *source, "--device", "cuda"], capsys)
    assert "--device cuda: this machine (or this torch build) has no CUDA device" in line
    line = _one_line_error([command, *source, "--device", "gpu"], capsys)
    assert "--device gpu: not a torch device (cpu, cuda, cuda:1, ... or auto)" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="the mistake is asking for a GPU where there is none")
def test_training_mistakes_are_one_line(tmp_path, capsys, sim_dataset):
    config = ["--config", str(BUILTIN_CONFIGS / "small.yaml"), f"data.root={sim_dataset}", f"out_dir={tmp_path}"]
    line = _one_line_error(["train", *config, "--devices", "0"], capsys)
    assert "argument --devices: a device count is at least 1; device 0 alone is written '0,'" in line
    line = _one_line_error(["train", *config, "trainer.accelerator=gpu"], capsys)
    assert "trainer.accelerator=gpu: this machine (or this torch build) has no CUDA device; use " in line


def test_a_checkpoint_naming_another_model_is_one_line(tmp_path, capsys, small_checkpoint):
    checkpoint = torch.load(small_checkpoint, weights_only=True)
    checkpoint["hyper_parameters"]["model"] = {"name": "ofmpnet_unext", "preset": "small",
                                               "overrides": {"present_skip": True}}
    torch.save(checkpoint, tmp_path / "other.ckpt")
    line = _one_line_error(["evaluate", "--checkpoint", str(tmp_path / "other.ckpt"), "--data", _record(tmp_path)],
                           capsys)
    assert "other.ckpt names model 'ofmpnet_unext' with options ['present_skip'] that it does not take" in line


def test_debug_after_the_subcommand_shows_the_traceback(tmp_path):
    args = ["metrics", "--truth", str(tmp_path / "none.npz"), "--pred", str(tmp_path / "none.npz"),
            "--task", str(CHALLENGE_YAML)]
    with pytest.raises(MetricsError, match="none.npz"):
        main([*args, "--debug"])


def test_version(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out == f"ofmpnet {version('ofmpnet')}\n" == f"ofmpnet {ofmpnet.__version__}\n"


def test_a_closed_pipe_ends_quietly():
    """A reader that goes away (`| head`) before the command writes: no error message, no traceback."""
    process = subprocess.Popen([sys.executable, "-m", "ofmpnet.cli", "models", "cv", "--quick", "--json", "--quiet"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    process.stdout.close()
    err = process.stderr.read().decode()
    assert process.wait(timeout=120) == 1
    assert "Broken pipe" not in err and "Traceback" not in err, err


@pytest.mark.parametrize("mistake", ["empty id list", "no listed scene", "model option", "model value"])
def test_selection_and_option_mistakes_are_one_line(mistake, tmp_path, capsys, sim_dataset):
    data = str(sim_dataset / "tf_example" / "validation" / "*")
    (tmp_path / "empty.txt").write_text("")
    (tmp_path / "other.txt").write_text("not-in-the-data\n")
    argv, message = {
        "empty id list": (["evaluate", "--model", "cv", "--data", data, "--scenario-ids", str(tmp_path / "empty.txt")],
                          "scenario-id list"),
        "no listed scene": (["visualize", "--model", "cv", "--preset", "small", "--data", data, "--out",
                             str(tmp_path / "viz"), "--scenario-ids", str(tmp_path / "other.txt")],
                            "none of the 1 listed scenario ids is in"),
        "model option": (["train", "--config", str(BUILTIN_CONFIGS / "small.yaml"), f"data.root={sim_dataset}",
                          f"out_dir={tmp_path}", "model.name=ofmpnet_unext", "model.overrides.no_such_option=1"],
                         f"{BUILTIN_CONFIGS / 'small.yaml'}: model 'ofmpnet_unext' cannot be built with "
                         "{'no_such_option': 1}"),
        "model value": (["train", "--config", str(BUILTIN_CONFIGS / "small.yaml"), f"data.root={sim_dataset}",
                         f"out_dir={tmp_path}", "model.name=ofmpnet_swin_t", "model.overrides.embed_dim=-3"],
                        "cannot be built with {'embed_dim': -3}: Trying to create tensor with negative dimension"),
    }[mistake]
    assert message in _one_line_error(argv, capsys)


def test_overrides_go_anywhere_on_the_line_and_never_into_resume(tmp_path, monkeypatch):
    args = parse_args(["train", "--config", "small/ofmpnet_swin_t", "a.b=1", "--max-steps", "2", "name=zz"])
    assert (args.overrides, args.max_steps, args.resume) == (["a.b=1", "name=zz"], 2, False)
    args = parse_args(["train", "--config", "small/ofmpnet_swin_t", "--resume", "data.val_scenes=2", "seed=3"])
    assert (args.resume, args.overrides) == (True, ["data.val_scenes=2", "seed=3"])
    monkeypatch.chdir(tmp_path)
    (tmp_path / "epoch=3-step=9.ckpt").write_bytes(b"")  # Lightning's checkpoint names hold '=': a path wins
    args = parse_args(["train", "--config", "small/ofmpnet_swin_t", "--resume", "epoch=3-step=9.ckpt", "seed=3"])
    assert (args.resume, args.overrides) == ("epoch=3-step=9.ckpt", ["seed=3"])
    with pytest.raises(SystemExit):  # a word that is neither is still refused
        parse_args(["train", "--config", "small/ofmpnet_swin_t", "--max-steps", "2", "stray"])


def test_train_prints_one_clean_log(tmp_path, sim_dataset):
    """As a user sees it, in a process of its own: Lightning's INFO lines once each (not again through the
    root logger), no tips, no third-party warnings, one line for the model, fresh and resumed."""
    args = ["train", "--config", "small/ofmpnet_swin_t", "--max-steps", "2", f"data.root={sim_dataset}",
            "data.batch_size=2", "data.num_workers=0", f"out_dir={tmp_path}", "name=log", "trainer.num_images=0"]
    for argv in (args, [*args[:4], "3", *args[5:], "--resume"]):
        result = subprocess.run([sys.executable, "-m", "ofmpnet.cli", *argv], capture_output=True, text=True,
                                timeout=300)
        log = result.stdout + result.stderr
        assert result.returncode == 0, log
        lines = [line.strip() for line in log.replace("\r", "\n").splitlines() if line.strip()]
        said = [line for line in lines if line.startswith("INFO")]
        assert said and len(said) == len(set(said)), said
        assert not any("Tip:" in line or "Warning" in line or ".py:" in line for line in lines), lines
        assert "ofmpnet_swin_t (small): 1.53 M parameters, training into" in log and "┃" not in log
