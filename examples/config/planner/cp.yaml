# The consistency planner (student, N consistency steps, the guidance scale w as its input).
method: cp
num_steps: 2
times: null           # the N step times t_N > ... (null: evenly spaced indices of the 40-scale Karras grid)
sigma_max: null       # the first time of that grid (null: the student's T = 80; with eval.compare, CP only)
temperature: 1.0      # scale of all the sampler's noise (1: the model's distribution; DD's code: 0.5; with eval.compare, both)
episode_latent: false  # true: one initial latent per episode, reused by every plan (false: a fresh one per plan, the paper's)
guidance_scale: 1.0
target_return: 1.0     # normalised return-to-go condition
return_condition: fixed  # fixed: target_return at every step (the paper); reduce: updated by the rewards received
compile: false         # torch.compile the denoiser: true (CUDA graphs on GPU, inductor on CPU) or {mode: ...}
consistency_function: null  # diagnostic: per step 'student' or 'ode' (the teacher's guided ODE from that time)
ode_steps: 10          # Heun levels of each 'ode' step
