# @package _global_
network: {dim: 32, dim_mults: [1, 2, 4]}
replay_buffer: {batch_size: 256, history_length: 8, horizon: 32}
loss: {p_uncond: 0.25}
optim: {lr: 1.0e-3, warmup_steps: 200, ema_decay: 0.995}
train: {steps: 40000, checkpoint_every: 1000, amp: false}
