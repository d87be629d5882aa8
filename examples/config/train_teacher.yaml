# Stage 1: the EDM teacher and the inverse dynamics model (eq. 4).
#   python examples/train_teacher.py                      # the cpu preset on PointMaze U-Maze
#   python examples/train_teacher.py preset=paper env=hopper-medium-expert
#   python examples/train_teacher.py run_dir=runs/teacher/X checkpoint.resume=true
defaults:
  - env: pointmaze-umaze
  - replay_buffer: windows
  - network: small
  - loss: edm
  - optim: adam
  - logger: csv
  - _self_
  - preset: cpu
  - stage_preset: teacher_${preset}

stage: teacher
seed: 0
device: auto          # auto | cpu | cuda | cuda:<i>; under torchrun each rank takes cuda:<LOCAL_RANK>
num_threads: null     # torch.set_num_threads
run_dir: runs/${stage}/${now:%Y%m%d-%H%M%S}

train:
  steps: 3000
  amp: false          # bf16 autocast (CPU or CUDA)
  compile: false      # torch.compile the networks
  checkpoint_every: 500

checkpoint:
  path: ${run_dir}/checkpoint.pt
  resume: false       # continue exactly from checkpoint.path

hydra:
  run: {dir: "${run_dir}"}
  sweep: {dir: "${run_dir}", subdir: "${hydra.job.num}"}
  job: {chdir: false}
  output_subdir: .hydra
