# A small temporal U-Net (dim 32, dim_mults (1, 2, 4), about 1M parameters with C + H = 40): the CPU preset.
dim: 32
dim_mults: [1, 2, 4]
kernel_size: 5
inverse_dynamics_hidden: [256, 256]
action_low: -1.0
action_high: 1.0
sigma_data: 0.5
sigma_min: 0.002
sigma_max: 80.0
