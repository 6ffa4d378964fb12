# A two-block one-step student for cells with several people (half the network's cost per hypothesis):
# trainer distill --config configs/distill-cmu-shallow.yaml. The teacher's pairs as for the four-block
# student (configs/distill-cmu.yaml: copy runs/student/pairs.pt into runs/student-shallow/ first); the
# student starts from the four-block student's outer blocks.
# Relative paths are relative to this file, except `out`, which is relative to the current directory.
teacher: ../runs/cmu/model.safetensors
student_init: ../runs/student/model.safetensors
student_depth: 2
data: ../../shared/data/cmu/clips.npz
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
out: runs/student-shallow
log_every: 200
validate_every: 1000
checkpoint_every: 1000
