# Cross-fitting fold 2: the teacher's recipe (configs/train-cmu.yaml) with the remaining training people
# held out: the nine that neither fold 0 (S08, S16, S60) nor fold 1 (S03, S14, S38, S43, S61) holds out, so that
# with the three folds every training person is scored by a model that never saw them (a full cross-conformal
# partition, decided by that rule, not chosen). They hold 35% of the training frames, most of it S01's varied
# motions. Then configs/crossfit/distill-fold2.yaml and distill-fold2-shallow.yaml make the fold's students
# exactly as the shipped ones are made.
# Relative paths are relative to this file, except `out`, which is relative to the current directory.
data:
  path: ../../../shared/data/cmu/clips.npz
  validation_subjects: [S01, S07, S09, S10, S12, S131, S32, S49, S55]   # fold 2: the training people neither fold 0 (S08, S16, S60) nor fold 1 holds out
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
  out: runs/fold2/teacher
  log_every: 500
  validate_every: 2000
  checkpoint_every: 1000
