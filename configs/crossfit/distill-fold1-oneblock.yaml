# Cross-fitting fold 1: the one-block student (the shape of the shipped one-block option) from the fold's two-block
# one, as configs/distill-cmu-oneblock.yaml makes the shipped one; its hypotheses on the fold's held-out people join
# the one-block option's calibration: trainer calibrate --cross-fit runs/fold1/student-oneblock/model.safetensors.
# Relative paths are relative to this file, except `out`, which is relative to the current directory.
teacher: ../../runs/fold1/teacher/model.safetensors
student_init: ../../runs/fold1/student-shallow/model.safetensors
student_depth: 1
data: ../../../shared/data/cmu/clips.npz
teacher_sampling:
  sampler: ddim
  ddim_steps: 20
  guidance: false
  temperature: 0.8
windows: 3072
noises_per_window: 8
generate_batch: 512
batch_size: 64
iterations: 24000
time_budget_minutes: 25
lr: 2.0e-4
ema: 0.995
out: runs/fold1/student-oneblock
log_every: 200
validate_every: 1000
checkpoint_every: 1000
