# Cross-fitting fold 2: the four-block one-step student of the fold's teacher, as configs/distill-cmu.yaml makes
# the shipped one. Relative paths are relative to this file, except `out`, which is relative to the current directory.
teacher: ../../runs/fold2/teacher/model.safetensors
data: ../../../shared/data/cmu/clips.npz
teacher_sampling:
  sampler: ddim
  ddim_steps: 20
  guidance: false        # the Eq. 11 replacement draws fresh noise each step; off keeps the map deterministic
  temperature: 0.8       # the shipped sampling temperature, chosen on the validation clips
windows: 3072            # training windows of the teacher's training subjects ...
noises_per_window: 8     # ... each with 8 noise samples: 24,576 pairs
generate_batch: 512
batch_size: 64
iterations: 4000
time_budget_minutes: 14
lr: 1.0e-4
ema: 0.995
out: runs/fold2/student
log_every: 200
validate_every: 1000
checkpoint_every: 1000
