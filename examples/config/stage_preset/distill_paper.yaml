# @package _global_
replay_buffer: {batch_size: 512}
loss: {num_scales: 40, guidance_scale_min: 0.0, guidance_scale_max: 1.0, target_ema: 0.95}
optim: {lr: 1.0e-4, warmup_steps: 0, ema_decay: 0.999}
train: {steps: 200000, checkpoint_every: 10000}
