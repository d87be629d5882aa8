# Stage 1: the EDM teacher and the inverse dynamics model (eq. 4), long preset (the presets: train_teacher.yaml,
# train_teacher_long.yaml, train_teacher_paper.yaml, chosen with --config-name; every value is where it takes effect).
# The long preset: the cpu preset's networks and batch, trained for a converged run on 2 cores (hours,
# resumable; benchmarks/scores.py --until-plateau stops each stage on the evaluation seed). Float32: at 20k teacher
# steps hopper-medium-expert seed 0 scored DD N = 20 91.4 in float32 and 42.1 with train.amp=true (bf16 autocast,
# 1.2-1.3x faster here), 50 episodes each, at equal training loss (docs/results.md).
# EMA 0.9995 per step (a 2,000-step average, Decision Diffuser's 0.995 every 10 steps): on the same weights the
# earlier 0.995 (200 steps) scored 22.4 ± 4.6 lower at 34k steps, and 15.4 ± 5.5 higher at 11k, 50 episodes each
# (docs/results.md, 2026-12-22): the long average pays off once the fit has stopped improving.
#   python examples/train_teacher.py --config-name train_teacher_long env=hopper-medium-expert
#   python examples/train_teacher.py --config-name train_teacher_long run_dir=runs/teacher/X checkpoint.resume=true
defaults:
  - env: pointmaze-umaze   # the data and its environment: examples/config/env/<name>.yaml
  - logger: csv            # csv | tensorboard | wandb | none
  - _self_

stage: teacher
preset: long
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
  ema_decay: 0.9995 # EMA of the sampling weights, a 2,000-step average (0: raw weights; a resume takes this value)
  ema_rampup_ratio: null # EDM's EMA ramp: a half-life of this share of the steps so far, up to ema_decay (EDM: 0.05)

train:
  steps: 40000
  amp: false          # bf16 autocast (CPU or CUDA), float32 weights
  compile: false      # torch.compile the networks
  checkpoint_every: 1000

checkpoint:
  path: ${run_dir}/checkpoint.pt
  resume: false       # continue exactly from checkpoint.path

hydra:
  run: {dir: "${run_dir}"}
  sweep: {dir: "${run_dir}", subdir: "${hydra.job.num}"}
  job: {chdir: false}
  output_subdir: .hydra
