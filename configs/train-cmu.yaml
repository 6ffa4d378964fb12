# The teacher of the leave-subjects-out chain (fold 0): 15,000 iterations of batch 64, about 42 minutes on one core.
# The data is the shared CMU motion capture in the benchmark layout (clips.npz + meta.json); point
# data.path at your own copy. Relative paths are relative to this file.
data:
  path: ../../shared/data/cmu/clips.npz
  # leave-subjects-out: these training subjects are held out whole; the temperature, the
  # recipe's choices, the distillation's stopping and the calibration are all fitted on them, never on the
  # test subjects, and no student trains on them
  validation_subjects: [S08, S16, S60]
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
  out: runs/cmu              # relative to the current directory
  log_every: 500
  validate_every: 2000
  checkpoint_every: 1000
