# Stage 2: guided consistency distillation of the student from a stage-1 checkpoint (Algorithm 1), long preset.
# The long preset: the cpu preset's networks and batch, trained for a converged run on 2 cores (hours,
# resumable; benchmarks/scores.py --until-plateau stops each stage on the evaluation seed). Float32: at 20k teacher
# steps hopper-medium-expert seed 0 scored DD N = 20 91.4 in float32 and 42.1 with train.amp=true (bf16 autocast,
# 1.2-1.3x faster here), 50 episodes each, at equal training loss (docs/results.md).
#   python examples/distill.py --config-name distill_long teacher_checkpoint=runs/teacher/X/checkpoint.pt
defaults:
  - logger: csv
  - _self_

stage: distill
preset: long
seed: 0
device: auto
num_threads: null
run_dir: runs/${stage}/${now:%Y%m%d-%H%M%S}
teacher_checkpoint: ???   # a stage-1 checkpoint; the network, data, normaliser and returns come from it
dataset:
  datasets_root: null     # null: the one recorded in the checkpoint (or Minari's default)
  cache_root: null

replay_buffer:            # windows of the teacher's C, H, discount and normaliser (from its checkpoint)
  batch_size: 256
  start_steps: null        # null: as the teacher was trained (its replay_buffer.start_steps / start_share)
  start_share: null

loss:                     # Algorithm 1
  num_scales: 40                  # N of the Karras grid (eq. 2)
  guidance_scale_min: 0.0         # w ~ U[w_min, w_max]
  guidance_scale_max: 1.0
  solver: heun                    # teacher ODE step: heun | euler
  distance: l2                    # l2 | pseudo_huber
  weighting: uniform              # uniform (lambda = 1) | inverse_step (1 / (t_{n+1} - t_n), iCT)
  target_ema: 0.95                # mu of the target network theta^- (SoftUpdate eps)
  goal_conditioned: null          # null: as the teacher was trained
  next_state_weight: 1.0          # weight of the next-state row C+1 in the row mean (1: the paper's; authors' code: 10)
  zero_start_sigma: null          # a temperature-0 plan's first time s: a share of inputs on its path (null: off)
  zero_start_share: 0.0           # that share of the windows with t_{n+1} <= s
  zero_start_ode_steps: 0         # K > 0: also pull the student's output at (0, s) to the teacher's K-level plan
  zero_start_ode_share: 0.25      # the share of the batch that term takes
  zero_start_ode_weight: 1.0      # its weight (loss_zero_start)

optim:
  name: adam
  lr: 1.0e-4
  weight_decay: 0.0
  warmup_steps: 100
  decay_steps: null        # null: constant after the warm-up; else a cosine to min_lr at this step (not the run length)
  min_lr: 0.0
  grad_clip: 1.0
  ema_decay: 0.99
  ema_rampup_ratio: null # EDM's EMA ramp: a half-life of this share of the steps so far, up to ema_decay (EDM: 0.05)

train:
  steps: 8000
  amp: false
  inference_amp: false  # bf16 autocast of the no-grad teacher step and target network only (train.amp: all)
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
