# Base of the small experiments: 128x128 models that train on a 2-core CPU, on simulated data
# (`ofmpnet simulate --out data/sim --scenes 400 --shards 4`, WOMD's folder layout).
name: small
out_dir: runs
seed: 0
model:
  preset: small
data:
  root: data/sim
  batch_size: 4
  num_workers: 1
  shuffle_buffer: 32
  val_scenes: 64
optimizer:
  name: nadam
  lr: 1.0e-3
  lr_step_epochs: 3
  lr_gamma: 0.5
trainer:
  max_epochs: 15
  precision: 32-true
  log_every_n_steps: 10
  checkpoint_every_n_steps: 100
  num_images: 2
