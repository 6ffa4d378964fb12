# A one-block one-step student  (a cheaper network for cells with several people):
# trainer distill --config configs/distill-cmu-oneblock.yaml. The teacher's pairs as for the shipped
# student (configs/distill-cmu.yaml); the student starts from the middle block of the shipped two-block student.
# Relative paths are relative to this file, except `out`, which is relative to the current directory.
teacher: ../edge/assets/crossfit/fold0-teacher.safetensors
student_init: ../edge/assets/crossfit/fold0-student-2block.safetensors
student_depth: 1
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
iterations: 24000
time_budget_minutes: 25
lr: 2.0e-4
ema: 0.995
out: runs/student-oneblock
log_every: 200
validate_every: 1000
checkpoint_every: 1000
