# The final model's two-block student, as configs/distill-cmu-shallow.yaml makes the shipped one (the pairs
# of configs/final/distill-all.yaml: copy runs/all/student/pairs.pt into runs/all/student-shallow/ first).
# Relative paths are relative to this file, except `out`, which is relative to the current directory.
teacher: ../../runs/all/teacher/model.safetensors
student_init: ../../runs/all/student/model.safetensors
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
out: runs/all/student-shallow
log_every: 200
validate_every: 1000
checkpoint_every: 1000
