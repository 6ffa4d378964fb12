# The paper's HumanEva-I setting, for users who hold that dataset in the benchmark layout
# (data_3d_humaneva15.npz + meta.json): 15 observed + 60 predicted frames at 60 Hz, 5 layers.
data:
  path: ../data/humaneva/data_3d_humaneva15.npz   # bring your own; relative to this file
  validation_fraction: 0.05
model:
  observed: 15
  horizon: 60
  dct_rows: 15
  width: 512
  heads: 8
  depth: 5
  ff_width: 1024
  dropout: 0.2
  prediction: eps
  coordinates: root_relative
  normalise: none
optim:
  batch_size: 64
  iterations: 39000          # ~500 epochs of 5,000 windows
  lr: 3.0e-4
  lr_schedule: step
  lr_decay: 0.8
  lr_decay_every: 7800
  ema: 0.995
  condition_drop: 0.2
sampling:
  ddim_steps: 100
run:
  out: runs/humaneva
