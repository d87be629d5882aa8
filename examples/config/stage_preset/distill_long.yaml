# @package _global_
replay_buffer: {batch_size: 256}
loss: {num_scales: 40, guidance_scale_min: 0.0, guidance_scale_max: 1.0, target_ema: 0.95}
optim: {lr: 1.0e-4, warmup_steps: 100, ema_decay: 0.99}
train: {steps: 8000, checkpoint_every: 500, amp: false}
