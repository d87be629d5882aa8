# @package _global_
network: {dim: 128, dim_mults: [1, 4, 8]}
replay_buffer: {batch_size: 512, history_length: 8, horizon: 32}
loss: {p_uncond: 0.25}
optim: {lr: 1.0e-4, warmup_steps: 0, ema_decay: 0.999}
train: {steps: 200000, checkpoint_every: 10000}
