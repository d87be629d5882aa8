# Stage 1, eq. 4: EDM denoising loss (classifier-free dropout p) + inverse dynamics loss.
p_uncond: 0.25
P_mean: -1.2
P_std: 1.2
goal_conditioned: false         # Diffuser-style: the last plan row is known (a goal written there)
inverse_dynamics_weight: 1.0
