# Cross-fitting fold 2: the two-block student (the shape of the edge default) from the fold's four-block one, as
# configs/distill-cmu-shallow.yaml makes the shipped one; its hypotheses on the fold's held-out people join the
# shipped envelope's calibration: trainer calibrate --cross-fit runs/fold2/student-shallow/model.safetensors.
# Relative paths are relative to this file, except `out`, which is relative to the current directory.
teacher: ../../runs/fold2/teacher/model.safetensors
student_init: ../../runs/fold2/student/model.safetensors
student_depth: 2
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
iterations: 8000
time_budget_minutes: 14
lr: 2.0e-4
ema: 0.995
out: runs/fold2/student-shallow
log_every: 200
validate_every: 1000
checkpoint_every: 1000
