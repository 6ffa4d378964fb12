# The paper's Human3.6M setting (TransFusion, RA-L 2024), for users who hold that dataset in the
# benchmark layout (data_3d_h36m.npz + a meta.json with joint_names, parents, fps, up_axis, split).
# 25 observed + 100 predicted frames at 50 Hz, 20 DCT rows, 9 SE-Transformer layers of width 512.
# Epochs are counted as in the published code: 5,000 windows per epoch at batch 64 (~78 iterations).
data:
  path: ../data/h36m/data_3d_h36m.npz   # bring your own; relative to this file
  validation_fraction: 0.05
model:
  observed: 25
  horizon: 100
  dct_rows: 20
  width: 512
  heads: 8
  depth: 9
  ff_width: 1024
  dropout: 0.2
  prediction: eps            # the paper; x0 / v are the alternatives
  diffusion_steps: 1000
  schedule: cosine
  coordinates: root_relative # the benchmark's
  normalise: none
optim:
  batch_size: 64
  iterations: 78000          # ~1000 epochs
  lr: 3.0e-4
  lr_schedule: step
  lr_decay: 0.8              # x0.8 ...
  lr_decay_every: 7800       # ... every 100 epochs
  ema: 0.995
  condition_drop: 0.2
  rotate: true
  mirror: true
sampling:
  sampler: ddim
  ddim_steps: 100
  guidance: true
  guidance_scale: 1.0
run:
  out: runs/h36m
  log_every: 200
  validate_every: 2000
  checkpoint_every: 2000
