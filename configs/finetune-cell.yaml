# Fine-tune the shipped teacher on a cell's own recordings, without forgetting CMU (the recipe, docs/training.md:
# lr 1e-4 and CMU at 0.5, chosen over lr 5e-5 and 0.75 on validation data by `python -m bench.adaptation`).
# Then distil it (configs/distill-cell.yaml), calibrate, `trainer compare` against the serving model, and
# deploy by replacing the configured checkpoint file (edge-predict swaps it in without a restart).
#
#   trainer import-recordings recordings/ --out runs/cell.npz --report runs/cell-quality.json
#   trainer train --config configs/finetune-cell.yaml
#
# Relative paths are relative to this file. The model section must be the teacher's (a different shape is
# refused, naming run.init_from); a distilled student is refused as a base.
data:
  path: ../runs/cell.npz           # the cell's sessions (trainer import-recordings): its train split
  validation_fraction: 0.1         # of the cell's training clips, held out (the validation session stays out)
  mix:
    - path: ../../shared/data/cmu/clips.npz   # half of every batch from the original data: no
      weight: 0.5                  # forgetting (less the base's validation clips, kept out to measure it)
model:                             # the shipped teacher's shape (configs/train-cmu.yaml)
  observed: 25
  horizon: 100
  dct_rows: 20
  width: 128
  heads: 8
  depth: 4
  ff_width: 256
  dropout: 0.1
  prediction: x0
  coordinates: global
  heading: canonical
  target: residual
  proportions: canonical     # the teacher's: a fine-tune keeps its bones
  normalise: features
  condition_normalise: dct
  condition_rows: true
optim:
  batch_size: 64
  iterations: 1500                 # ~5 min on 2 CPU cores
  lr: 1.0e-4                       # a third of the original's: adapt, do not retrain
  lr_schedule: cosine
  warmup: 100
  ema: 0.995
  condition_drop: 0.2
  rotate: false
  mirror: true
sampling:
  ddim_steps: 100
  temperature: 0.8
run:
  out: runs/cell-teacher
  init_from: ../edge/assets/transfusion-cmu-teacher.safetensors   # the normalisation comes with it
  log_every: 250
  validate_every: 500
  checkpoint_every: 500
