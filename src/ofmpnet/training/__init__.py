"""`ofmpnet train`: PyTorch Lightning training on record shards, from a 2-core CPU to many GPUs.

Samples are built on the fly in the DataLoader workers (`SceneShards` + `SampleBuilder`), so there is no
preprocessing. Lightning runs it on CPU, one GPU, several GPUs or nodes (DDP: `torchrun` or SLURM launches
are detected; see the README), with bf16 autocast where the GPU has it (or the CPU runs it faster), gradient
clipping and a progress bar. Logs go to `RUN/tensorboard` and `RUN/csv/version_<n>/metrics.csv` (one version
per start or resume). Checkpoints:

- `RUN/checkpoints/last.ckpt` every `checkpoint_every_n_steps`, at each epoch's end and when the run
  stops; `best.ckpt` by the validation metric `trainer.monitor` (flow-grounded AUC by default);
- SIGINT (Ctrl-C) or SIGTERM (SLURM's notice before it pre-empts a job) stops the run at the end of the step
  under way (after the validation under way, if one is), with `last.ckpt` saved there: `train` raises
  `signals.Interrupted` saying so, and `--resume` continues as if nothing had happened. Further signals
  are ignored (SIGKILL stops at once, keeping the last save);
- written atomically and durably (`checkpoint.write_checkpoint`), read with `weights_only=True` only;
- `--resume` continues exactly: model, optimizer, scheduler, step, epoch and the position in the epoch's
  data (how many scenes each data consumer has delivered); random numbers are drawn per step from (seed,
  step, rank).

Under DDP the ranks' mean gradient is that of one process holding the global batch (the flow term's cell
counts and the soft-IoU terms' sums are taken over the ranks; see `losses`), clipped after DDP's all-reduce,
so N processes of batch B train the model of 1 process of batch N x B up to float rounding (which the
trace cross-entropy amplifies within a few steps, as it does thread counts: tools/ddp_drift.py), as far as
the data give them the same scenes. Not so with dropout or drop-path on (the paper presets; the small presets
have them off): their draws come from each rank's own stream.

The modules, after Lightning's own layout:

    trainer       `train` and `build_trainer` (the Trainer of a run config), the run folder, one clean log,
                  the hardware and precision; `logged` reads what a run logged
    module        `OccupancyFlowModule`: the model, its loss, optimizer, schedule and validation metrics
    data          `ShardDataModule` and its `ShardLoader`s; `DataPosition`, the data position in checkpoints
    checkpoints   `last.ckpt` (`LastCheckpoint`, which stops on a signal), atomic checkpoint I/O,
                  `last_checkpoint` and `saved_step` of a run folder
    callbacks     `Throughput` and `TrainingClock`, meters of a fit
    schedule      the learning-rate schedules (`optimizer.schedule`: step, or cosine and linear to the end of
                  the budget) and the moving average of the weights (`trainer.ema_decay`)

Importing it changes no global state (warnings filters included: `train` silences its own, while it runs).
"""

from ofmpnet.training.checkpoints import last_checkpoint, saved_step
from ofmpnet.training.data import ShardDataModule
from ofmpnet.training.module import OccupancyFlowModule
from ofmpnet.training.trainer import build_trainer, cpu_bf16_is_faster, logged, train

__all__ = [
    "OccupancyFlowModule",
    "ShardDataModule",
    "build_trainer",
    "cpu_bf16_is_faster",
    "last_checkpoint",
    "logged",
    "saved_step",
    "train",
]
