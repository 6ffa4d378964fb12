# Distil a teacher fine-tuned on a cell (configs/finetune-cell.yaml) into the serving two-block student:
# trainer distill --config configs/distill-cell.yaml. The pairs come from what the teacher was trained
# on: CMU's training subjects (`data`, `train_subjects`) and the cell's training session (`extra_data`: the
# train split of trainer import-recordings' output); the validation clips of the teacher and of its base
# stay out. The student starts from the serving student (`student_init`), not from scratch. Then
# `trainer calibrate` and `trainer compare` (docs/training.md). Relative paths are relative to
# this file, except `out`, which is relative to the current directory.
teacher: ../runs/cell-teacher/model.safetensors
student_init: ../edge/assets/transfusion-cmu.safetensors
student_depth: 2
data: ../../shared/data/cmu/clips.npz
train_subjects: [S01, S03, S07, S08, S09, S10, S12, S131, S14, S16, S32, S38, S43, S49, S55, S60, S61]
extra_data: [../runs/cell.npz]
teacher_sampling:
  sampler: ddim
  ddim_steps: 20
  guidance: false
  temperature: 0.8
windows: 3072
noises_per_window: 8
generate_batch: 512
batch_size: 64
iterations: 2000                   # ~3 min on 2 CPU cores after ~5 min of teacher pairs
time_budget_minutes: 14
lr: 1.0e-4
ema: 0.995
out: runs/cell-student
log_every: 200
validate_every: 1000
checkpoint_every: 1000
