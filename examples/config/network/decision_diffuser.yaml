# Decision Diffuser's temporal U-Net (dim 128, dim_mults (1, 4, 8), kernel 5) and inverse dynamics MLP (256, 256).
dim: 128
dim_mults: [1, 4, 8]
kernel_size: 5
inverse_dynamics_hidden: [256, 256]
action_low: -1.0
action_high: 1.0
sigma_data: 0.5
sigma_min: 0.002
sigma_max: 80.0
