# Cross-fitting fold 1: the teacher's recipe (configs/train-cmu.yaml) with other people held out, so
# that the shipped envelope is calibrated on more people than the shipped teacher leaves out (docs/model-card.md;
# `python -m bench.calibration_transfer`). The held-out people were drawn by a rule, not chosen: the 14 subjects the
# shipped teacher trains on, shuffled by numpy's default_rng(1), taken in that order until they hold 20% of the
# training frames or more (they hold 35%, most of it S61's salsa). Then configs/crossfit/distill-fold1.yaml and
# distill-fold1-shallow.yaml make the fold's two-block student exactly as the shipped one is made.
# Relative paths are relative to this file, except `out`, which is relative to the current directory.
data:
  path: ../../../shared/data/cmu/clips.npz
  validation_subjects: [S03, S14, S38, S43, S61]   # fold 1 (the shipped teacher holds out S08, S16, S60)
model:
  observed: 25               # 0.5 s at 50 Hz
  horizon: 100               # 2 s
  dct_rows: 20
  width: 128
  heads: 8
  depth: 4
  ff_width: 256
  dropout: 0.1
  prediction: x0             # few-step sampling and distillation work better on x0 than on eps
  coordinates: global        # the root trajectory is predicted too, so hypotheses live in the cell's frame
  heading: canonical         # windows turned so the person faces +x at the last observed frame
  target: residual           # diffuse the departure from the last observed pose: lower error than the window target
                             # on another lab's motion (bandai-eval), a little higher on CMU's held-out people
                             # (python -m bench.generalisation; the figures are in docs/results/)
  proportions: canonical     # every window retargeted to the training data's median bones first (another lab's
                             # skeleton differs): lower error on both labs
  normalise: features
  condition_normalise: dct
  condition_rows: true       # each observation DCT row is added to its motion token as well
optim:
  batch_size: 64
  iterations: 15000
  lr: 3.0e-4
  lr_schedule: cosine
  warmup: 200
  ema: 0.995
  condition_drop: 0.2
  rotate: false              # heading is canonical: rotation about the up axis adds nothing
  mirror: true
sampling:                    # what the checkpoint records as its default sampling
  ddim_steps: 100
  temperature: 0.8           # initial-noise scale, chosen on the validation clips (1.0 is the paper's)
run:
  out: runs/fold1/teacher
  log_every: 500
  validate_every: 2000
  checkpoint_every: 1000
