"""Nothing is lost: a full disk (a file-size limit: writes fail with EFBIG), SIGINT and SIGTERM, and a DataLoader
worker that dies end every command with one line, leave no partial file, and leave `train --resume` a checkpoint
to continue from as if nothing had happened."""

from __future__ import annotations

import contextlib
import os
import re
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from ofmpnet import inference
from ofmpnet.checkpoint import read_checkpoint
from ofmpnet.cli import main
from ofmpnet.commands import grids
from ofmpnet.configs import ROOT as BUILTIN_CONFIGS
from ofmpnet.inference import worker_error
from ofmpnet.sim import writer
from ofmpnet.training import OccupancyFlowModule

REPO = Path(__file__).resolve().parents[1]
CHALLENGE_YAML = BUILTIN_CONFIGS / "challenge.yaml"
METADATA = BUILTIN_CONFIGS / "submission.example.yaml"
SMALL = BUILTIN_CONFIGS / "small.yaml"
RATE = {signal.SIGINT: 130, signal.SIGTERM: 143}

pytestmark = pytest.mark.usefixtures("one_thread")


@contextlib.contextmanager
def file_size_limit(size: int) -> Iterator[None]:
    """`ulimit -f` for this process in the block: a write past `size` bytes fails with EFBIG (Python ignores
    SIGXFSZ, which would otherwise kill the process)."""
    assert signal.getsignal(signal.SIGXFSZ) == signal.SIG_IGN
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (size, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))


def _one_line(argv: list[str], capsys: pytest.CaptureFixture, status: int) -> str:
    """Runs a command that must fail: exit `status`, no traceback, one line of its own; returns that line."""
    code = main(argv)
    err = capsys.readouterr().err
    assert code == status, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith(f"ofmpnet {argv[0]}:")]
    assert len(lines) == 1, err
    return lines[0]


def _files(folder: Path) -> list[str]:
    """Every file under `folder`, relative, sorted: temporary files (`.NAME.*.tmp`) included."""
    return sorted(str(path.relative_to(folder)) for path in folder.rglob("*") if path.is_file())


def _assert_no_temporary_files(folder: Path) -> None:
    assert not [name for name in _files(folder) if name.endswith(".tmp")], _files(folder)


# A full disk: every command that writes.

def _predict_args(data: Path, out: Path) -> list[str]:
    return ["predict", "--model", "cv", "--data", str(data / "tf_example" / "testing" / "*"), "--out", str(out),
            "--metadata", str(METADATA), "--quiet"]


@pytest.mark.parametrize("command", ["simulate", "grids", "predict", "submit", "export"])
def test_a_full_disk_is_one_line_naming_the_file_and_leaves_nothing_partial(command, tmp_path, capsys, sim_dataset):
    out = tmp_path / "out"
    if command == "submit":  # the shards to pack, written before the disk fills
        assert main(_predict_args(sim_dataset, tmp_path / "shards")) == 0
    argv, path = {
        "simulate": (["simulate", "--out", str(out), "--scenes", "2", "--splits", "validation", "--quiet"],
                     out / "tf_example" / "validation" / "validation_tfexample.tfrecord-00000-of-00001"),
        "grids": (["grids", str(sim_dataset / "tf_example" / "validation" / "*"), "--task", str(CHALLENGE_YAML),
                   "--out", str(out), "--keys", "training", "--quiet"], out),
        "predict": (_predict_args(sim_dataset, out), out / "occupancy_flow_submission.binproto-00000-of-00002"),
        "submit": (["submit", str(tmp_path / "shards"), "--out", str(out / "submission.tar.gz")],
                   out / "submission.tar.gz"),
        "export": (["export", "--model", "cv", "--preset", "small", "--out", str(out / "cv.onnx")], out / "cv.onnx"),
    }[command]
    with file_size_limit(4096):
        line = _one_line(argv, capsys, 2)
    assert f"cannot write {path}" in line and "File too large" in line, line
    assert _files(out) == [], "nothing half-written, no temporary file"


def test_training_that_cannot_write_a_checkpoint_keeps_the_last_and_resumes(tmp_path, capsys, sim_dataset,
                                                                             straight_run):
    args = _train_args(tmp_path, sim_dataset, "full")
    assert main([*args, "--max-steps", "2"]) == 0
    last = tmp_path / "full" / "checkpoints" / "last.ckpt"
    # The logs fit, and so do the loader worker's shared-memory tensors (also files); the 18 MB checkpoint does not.
    with file_size_limit(8 << 20):
        line = _one_line([*args, "--max-steps", "5", "--resume"], capsys, 2)
    assert f"cannot write checkpoint {last}" in line, line
    assert f"{last} holds step 2: resume with ofmpnet train --config {SMALL}" in line, line
    assert line.endswith("--max-steps 5 --resume (--debug shows the traceback)"), line
    assert read_checkpoint(last)["global_step"] == 2
    _assert_no_temporary_files(tmp_path / "full")
    assert main([*args, "--max-steps", "5", "--resume"]) == 0
    _assert_same_weights(last, straight_run)


# Training: stopped by a signal or by a worker's death, then resumed.

STEPS = 5


def _train_args(tmp_path: Path, data: Path, name: str) -> list[str]:
    """The small Swin-T, quick: batch 1, one loader worker (so that it can die), no validation within 5 steps."""
    return ["train", "--config", str(SMALL), "model.name=ofmpnet_swin_t", f"name={name}", f"out_dir={tmp_path}",
            f"data.root={data}", "data.batch_size=1", "data.num_workers=1", "data.val_scenes=2",
            "trainer.num_images=0", "trainer.checkpoint_every_n_steps=2", "trainer.progress_bar=false"]


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory: pytest.TempPathFactory, sim_dataset: Path) -> Path:
    """The last.ckpt of an uninterrupted run of STEPS steps."""
    folder = tmp_path_factory.mktemp("straight")
    assert main([*_train_args(folder, sim_dataset, "straight"), "--max-steps", str(STEPS)]) == 0
    return folder / "straight" / "checkpoints" / "last.ckpt"


def _assert_same_weights(path: Path, reference: Path) -> None:
    import torch

    state, expected = read_checkpoint(path), read_checkpoint(reference)
    assert state["global_step"] == expected["global_step"] == STEPS
    for key, value in expected["state_dict"].items():
        assert torch.equal(state["state_dict"][key], value), key


def _during_step(monkeypatch: pytest.MonkeyPatch, step: int, action) -> None:
    """Calls `action()` in the training step that makes global step `step` + 1, before its forward."""
    original = OccupancyFlowModule.training_step

    def training_step(self, batch, batch_idx):
        if self.global_step == step:
            action()
        return original(self, batch, batch_idx)

    monkeypatch.setattr(OccupancyFlowModule, "training_step", training_step)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_stops_training_after_the_step_with_a_checkpoint_and_resume_is_exact(
        signum, tmp_path, capsys, monkeypatch, sim_dataset, straight_run):
    args = _train_args(tmp_path, sim_dataset, "stopped")
    _during_step(monkeypatch, 2, lambda: os.kill(os.getpid(), signum))  # mid-step 3, between saves
    line = _one_line([*args, "--max-steps", str(STEPS)], capsys, RATE[signum])
    last = tmp_path / "stopped" / "checkpoints" / "last.ckpt"
    assert line == (f"ofmpnet train: interrupted by {signum.name} after step 3, saved in {last}: resume with "
                    f"{' '.join(['ofmpnet', *args])} --max-steps {STEPS} --resume"), line
    assert read_checkpoint(last)["global_step"] == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handlers are the test's again
    _assert_no_temporary_files(tmp_path / "stopped")
    monkeypatch.undo()
    assert main([*args, "--max-steps", str(STEPS), "--resume"]) == 0
    _assert_same_weights(last, straight_run)


# torch words it "(pid 12) is killed by signal: Killed" when its SIGCHLD handler sees the death, "(pid(s) 12)
# exited unexpectedly" when it notices at the next batch instead (a race, or a handler that an earlier fit in the
# process removed), and lets the ConnectionResetError of a batch cut off mid-handover through as it is.
WORKER_DIED = (r"a data-loading worker process died \((DataLoader worker \(pid(\(s\))? \d+\) "
               r"(is killed by signal: Killed|exited unexpectedly)"
               r"|the batch it was handing over was cut off: (ConnectionResetError|EOFError): [^)]*)"
               r"\): killed, or short of memory \(fewer workers use less\)")


@pytest.mark.parametrize("raised", ["worker killed", "worker gone", "handover cut", "handover ended", "elsewhere"])
def test_worker_error_tells_a_dead_loader_worker_from_other_errors(raised):
    def raise_in(filename: str, statement: str) -> BaseException:
        try:
            exec(compile(statement, filename, "exec"))
        except BaseException as error:
            return error
        raise AssertionError("nothing raised")

    loader = "/venv/lib/python3.11/site-packages/torch/utils/data/dataloader.py"
    error = {
        "worker killed": lambda: RuntimeError("DataLoader worker (pid 7) is killed by signal: Killed. "),
        "worker gone": lambda: RuntimeError("DataLoader worker (pid(s) 7) exited unexpectedly"),
        "handover cut": lambda: raise_in(loader, "raise ConnectionResetError(104, 'Connection reset by peer')"),
        "handover ended": lambda: raise_in(loader, "raise EOFError"),
        "elsewhere": lambda: raise_in("/somewhere/else.py", "raise ConnectionResetError(104, 'Connection reset')"),
    }[raised]()
    found = worker_error(error)
    if raised == "elsewhere":
        assert found is None
    else:
        assert re.fullmatch(WORKER_DIED, str(found)), str(found)


def _loader_workers(pid: int) -> list[int]:
    """The DataLoader workers of process `pid`: its children forked from it (the same command line)."""
    own = Path(f"/proc/{pid}/cmdline").read_bytes()
    tasks = Path(f"/proc/{pid}/task").glob("*/children")
    children = [int(child) for task in tasks for child in task.read_text().split()]
    return [child for child in children if Path(f"/proc/{child}/cmdline").read_bytes() == own]


def _kill_a_loader_worker() -> None:
    """SIGKILLs one of this process's DataLoader workers: torch notices in its SIGCHLD handler, or (where an
    earlier fit in this process removed that) when it next waits for a batch."""
    workers = _loader_workers(os.getpid())
    assert workers
    os.kill(workers[0], signal.SIGKILL)


def test_a_dead_loader_worker_stops_training_with_one_line_and_resume_is_exact(tmp_path, sim_dataset, straight_run):
    """In a process of its own: Lightning restores the signal handlers at the end of each fit, the SIGCHLD
    handler that torch sets once a process among them, so a later fit in the same process notices a dead
    worker only at its next batch."""
    args = _train_args(tmp_path, sim_dataset, "dead")
    process = subprocess.Popen([sys.executable, "-m", "ofmpnet.cli", *args, "--max-steps", "50"], cwd=REPO,
                               env={**os.environ, "OMP_NUM_THREADS": "1"},  # as this module's runs: the same floats
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    last = tmp_path / "dead" / "checkpoints" / "last.ckpt"
    deadline = time.monotonic() + 120
    while not last.exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.005)  # the step-2 save seen within milliseconds, a step is ~0.3 s: killed during step 3
    os.kill(_loader_workers(process.pid)[0], signal.SIGKILL)  # 2 batches fetched ahead at most: saved at 2 or 4
    out, err = process.communicate(timeout=120)
    assert process.returncode == 2, err
    lines = [line for line in err.splitlines() if line.startswith("ofmpnet train:")]
    assert len(lines) == 1 and "Traceback" not in err, err
    step = read_checkpoint(last)["global_step"]
    assert 2 <= step < STEPS
    resume = f"{last} holds step {step}: resume with {' '.join(['ofmpnet', *args])} --max-steps 50 --resume"
    assert re.fullmatch(rf"ofmpnet train: error: {WORKER_DIED}; {re.escape(resume)} \(--debug shows the traceback\)",
                        lines[0]), lines[0]
    _assert_no_temporary_files(tmp_path / "dead")
    assert main([*args, "--max-steps", str(STEPS), "--resume"]) == 0
    _assert_same_weights(last, straight_run)


def test_a_dead_loader_worker_stops_evaluate_with_one_line(capsys, monkeypatch, sim_dataset):
    original = inference.predict
    calls = []

    def predict(predictor, inputs):
        calls.append(1)
        if len(calls) == 1:  # 5 of the 6 scenes to go, at most 2 of them fetched ahead
            _kill_a_loader_worker()
        return original(predictor, inputs)

    monkeypatch.setattr(inference, "predict", predict)  # under predict_scenes
    line = _one_line(["evaluate", "--model", "cv", "--preset", "small", "--data",
                      str(sim_dataset / "tf_example" / "validation" / "*"), "--batch-size", "1", "--workers", "1",
                      "--quiet"], capsys, 2)
    assert re.fullmatch(rf"ofmpnet evaluate: error: {WORKER_DIED} \(--debug shows the traceback\)", line), line


# Every other command: one line, 130 or 143, nothing partial.

@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_write_stops_grids_with_one_line_and_no_partial_file(signum, tmp_path, capsys, monkeypatch,
                                                                          sim_dataset):
    original = grids.np.savez_compressed
    written = []

    def savez_compressed(file, **arrays):
        if written:
            file.write(b"half a file")
            os.kill(os.getpid(), signum)
        written.append(1)
        original(file, **arrays)

    monkeypatch.setattr(grids.np, "savez_compressed", savez_compressed)
    out = tmp_path / "grids"
    line = _one_line(["grids", str(sim_dataset / "tf_example" / "validation" / "*"), "--task", str(CHALLENGE_YAML),
                      "--out", str(out), "--keys", "training", "--quiet"], capsys, RATE[signum])
    assert line == f"ofmpnet grids: interrupted by {signum.name}"
    assert len(_files(out)) == 1 and _files(out)[0].endswith(".npz"), _files(out)  # the first scene's, whole


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_mid_shard_stops_simulate_with_one_line_and_no_partial_file(signum, tmp_path, capsys, monkeypatch):
    original = writer._payload
    payloads = []

    def payload(scene, world, fmt):
        payloads.append(1)
        if len(payloads) == 3:  # the second scene of the second shard
            os.kill(os.getpid(), signum)
        return original(scene, world, fmt)

    monkeypatch.setattr(writer, "_payload", payload)
    out = tmp_path / "sim"
    line = _one_line(["simulate", "--out", str(out), "--scenes", "4", "--shards", "2", "--splits", "training",
                      "--quiet"], capsys, RATE[signum])
    assert line == f"ofmpnet simulate: interrupted by {signum.name}"
    assert _files(out) == ["tf_example/training/training_tfexample.tfrecord-00000-of-00002"]  # the whole one


def test_ctrl_c_to_the_process_group_of_simulate_with_workers_is_one_line(tmp_path):
    """As a terminal sends it: SIGINT to every process of the group, the spawned pool workers included."""
    out = tmp_path / "sim"
    process = subprocess.Popen([sys.executable, "-m", "ofmpnet.cli", "simulate", "--out", str(out), "--scenes", "40",
                                "--shards", "4", "--workers", "2", "--splits", "training", "--quiet"],
                               stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + 120
    while not [name for name in _files(tmp_path) if name.endswith(".tmp")] and time.monotonic() < deadline:
        time.sleep(0.05)  # until the workers are writing
    os.killpg(process.pid, signal.SIGINT)
    err = process.communicate(timeout=60)[1]
    assert process.returncode == 130, err
    assert err.strip() == "ofmpnet simulate: interrupted by SIGINT", err
    _assert_no_temporary_files(tmp_path)


# Messages.

def _usage_error(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    with pytest.raises(SystemExit) as done:
        main(argv)
    assert done.value.code == 2
    return capsys.readouterr().err


def test_data_given_a_folder_suggests_the_glob(capsys, sim_dataset):
    err = _usage_error(["evaluate", "--model", "cv", "--data", str(sim_dataset)], capsys)
    assert f"{sim_dataset} is a folder; did you mean '{sim_dataset}/tf_example/validation/*'?" in err, err
    folder = sim_dataset / "tf_example" / "testing"
    err = _usage_error(["grids", str(folder), "--task", str(CHALLENGE_YAML), "--out", "out"], capsys)
    assert f"{folder} is a folder; did you mean '{folder}/*.tfrecord*'?" in err, err


def test_a_wrong_flag_after_a_subcommand_shows_that_subcommands_usage(capsys):
    err = _usage_error(["metrics", "--truth", "t.npz", "--pred", "p.npz", "--task", "x.yaml", "--bogus"], capsys)
    assert err.startswith("usage: ofmpnet metrics [-h]"), err
    assert "ofmpnet metrics: error: unrecognized arguments: --bogus" in err, err

