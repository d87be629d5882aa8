# Stage 2: guided consistency distillation of the student from a stage-1 checkpoint (Algorithm 1).
#   python examples/distill.py teacher_checkpoint=runs/teacher/X/checkpoint.pt
defaults:
  - replay_buffer: windows
  - loss: consistency
  - optim: adam
  - logger: csv
  - _self_
  - preset: cpu
  - stage_preset: distill_${preset}

stage: distill
seed: 0
device: auto
num_threads: null
run_dir: runs/${stage}/${now:%Y%m%d-%H%M%S}
teacher_checkpoint: ???   # a stage-1 checkpoint; the network, data, normaliser and returns come from it
dataset:
  datasets_root: null     # null: the one recorded in the checkpoint (or Minari's default)
  cache_root: null

train:
  steps: 1500
  amp: false
  compile: false
  checkpoint_every: 500

checkpoint:
  path: ${run_dir}/checkpoint.pt
  resume: false

hydra:
  run: {dir: "${run_dir}"}
  sweep: {dir: "${run_dir}", subdir: "${hydra.job.num}"}
  job: {chdir: false}
  output_subdir: .hydra
