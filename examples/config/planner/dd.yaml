# The Decision Diffuser baseline (teacher, Heun with N noise levels, classifier-free guidance w).
method: dd
num_steps: 20
guidance_scale: 1.0
target_return: 1.0
return_condition: fixed  # fixed: target_return at every step (the paper); reduce: updated by the rewards received
S_churn: 0.0           # EDM's stochastic churn (0: the deterministic ODE); with eval.compare, every DD point
sigma_max: null        # the first noise level of the schedule (null: the teacher's T = 80; with eval.compare, DD only)
temperature: 1.0      # scale of all the sampler's noise (1: the model's distribution; DD's code: 0.5; with eval.compare, both)
episode_latent: false  # true: one initial latent per episode, reused by every plan (false: a fresh one per plan, the paper's)
compile: false         # torch.compile the denoiser: true (CUDA graphs on GPU, inductor on CPU) or {mode: ...}
