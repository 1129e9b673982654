# Base of the paper-row configs (womd/*, one per row of the paper's results table; the README's
# "Paper rows" table maps them): the challenge grid at paper size, trained as the authors' code trained
# (YoushaaMurhij/OFMPNet tools/train.py), with what the paper states noted where the two differ.
# docs/fidelity.md has every source. Point data.root at the WOMD folder that holds
# tf_example/{training,validation}, or set data.train / data.val to paths or globs.
name: womd
out_dir: runs
seed: 0
model:
  preset: paper          # dropout 0.1 in the trajectory and cross-attention layers, as the paper states
data:
  root: data/womd
  batch_size: 3          # per device: the paper's 3 (on 6 V100s); the original's default is 2 (tools/train.py:380)
  num_workers: 8
  shuffle_buffer: 64
  val_scenes: 2000       # per rank, for the validation during training; `ofmpnet evaluate` scores all
loss:
  # The original's effective balance (OFMPNet core/losses/loss.py, OGMFlow_loss with tools/train.py:31-34,
  # 136-137) with its defects fixed; the factors that the fixes took out of the formula are in the weights.
  observed_weight: 1000.0  # focal + BCE, x1000, mean over cells and waypoints: as loss.py:204-223
  occluded_weight: 1000.0
  # The original's L1 is over half the flow cells (loss.py:320), twice the mean L1; losses.py takes the
  # mean, so the weight is 2. The plain rows train without time weights, the WL row with them.
  flow_weight: 2.0
  time_weighting: none
  trace_weight: 1000.0     # loss.py:177-179, on the predicted occupancy (the original used the true one)
optimizer:
  name: nadam            # the original code (tools/train.py:138); the paper states Adam
  lr: 1.0e-4
  lr_step_epochs: 3      # x0.5 every 3 epochs (tools/train.py:139), 15 epochs (tools/train.py:381)
  lr_gamma: 0.5
trainer:
  max_epochs: 15
  precision: auto        # bf16-mixed on GPUs that support it (and CPUs where measured faster), else fp32 (the original trained in fp32)
  gradient_clip_val: null  # neither the paper nor the original clips
  log_every_n_steps: 50
  val_check_interval: 5000
  checkpoint_every_n_steps: 1000
  num_images: 4
