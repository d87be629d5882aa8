# Stage 1: the EDM teacher and the inverse dynamics model (eq. 4), cpu preset (the presets: train_teacher.yaml,
# train_teacher_long.yaml, train_teacher_paper.yaml, chosen with --config-name; every value is where it takes effect).
# The cpu preset: sized so that each stage runs in minutes on 2 cores and still learns (a ~1M-parameter
# U-Net, batch 256, a larger learning rate with warm-up).
#   python examples/train_teacher.py env=hopper-medium-expert
#   python examples/train_teacher.py run_dir=runs/teacher/X checkpoint.resume=true
defaults:
  - env: pointmaze-umaze   # the data and its environment: examples/config/env/<name>.yaml
  - logger: csv            # csv | tensorboard | wandb | none
  - _self_

stage: teacher
preset: cpu
seed: 0
device: auto          # auto | cpu | cuda | cuda:<i>; under torchrun each rank takes cuda:<LOCAL_RANK>
num_threads: null     # torch.set_num_threads
run_dir: runs/${stage}/${now:%Y%m%d-%H%M%S}

network:              # a small temporal U-Net (about 1M parameters with C + H = 40) and the inverse dynamics MLP
  dim: 32
  dim_mults: [1, 2, 4]
  kernel_size: 5
  inverse_dynamics_hidden: [256, 256]
  action_low: -1.0
  action_high: 1.0
  sigma_data: 0.5
  sigma_min: 0.002
  sigma_max: 80.0

replay_buffer:        # trajectory windows [B, C + H, D] and (s, a, s') transitions of the same batch size
  batch_size: 256
  history_length: 8     # C
  horizon: 32           # H
  gamma: 0.99           # return-to-go discount
  truncation: bootstrap # tails of truncated episodes: bootstrap | ignore
  normalizer: gaussian  # gaussian | minmax
  start_steps: 0        # with start_share: oversample windows centred on each episode's first start_steps steps
  start_share: 0.0      # the share of each batch drawn there (0.0: uniform over all steps, the paper's)

loss:                 # eq. 4: EDM denoising loss (classifier-free dropout p) + inverse dynamics loss
  p_uncond: 0.25
  P_mean: -1.2
  P_std: 1.2
  goal_conditioned: false         # Diffuser-style: the last plan row is known (a goal written there)
  next_state_weight: 1.0          # weight of the next-state row C+1 in the row mean (1: the paper's; authors' code: 10)
  inverse_dynamics_weight: 1.0

optim:
  name: adam          # adam | adamw
  lr: 1.0e-3
  weight_decay: 0.0
  warmup_steps: 200 # linear warm-up, then constant
  decay_steps: null        # null: constant after the warm-up; else a cosine to min_lr at this step (not the run length)
  min_lr: 0.0
  grad_clip: 1.0      # max global gradient norm (null: no clipping)
  ema_decay: 0.995  # EMA of the weights used for sampling (0: raw weights; a resume takes this value)
  ema_rampup_ratio: null # EDM's EMA ramp: a half-life of this share of the steps so far, up to ema_decay (EDM: 0.05)

train:
  steps: 3000
  amp: false          # bf16 autocast (CPU or CUDA), float32 weights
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
