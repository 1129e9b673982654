"""`ofmpnet train`: configs, runs on simulated and real records, exact resume (also after SIGKILL), a DDP run
on 2 gloo processes equal to one process and resumed bit for bit after SIGKILL, loud non-finite losses, safe
checkpoints."""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import lightning as L
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from ofmpnet.checkpoint import read_checkpoint
from ofmpnet.cli import main
from ofmpnet.configs import ROOT as BUILTIN_CONFIGS
from ofmpnet.errors import CheckpointError, ConfigError, OutputExistsError
from ofmpnet.inference import load_model, model_from_checkpoint
from ofmpnet.metrics import METRIC_NAMES
from ofmpnet.models.registry import learned_models
from ofmpnet.run_config import load_run_config, max_time_delta
from ofmpnet.signals import Interrupted
from ofmpnet.training import OccupancyFlowModule, build_trainer, logged, train
from ofmpnet.training.checkpoints import LastCheckpoint
from ofmpnet.training.schedule import budget_factor

REPO = Path(__file__).resolve().parents[1]
SMALL = BUILTIN_CONFIGS / "small.yaml"


def _config(tmp_path: Path, data: Path, name: str, *overrides: str):
    """The small config on `data`, quick: batch 2, no workers, 2 validation scenes, checkpoints every 2 steps."""
    return load_run_config(SMALL, [
        "model.name=ofmpnet_swin_t", f"name={name}", f"out_dir={tmp_path}", f"data.root={data}",
        "data.batch_size=2", "data.num_workers=0", "data.val_scenes=2", "trainer.num_images=0",
        "trainer.checkpoint_every_n_steps=2", "trainer.log_every_n_steps=1", "trainer.progress_bar=false",
        *overrides,
    ])


def _losses(run_dir: Path) -> dict[int, float]:
    """step -> logged training loss."""
    return logged(run_dir, "train/loss")


def _state(path: Path) -> dict:
    return read_checkpoint(path)


def _assert_same_training_state(a: dict, b: dict) -> None:
    assert a["global_step"] == b["global_step"] and a["epoch"] == b["epoch"]
    assert a["state_dict"].keys() == b["state_dict"].keys()
    for key in a["state_dict"]:
        assert torch.equal(a["state_dict"][key], b["state_dict"][key]), key
    for first, second in zip(a["optimizer_states"], b["optimizer_states"]):
        for param, state in first["state"].items():
            for name, value in state.items():
                assert torch.equal(torch.as_tensor(value), torch.as_tensor(second["state"][param][name])), (param, name)
    assert a["lr_schedulers"] == b["lr_schedulers"]


def test_config_extends_overrides_and_strict_keys(tmp_path: Path):
    run = load_run_config(
        BUILTIN_CONFIGS / "small" / "ofmpnet_swin_t.yaml", ["data.batch_size=3", "trainer.max_time=2m"]
    )
    assert run.model.name == "ofmpnet_swin_t" and run.model.preset == "small"
    assert run.data.batch_size == 3 and max_time_delta(run.trainer.max_time).total_seconds() == 120
    assert run.data.train_paths() == [os.path.join("data/sim", "tf_example", "training", "*")]
    assert load_run_config(SMALL, ["optimizer.lr=3e-4"]).optimizer.lr == 3e-4  # YAML 1.1 reads it as a string
    assert max_time_delta(load_run_config(SMALL, ["trainer.max_time=1:00:00:00"]).trainer.max_time).days == 1
    with pytest.raises(ConfigError, match="trainer.monitor"):
        load_run_config(SMALL, ["trainer.monitor=vehicles_auc", f"data.root={REPO}"]).validate()
    with pytest.raises(ConfigError, match="unknown key.*batchsize"):
        load_run_config(SMALL, ["data.batchsize=3"])
    with pytest.raises(ConfigError, match="data.batch_size"):
        load_run_config(SMALL, ["data.batch_size=many"])
    looping = tmp_path / "loop.yaml"
    looping.write_text("extends: loop.yaml\n")
    with pytest.raises(ConfigError, match="loops"):
        load_run_config(looping)


def test_every_variant_has_womd_and_small_configs():
    for folder, preset in (("womd", "paper"), ("small", "small")):
        for name in learned_models():
            run = load_run_config(BUILTIN_CONFIGS / folder / f"{name}.yaml")
            assert (run.model.name, run.model.preset) == (name, preset)
    womd = load_run_config(BUILTIN_CONFIGS / "womd" / "ofmpnet_swin_t.yaml")
    assert (womd.optimizer.name, womd.optimizer.lr, womd.optimizer.lr_step_epochs, womd.optimizer.lr_gamma,
            womd.trainer.max_epochs) == ("nadam", 1e-4, 3, 0.5, 15)


def test_a_global_batch_is_shared_among_the_processes_or_refused_before_any_work(tmp_path: Path, sim_dataset: Path):
    """`data.batch_size_scope: global`: the batch of all processes, divided by their number (the 2-process
    tests below train with it); one that does not divide is a ConfigError naming the field, before any
    work. The default, per_device, takes the batch as each process's."""
    run = _config(tmp_path, sim_dataset, "global", "data.batch_size=18", "data.batch_size_scope=global")
    assert [run.data.device_batch_size(n) for n in (1, 2, 3, 6, 18)] == [18, 9, 6, 3, 1]
    assert run.data.device_batch_size(6, validation=True) == 3  # validation: the training batch by default
    run.data.val_batch_size = 12
    assert run.data.device_batch_size(6, validation=True) == 2
    assert _config(tmp_path, sim_dataset, "each", "data.batch_size=18").data.device_batch_size(4) == 18
    run = _config(tmp_path, sim_dataset, "global", "data.batch_size=18", "data.batch_size_scope=global",
                  "trainer.accelerator=cpu", "trainer.devices=4", "trainer.sync_batchnorm=false")
    with pytest.raises(ConfigError, match=r"^field 'data.batch_size' must be divisible by the world size 4 "
                                          r"\(batch_size_scope: global shares it among the processes"):
        train(run)
    assert not (tmp_path / "global").exists()
    with pytest.raises(ConfigError, match="data.batch_size_scope"):
        _config(tmp_path, sim_dataset, "global", "data.batch_size_scope=all")


def test_missing_data_is_an_error_before_any_work(tmp_path: Path):
    run = _config(tmp_path, tmp_path / "nowhere", "missing")
    with pytest.raises(ConfigError, match="data.train.*nowhere"):
        train(run)
    assert not (tmp_path / "missing").exists()


def test_build_trainer_leaves_the_callers_config_as_it_was(tmp_path: Path, sim_dataset: Path):
    """The flags' bounds and devices go into build_trainer's own copy of the config, which the Trainer, the
    module and the data are built from; the caller's config stays as it was."""
    run = _config(tmp_path, sim_dataset, "copy", "trainer.accelerator=cpu", "trainer.precision=32-true",
                  "trainer.max_steps=7", "trainer.max_time=null")
    before = copy.deepcopy(run)
    trainer, module, data = build_trainer(run, max_time="1m", max_steps=3, devices=1)
    assert run == before
    assert trainer.max_steps == 3 and trainer.num_devices == 1
    assert (module.run.trainer.max_steps, module.run.trainer.max_time, module.run.trainer.devices) == (3, "1m", 1)
    assert data.run.trainer == module.run.trainer and data.run is not run and data.run.data is not run.data


def test_resume_mid_epoch_is_exact(tmp_path: Path, sim_dataset: Path):
    # 6 training scenes in 2 files, 2 workers, batches of 2: 4 steps an epoch (each worker 2 + 1), so stopping
    # at step 5 stops mid-epoch 1 with the second worker next. Drop-path makes the steps random.
    random = ("data.num_workers=2", "model.overrides.drop_path=0.3")
    straight = train(_config(tmp_path, sim_dataset, "straight", "trainer.max_steps=7", "trainer.num_images=1", *random))
    stopped = _config(tmp_path, sim_dataset, "stopped", "trainer.max_steps=5", *random)
    train(stopped)
    assert _state(stopped.run_dir / "checkpoints" / "last.ckpt")["global_step"] == 5
    train(_config(tmp_path, sim_dataset, "stopped", "trainer.max_steps=7", *random), resume=True)
    _assert_same_training_state(_state(straight / "checkpoints" / "last.ckpt"),
                                _state(stopped.run_dir / "checkpoints" / "last.ckpt"))
    assert _losses(straight)[6] == _losses(stopped.run_dir)[6]
    assert (straight / "checkpoints" / "best.ckpt").is_file()
    events = EventAccumulator(str(straight / "tensorboard"))
    events.Reload()
    assert {"train/loss", "val/vehicles_flow_warped_occupancy_auc", "lr-NAdam"} <= set(events.Tags()["scalars"])
    assert len(events.Tags()["images"]) == 1  # one validation scene rendered, at each validation


def test_resume_at_an_epochs_end_is_exact(tmp_path: Path, sim_dataset: Path):
    # As above, 4 steps an epoch: stopping at step 4 stops on the epoch's last batch. Lightning would resume a
    # checkpoint taken between that batch and the epoch's end as one epoch more (epoch 2 at step 7, not 1):
    # the schedule (a step a epoch) and the shuffled order of the next epoch would follow the wrong epoch.
    shared = ("data.num_workers=2", "model.overrides.drop_path=0.3", "optimizer.lr_step_epochs=1",
              "trainer.val_every_n_epochs=1000")
    straight = train(_config(tmp_path, sim_dataset, "straight", "trainer.max_steps=7", *shared))
    stopped = _config(tmp_path, sim_dataset, "stopped", "trainer.max_steps=4", *shared)
    train(stopped)
    assert _state(stopped.run_dir / "checkpoints" / "last.ckpt")["global_step"] == 4
    train(_config(tmp_path, sim_dataset, "stopped", "trainer.max_steps=7", *shared), resume=True)
    _assert_same_training_state(_state(straight / "checkpoints" / "last.ckpt"),
                                _state(stopped.run_dir / "checkpoints" / "last.ckpt"))


def test_validations_log_the_training_seconds_so_far_across_a_resume(tmp_path: Path, sim_dataset: Path):
    quick = ("data.batch_size=1", "data.val_scenes=1", "trainer.val_check_interval=1",
             "trainer.checkpoint_every_n_steps=1")
    run = _config(tmp_path, sim_dataset, "clock", "trainer.max_steps=2", *quick)
    started = time.monotonic()
    train(run)
    first_fit = time.monotonic() - started
    train(_config(tmp_path, sim_dataset, "clock", "trainer.max_steps=3", *quick), resume=True)
    seconds = logged(run.run_dir, "val/train_seconds")
    assert sorted(seconds) == sorted(logged(run.run_dir, "val/vehicles_flow_warped_occupancy_auc"))
    assert len(seconds) == 3, seconds  # after steps 1, 2 and, resumed, 3
    values = [seconds[step] for step in sorted(seconds)]
    assert 0 < values[0] < values[1] < values[2], values  # the resumed fit counts on
    assert values[1] < first_fit


def test_checkpoint_loads_for_inference_and_refuses_code(tmp_path: Path, sim_dataset: Path):
    run_dir = train(_config(tmp_path, sim_dataset, "infer", "trainer.max_steps=2"))
    path = run_dir / "checkpoints" / "last.ckpt"
    model = load_model(path)
    module_state = read_checkpoint(path)["state_dict"]
    assert all(torch.equal(value, module_state[f"model.{key}"]) for key, value in model.state_dict().items())
    hostile = tmp_path / "hostile.ckpt"
    torch.save({"state_dict": {}, "payload": OccupancyFlowModule}, hostile)
    with pytest.raises(CheckpointError, match="refusing"):
        read_checkpoint(hostile)


def test_nonfinite_loss_raises_naming_step_and_scenes(tmp_path: Path, sim_dataset: Path,
                                                      monkeypatch: pytest.MonkeyPatch):
    original = OccupancyFlowModule.training_step

    def poisoned(self, batch, batch_idx):
        if self.global_step == 1:
            batch.inputs.history_flow.fill_(float("nan"))
        return original(self, batch, batch_idx)

    monkeypatch.setattr(OccupancyFlowModule, "training_step", poisoned)
    with pytest.raises(FloatingPointError, match=r"step 1 \(epoch 0, batch 1\), scenes \S+, \S+"):
        train(_config(tmp_path, sim_dataset, "nan", "trainer.max_steps=3"))

    skipping = _config(tmp_path, sim_dataset, "skip", "trainer.max_steps=3", "trainer.on_nonfinite_loss=skip")
    train(skipping)
    checkpoint = _state(skipping.run_dir / "checkpoints" / "last.ckpt")
    assert checkpoint["skipped_steps"] == 1
    assert all(torch.isfinite(value).all() for value in checkpoint["state_dict"].values() if value.is_floating_point())


def test_trains_on_the_real_womd_sample(tmp_path: Path, womd_dir: Path):
    records = str(womd_dir / "motion_data_one_example.tfrecord")
    run = _config(tmp_path, womd_dir, "womd", f"data.train={records}", f"data.val={records}", "data.batch_size=1",
                  "trainer.max_steps=2")
    train(run)
    losses = _losses(run.run_dir)
    assert sorted(losses) == [0, 1] and all(0 < value < float("inf") for value in losses.values())


WOMD = BUILTIN_CONFIGS / "womd"
CODE_ROWS = sorted(WOMD.glob("*.yaml"))
AS_WRITTEN_ROWS = sorted((WOMD / "as_written").glob("*.yaml"))
# What an as-written row may set otherwise than its code row: the switches of src/ofmpnet/configs/womd_as_written.yaml
# (docs/recipes.md: the three classes among them), the Swin rows' history flow and Swin-T's depths, and the name.
AS_WRITTEN_SWITCHES = {
    "name", "data.batch_size", "data.batch_size_scope", "optimizer.name", "loss.occupancy_loss", "loss.flow_mask",
    "loss.flow_average", "loss.trace", "loss.flow_weight", "model.overrides.history_flow_features",
    "model.overrides.depths", "model.overrides.output_classes",
}
ALL_CLASSES = ["vehicles", "pedestrians", "cyclists"]
# The paper rows (README's table) that both recipes cover; src/ofmpnet/configs/womd/ofmpnet_r2attu_h.yaml is not a row.
PAPER_ROWS = ("ofmpnet_swin_t", "ofmpnet_swin_t_wl", "ofmpnet_lstm", "ofmpnet_ca_lstm", "ofmpnet_ulstm",
              "ofmpnet_ulstm_h", "ofmpnet_unext_h", "ofmpnet_unext", "ofmpnet_r2attu")


def _flat(mapping: dict, prefix: str = "") -> dict:
    """A nested mapping's leaves by dotted key (an empty mapping has none)."""
    flat = {}
    for key, value in mapping.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def test_every_paper_row_has_an_as_written_twin_that_differs_by_the_switches_alone():
    """womd/as_written/<row> for each of the nine rows, the same run as womd/<row> but for the switches: model,
    preset, dropout, schedule, epochs, time weights and every other key agree. The Swin-family rows take the
    paper's 2-channel history flow and Swin-T's depths 2-2-6, the U-Nets (which take 2 channels) neither."""
    assert [path.stem for path in AS_WRITTEN_ROWS] == sorted(PAPER_ROWS)
    for row in PAPER_ROWS:
        code = _flat(load_run_config(WOMD / f"{row}.yaml").to_dict())
        written = _flat(load_run_config(WOMD / "as_written" / f"{row}.yaml").to_dict())
        differ = {key for key in code.keys() | written.keys() if code.get(key) != written.get(key)}
        assert differ <= AS_WRITTEN_SWITCHES, (row, differ - AS_WRITTEN_SWITCHES)
        assert (written["optimizer.name"], written["loss.occupancy_loss"], written["loss.flow_mask"],
                written["loss.flow_average"], written["loss.trace"], written["data.batch_size"],
                written["data.batch_size_scope"]) == ("adam", "bce", "true_occupancy", "grid", "recursive", 18,
                                                      "global")
        swin = written["model.name"] in ("ofmpnet_swin_t", "ofmpnet_lstm", "ofmpnet_ca_lstm")
        assert written.get("model.overrides.history_flow_features") == ("dxdy" if swin else None), row
        assert written.get("model.overrides.depths") == ([2, 2, 6] if swin else None), row
        assert written["model.overrides.output_classes"] == ALL_CLASSES and "model.overrides.output_classes" not in code
        weighting = "linear" if row.endswith("_wl") else "none"
        assert written["loss.time_weighting"] == code["loss.time_weighting"] == weighting, row


@pytest.mark.parametrize("config_path", CODE_ROWS + AS_WRITTEN_ROWS, ids=lambda p: str(p.relative_to(WOMD)))
def test_paper_row_config_trains_a_step_on_the_real_womd_sample(config_path: Path, tmp_path: Path, womd_dir: Path):
    """Every paper-row config of both recipes as it stands (paper size, its loss, optimizer and dropout; the
    as-written ones predicting and summing the loss over the three classes) takes a training step on the real
    sample and checkpoints it, at a batch of 1 (the as-written global batch of 1 on one process), and the
    checkpoint reloads the model of its classes; the U-Nets of over 100 GMACs a forward at the small preset,
    the rest of their config kept (three steps of ofmpnet_ulstm at paper size take 4 minutes on 2 cores)."""
    records = str(womd_dir / "motion_data_one_example.tfrecord")
    slow_models = ("ofmpnet_ulstm", "ofmpnet_ulstm_h", "ofmpnet_r2attu", "ofmpnet_r2attu_h")
    slow = load_run_config(config_path).model.name in slow_models
    run = load_run_config(config_path, [
        f"out_dir={tmp_path}", f"data.train={records}", f"data.val={records}", "data.batch_size=1",
        "data.num_workers=0", "trainer.max_steps=1", "trainer.log_every_n_steps=1", "trainer.num_images=0",
        "trainer.progress_bar=false", *(["model.preset=small"] if slow else []),
    ])
    L.seed_everything(run.seed, verbose=False)  # as the trainer builds the module
    module = OccupancyFlowModule(run.to_dict())
    as_written = config_path.parent.name == "as_written"
    assert list(module.model.output_classes) == (ALL_CLASSES if as_written else ["vehicles"])  # the sum over classes
    start = module.state_dict()
    train(run)
    losses = _losses(run.run_dir)
    assert sorted(losses) == [0] and 0 < losses[0] < float("inf")
    last = run.run_dir / "checkpoints" / "last.ckpt"
    state = _state(last)
    assert state["global_step"] == 1
    assert any(not torch.equal(value, start[key]) for key, value in state["state_dict"].items()), "nothing moved"
    assert model_from_checkpoint(read_checkpoint(last), last).output_classes == module.model.output_classes


def _cli(*args: str, env: dict | None = None, **popen) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ofmpnet.cli", "train", *args], cwd=REPO,
                            env={**os.environ, **(env or {})}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, **popen)


def _cli_args(tmp_path: Path, data: Path, name: str, *overrides: str, config: Path = SMALL) -> list[str]:
    return ["--config", str(config), "model.name=ofmpnet_swin_t", f"name={name}", f"out_dir={tmp_path}",
            f"data.root={data}", "data.num_workers=0", "data.val_scenes=2", "trainer.num_images=0",
            "trainer.log_every_n_steps=1", "trainer.progress_bar=false", *overrides]


def _wait_for_checkpoint(process: subprocess.Popen, last: Path, step: int) -> None:
    """Returns once `last` holds step `step` or a later one, `process` still running."""
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and process.poll() is None:
        if last.exists() and read_checkpoint(last)["global_step"] >= step:
            break
        time.sleep(0.2)
    assert process.poll() is None, process.communicate()[0]


def test_sigkill_then_resume_continues_from_last_checkpoint(tmp_path: Path, sim_dataset: Path):
    args = _cli_args(tmp_path, sim_dataset, "killed", "data.batch_size=1", "trainer.checkpoint_every_n_steps=1",
                     "trainer.max_steps=12")
    process = _cli(*args)
    last = tmp_path / "killed" / "checkpoints" / "last.ckpt"
    _wait_for_checkpoint(process, last, 3)
    process.send_signal(signal.SIGKILL)
    process.wait()
    before = read_checkpoint(last)  # never corrupt: the previous complete save
    assert 3 <= before["global_step"] < 12

    resumed = _cli("--resume", *args)
    output = resumed.communicate(timeout=300)[0]
    assert resumed.returncode == 0, output
    after = read_checkpoint(last)
    assert after["global_step"] == 12

    straight = _cli(*_cli_args(tmp_path, sim_dataset, "straight", "data.batch_size=1",
                               "trainer.checkpoint_every_n_steps=1", "trainer.max_steps=12"))
    assert straight.wait(timeout=300) == 0, straight.communicate()[0]
    _assert_same_training_state(read_checkpoint(tmp_path / "straight" / "checkpoints" / "last.ckpt"), after)


# DDP on 2 gloo processes of batch 2 against 1 process of batch 4: the demo model's config (clipping at 5, the
# soft-IoU terms on), 6 steps over 2 epochs, fp32 on the CPU, one thread each (the runs are bit-for-bit
# reproducible only on equal thread counts), a checkpoint every step for the kill-and-resume test.
SWIN_T = BUILTIN_CONFIGS / "small" / "ofmpnet_swin_t.yaml"
DDP = ("trainer.accelerator=cpu", "data.shuffle_buffer=0", "trainer.max_steps=6", "trainer.val_every_n_epochs=1000",
       "trainer.checkpoint_every_n_steps=1", "loss.trace_weight=0")
ONE_THREAD = {"OMP_NUM_THREADS": "1"}
# The 2-process runs name the global batch (2 a process); the torchrun test the per-device one.
GLOBAL_BATCH_4 = ("data.batch_size=4", "data.batch_size_scope=global")


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(data, run folder) of an uninterrupted 2-process run. The data: 12 simulated scenes in ONE training
    file, so that the record split (record i to consumer i mod 2) gives the 2 ranks together, at every step
    of every epoch, the 4 scenes that 1 process reads (rank 0 the even ones, rank 1 the odd ones). The batch is
    given as the global 4 (`data.batch_size_scope: global`), 2 a process."""
    from ofmpnet.sim.writer import write_dataset

    out = tmp_path_factory.mktemp("ddp")
    write_dataset(out / "data", seed=3, num_scenes=12, shards=1, splits=("training", "validation"))
    two = _cli(*_cli_args(out, out / "data", "two", *GLOBAL_BATCH_4, "trainer.devices=2", *DDP, config=SWIN_T),
               env=ONE_THREAD)
    output = two.communicate(timeout=300)[0]
    assert two.returncode == 0, output
    return out / "data", out / "two"


def test_ddp_on_two_gloo_processes_matches_one_process(tmp_path: Path, two_process_run: tuple[Path, Path]):
    """The weights end apart by at most 1e-3 of how far they moved, clipping and the soft-IoU terms on (before
    those were summed over the ranks: 0.1 to 0.25). The trace cross-entropy is off: its gradient is that of the
    few hundred cells whose flow-grounded probability sits just above its 1e-6 clamp, so that float rounding
    alone sends 6 steps ~0.1 apart, as far as the 1-process run on 2 threads lands from itself on 1 (the
    2-process loss test in tests/test_losses.py covers the term's gradient). tools/ddp_drift.py measures it."""
    data, two = two_process_run
    one = _cli(*_cli_args(tmp_path, data, "one", "data.batch_size=4", *DDP, config=SWIN_T), env=ONE_THREAD)
    assert one.wait(timeout=300) == 0, one.communicate()[0]
    single, ddp = _losses(tmp_path / "one"), _losses(two)
    assert sorted(single) == sorted(ddp) == list(range(6))
    for step in single:
        assert ddp[step] == pytest.approx(single[step], rel=1e-4), (step, single, ddp)
    a = read_checkpoint(tmp_path / "one" / "checkpoints" / "last.ckpt")
    b = read_checkpoint(two / "checkpoints" / "last.ckpt")
    config = a["hyper_parameters"]
    assert config["trainer"]["gradient_clip_val"] == 5.0  # clipping on: the gradients' norms are ~1e3
    assert config["loss"]["observed_iou_weight"] and config["loss"]["trace_iou_weight"]
    L.seed_everything(config["seed"], verbose=False)  # as the trainer builds the module
    module = OccupancyFlowModule(config)
    assert all(layer.p == 0 for layer in module.modules() if type(layer).__name__ in ("Dropout", "DropPath"))
    start = module.state_dict()
    weights = [key for key in a["state_dict"] if a["state_dict"][key].is_floating_point()]
    moved = torch.cat([(a["state_dict"][key] - start[key]).flatten() for key in weights]).norm()
    apart = torch.cat([(a["state_dict"][key] - b["state_dict"][key]).flatten() for key in weights]).norm()
    print(f"DDP drift after 6 steps: {float(apart / moved):.3g} of how far the weights moved ({float(moved):.3g})")
    assert apart <= 1e-3 * moved, (float(apart), float(moved))


def test_ddp_validation_logs_the_metrics_of_one_process_and_says_so(tmp_path: Path,
                                                                     two_process_run: tuple[Path, Path]):
    """A validation of 2 processes (each scores half the scenes; the accumulator all-reduces) logs the metrics
    one process logs of all of them, after one step from the same weights (float rounding apart), and
    Lightning is told that they are global: no "sync_dist=True" advice."""
    data = two_process_run[0]
    shared = ("trainer.accelerator=cpu", "data.shuffle_buffer=0", "trainer.max_steps=1", "data.val_scenes=12",
              "trainer.val_every_n_epochs=1", "trainer.val_check_interval=1", "loss.trace_weight=0")
    runs = {"one": ("data.batch_size=4",), "two": (*GLOBAL_BATCH_4, "trainer.devices=2")}
    logs = {}
    for name, overrides in runs.items():
        process = _cli(*_cli_args(tmp_path, data, name, *overrides, *shared, config=SWIN_T), env=ONE_THREAD)
        logs[name] = process.communicate(timeout=300)[0]
        assert process.returncode == 0, logs[name]
    assert "sync_dist" not in logs["two"], logs["two"]
    for metric in METRIC_NAMES:
        one, two = logged(tmp_path / "one", f"val/{metric}"), logged(tmp_path / "two", f"val/{metric}")
        assert list(one) == list(two) and len(one) == 1, (one, two)
        step = next(iter(one))
        assert two[step] == pytest.approx(one[step], rel=1e-4, abs=1e-6), (metric, one, two)


def test_ddp_sigkill_of_both_processes_then_resume_is_bit_identical(tmp_path: Path,
                                                                     two_process_run: tuple[Path, Path]):
    """Both processes of a 2-process run killed (SIGKILL) once it has a checkpoint of step 2 or later, of 6 in
    epochs of 3; `--resume` ends equal to the uninterrupted run to the bit: weights, optimizer state, step,
    epoch, schedule."""
    data, straight = two_process_run
    args = _cli_args(tmp_path, data, "killed", *GLOBAL_BATCH_4, "trainer.devices=2", *DDP, config=SWIN_T)
    process = _cli(*args, env=ONE_THREAD, start_new_session=True)  # rank 1 is rank 0's child, in its group
    last = tmp_path / "killed" / "checkpoints" / "last.ckpt"
    _wait_for_checkpoint(process, last, 2)
    os.killpg(process.pid, signal.SIGKILL)
    process.wait()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:  # both processes gone
        try:
            os.killpg(process.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.1)
    else:
        pytest.fail("a process of the killed run is still alive")
    killed_at = read_checkpoint(last)["global_step"]
    print(f"both processes killed after the checkpoint of step {killed_at}")
    assert 2 <= killed_at < 6

    resumed = _cli("--resume", *args, env=ONE_THREAD)
    output = resumed.communicate(timeout=300)[0]
    assert resumed.returncode == 0, output
    _assert_same_training_state(read_checkpoint(straight / "checkpoints" / "last.ckpt"), read_checkpoint(last))


def test_ddp_with_samples_built_on_the_device_is_the_worker_built_run(tmp_path: Path,
                                                                     two_process_run: tuple[Path, Path]):
    """2 processes that build their batches on their device (`data.build_on: device`, each rank's share
    parsed by its loader) end where the worker-built 2-process run ends, to the bit."""
    data, worker_built = two_process_run
    args = _cli_args(tmp_path, data, "device", *GLOBAL_BATCH_4, "trainer.devices=2", *DDP, "data.build_on=device",
                     config=SWIN_T)
    process = _cli(*args, env=ONE_THREAD)
    output = process.communicate(timeout=300)[0]
    assert process.returncode == 0, output
    _assert_same_training_state(read_checkpoint(worker_built / "checkpoints" / "last.ckpt"),
                                read_checkpoint(tmp_path / "device" / "checkpoints" / "last.ckpt"))


def test_two_torchrun_nodes_on_one_machine_train_as_two_processes_of_one_node(tmp_path: Path,
                                                                               two_process_run: tuple[Path, Path],
                                                                               free_port: int):
    """The README's multi-node launch: two torchrun agents, `--nnodes 2` of one process each, meeting by c10d
    rendezvous on 127.0.0.1, with `trainer.num_nodes=2`. Their first 2 steps log the losses of the 2-process
    run on one node to the bit: the node ranks give the same global ranks, so the same share of the data."""
    data, one_node = two_process_run
    args = _cli_args(tmp_path, data, "nodes", "data.batch_size=2", "trainer.devices=1", "trainer.num_nodes=2",
                     *DDP, "trainer.max_steps=2", config=SWIN_T)
    agents = [subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--nproc-per-node",
                                "1", "--rdzv-backend", "c10d", "--rdzv-endpoint", f"127.0.0.1:{free_port}",
                                "--rdzv-id", "multi-node-test", "-m", "ofmpnet.cli", "train", *args],
                               cwd=REPO, env={**os.environ, **ONE_THREAD}, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True) for _ in range(2)]
    outputs = [agent.communicate(timeout=300)[0] for agent in agents]
    assert [agent.returncode for agent in agents] == [0, 0], "\n".join(outputs)
    assert read_checkpoint(tmp_path / "nodes" / "checkpoints" / "last.ckpt")["global_step"] == 2
    losses, reference = _losses(tmp_path / "nodes"), _losses(one_node)
    assert sorted(losses) == [0, 1]
    assert losses == {step: reference[step] for step in losses}


def test_cpu_ddp_of_a_batchnorm_model_with_sync_batchnorm_is_one_line(tmp_path: Path, sim_dataset: Path, capsys):
    args = _cli_args(tmp_path, sim_dataset, "unext", "model.name=ofmpnet_unext", "trainer.accelerator=cpu",
                     "trainer.devices=2", config=BUILTIN_CONFIGS / "small" / "ofmpnet_unext.yaml")
    assert main(["train", *args]) == 2
    assert ("trainer.sync_batchnorm=true: ofmpnet_unext has BatchNorm layers, whose statistics torch syncs over GPU "
            "processes only; on CPU processes set trainer.sync_batchnorm=false") in capsys.readouterr().err
    assert not (tmp_path / "unext" / "checkpoints").exists()


def test_precision_auto_on_the_cpu_is_bf16_only_where_measured_faster(monkeypatch):
    from ofmpnet.training import trainer

    for faster, expected in ((True, "bf16-mixed"), (False, "32-true")):
        monkeypatch.setattr(trainer, "cpu_bf16_is_faster", lambda faster=faster: faster)
        assert trainer._hardware("cpu", "auto") == ("cpu", expected)
        assert trainer._hardware("cpu", "32-true") == ("cpu", "32-true")  # an explicit choice stands
    monkeypatch.undo()
    measure = trainer.cpu_bf16_is_faster.__wrapped__  # uncached
    assert measure(margin=100.0) and not measure(margin=1e-3)  # bf16 within 100x of fp32, never 1000x faster


def test_a_fresh_run_refuses_an_earlier_runs_checkpoints_and_overwrite_replaces_them(tmp_path: Path,
                                                                                      sim_dataset: Path, capsys):
    run = _config(tmp_path, sim_dataset, "used", "trainer.max_steps=1")
    checkpoints = run.run_dir / "checkpoints"
    checkpoints.mkdir(parents=True)
    (checkpoints / "best.ckpt").write_bytes(b"an earlier run's")
    (run.run_dir / "csv").mkdir()
    with pytest.raises(OutputExistsError, match=r"used holds the checkpoints of an earlier run \(best.ckpt\): "
                                                r"--resume continues it, --overwrite replaces it"):
        train(run)
    assert main(["train", *_cli_args(tmp_path, sim_dataset, "used")]) == 2  # one line on the command line
    assert "holds the checkpoints of an earlier run" in capsys.readouterr().err
    assert (checkpoints / "best.ckpt").read_bytes() == b"an earlier run's"  # nothing was touched
    train(run, overwrite=True)
    assert _state(checkpoints / "last.ckpt")["global_step"] == 1
    assert not (checkpoints / "best.ckpt").is_file() or (checkpoints / "best.ckpt").read_bytes() != b"an earlier run's"
    assert [path.name for path in (run.run_dir / "csv").iterdir()] == ["version_0"]  # the old logs went first


def test_build_on_device_trains_as_build_on_worker_and_resumes_exactly(tmp_path: Path, sim_dataset: Path):
    """`data.build_on: device` (the workers only parse; the module builds each batch on its device) gives
    bit for bit the training state of samples built in the workers, stopped mid-epoch and resumed too: the
    same samples in the same order, the data position kept."""
    random = ("data.num_workers=2", "model.overrides.drop_path=0.3")
    worker = train(_config(tmp_path, sim_dataset, "worker", "trainer.max_steps=7", "data.build_on=worker", *random))
    device = ("data.build_on=device", *random)
    train(_config(tmp_path, sim_dataset, "device", "trainer.max_steps=5", *device))
    train(_config(tmp_path, sim_dataset, "device", "trainer.max_steps=7", *device), resume=True)
    _assert_same_training_state(_state(worker / "checkpoints" / "last.ckpt"),
                                _state(tmp_path / "device" / "checkpoints" / "last.ckpt"))
    assert _losses(worker) == _losses(tmp_path / "device")
    _, _, data = build_trainer(_config(tmp_path, sim_dataset, "device", *device))
    assert data.transform is None and data.device_builder is not None  # the workers only parse
    with pytest.raises(ConfigError, match="build_on"):
        _config(tmp_path, sim_dataset, "cached", "data.build_on=device", f"data.cache={tmp_path / 'cache'}")


def _straight_and_stopped_after_step_5(tmp_path: Path, sim_dataset: Path, monkeypatch: pytest.MonkeyPatch,
                                       overrides: tuple[str, ...]) -> tuple[Path, Path]:
    """The run folders of a run of `overrides` straight through, and of one stopped by a signal after step 5
    (the stop signal LastCheckpoint reads) and resumed."""
    straight = train(_config(tmp_path, sim_dataset, "straight", *overrides))
    stopped = _config(tmp_path, sim_dataset, "stopped", *overrides)
    signalled = LastCheckpoint._signalled
    monkeypatch.setattr(LastCheckpoint, "_signalled",
                        lambda self, trainer: signal.SIGINT if trainer.global_step == 5 else signalled(self, trainer))
    with pytest.raises(Interrupted, match="after step 5"):
        train(stopped)
    monkeypatch.setattr(LastCheckpoint, "_signalled", signalled)
    train(stopped, resume=True)
    return straight, stopped.run_dir


def test_a_budget_schedule_and_an_ema_resume_exactly_after_a_stop(tmp_path: Path, sim_dataset: Path,
                                                                   monkeypatch: pytest.MonkeyPatch):
    """Cosine to its floor over max_steps with a warm-up, and a moving average of the weights: a run stopped
    by a signal after step 5 (mid-epoch) and resumed ends as the straight run, average included; the learning rate of
    every step is the schedule's; the checkpoint loads its average by default and its trained weights on
    request."""
    shared = ("trainer.max_steps=7", "data.num_workers=2", "model.overrides.drop_path=0.3",
              "optimizer.schedule=cosine", "optimizer.warmup_steps=2", "optimizer.lr_floor=0.05",
              "trainer.ema_decay=0.8", "trainer.val_every_n_epochs=1000")
    straight, stopped = _straight_and_stopped_after_step_5(tmp_path, sim_dataset, monkeypatch, shared)
    first, second = (_state(run_dir / "checkpoints" / "last.ckpt") for run_dir in (straight, stopped))
    _assert_same_training_state(first, second)  # the averages (state_dict), optimizer and schedule
    for key, value in first["current_model_state"].items():
        assert torch.equal(value, second["current_model_state"][key]), key
    assert torch.equal(first["averaging_state"]["n_averaged"], torch.tensor(7))

    rates = logged(straight, "lr-NAdam")
    assert sorted(rates) == list(range(7))
    for step, rate in rates.items():  # the decay after the 2 warm-up steps, at the floor on the last
        assert rate == pytest.approx(1e-3 * budget_factor("cosine", max(0, step - 1) / 5, step, 2, 0.05)), step
    assert rates[6] == pytest.approx(0.05 * 1e-3)
    path = straight / "checkpoints" / "last.ckpt"
    average, trained = load_model(path), load_model(path, weights="trained")
    key = next(name for name, value in trained.state_dict().items() if value.is_floating_point())
    assert torch.equal(average.state_dict()[key], first["state_dict"][f"model.{key}"])
    assert torch.equal(trained.state_dict()[key], first["current_model_state"][f"model.{key}"])
    assert not torch.equal(average.state_dict()[key], trained.state_dict()[key])

    # Resumed without trainer.ema_decay, the run trains on from the trained weights, not the average.
    without = _config(tmp_path, sim_dataset, "stopped", *shared[:-2], "trainer.max_steps=8",
                      "trainer.val_every_n_epochs=1000")
    trainer, module, data = build_trainer(without)
    module.trainer = trainer
    checkpoint = read_checkpoint(path)
    module.on_load_checkpoint(checkpoint)
    assert torch.equal(checkpoint["state_dict"][f"model.{key}"], first["current_model_state"][f"model.{key}"])


def test_a_budget_schedule_bounded_by_epochs_resumes_exactly_mid_epoch(tmp_path: Path, sim_dataset: Path,
                                                                       monkeypatch: pytest.MonkeyPatch):
    """max_epochs=2 (4 steps an epoch) with cosine: the schedule counts the batches, which must not set the
    data up before a resume has restored its epoch and position (stopped after step 5, in epoch 1)."""
    shared = ("trainer.max_epochs=2", "data.num_workers=2", "model.overrides.drop_path=0.3",
              "optimizer.schedule=cosine", "trainer.val_every_n_epochs=1000")
    straight, stopped = _straight_and_stopped_after_step_5(tmp_path, sim_dataset, monkeypatch, shared)
    first, second = (_state(run_dir / "checkpoints" / "last.ckpt") for run_dir in (straight, stopped))
    assert first["global_step"] == 8
    _assert_same_training_state(first, second)
    assert _losses(straight)[7] == _losses(stopped)[7]
    assert logged(straight, "lr-NAdam")[7] == pytest.approx(1e-3 * 0.01)  # the floor on the last step
