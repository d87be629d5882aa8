name: adam          # adam | adamw
lr: 1.0e-4
weight_decay: 0.0
warmup_steps: 0     # linear warm-up, then constant
grad_clip: 1.0      # max global gradient norm (null: no clipping)
ema_decay: 0.999    # EMA of the weights used for sampling (0: raw weights)
