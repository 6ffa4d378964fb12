# The final model: the teacher's recipe (configs/train-cmu.yaml: every choice in it made on held-out
# people) trained on all 17 training subjects, none held out, so that no training motion is given up for
# the calibration. Its envelope is calibrated cross-conformally by the two folds, whose models held people
# out (trainer calibrate --cross-fit: fold 0, the leave-subjects-out chain of configs/train-cmu.yaml, and
# fold 1, configs/crossfit/); the final model is calibrated by models that stand in for it.
# Then configs/final/distill-all.yaml and distill-all-shallow.yaml make its students as the shipped ones are made.
# Relative paths are relative to this file, except `out`, which is relative to the current directory.
data:
  path: ../../../shared/data/cmu/clips.npz
  validation_fraction: 0.0   # no clip and no person held out: the folds hold people out for it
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
  out: runs/all/teacher
  log_every: 500
  validate_every: 2000
  checkpoint_every: 1000
