# HalfCheetah-v5 medium-expert, generated locally with the D4RL recipe: `cplan data make halfcheetah-medium-expert` (not the D4RL files).
# The recipe measured on it (docs/results.md, "The student's first call, taught directly"; CP N = 2 91.7 against DD
# N = 20 92.9 on training seed 0), on the long preset: teacher replay_buffer.gamma=1.0 replay_buffer.truncation=ignore
# replay_buffer.horizon=4 loss.next_state_weight=10 (30k steps); student loss.distance=pseudo_huber
# loss.next_state_weight=10 loss.guidance_scale_max=6.0 optim.decay_steps=4000 loss.zero_start_sigma=2.5
# loss.zero_start_share=1.0 loss.zero_start_ode_steps=10 train.steps=4000; both planners planner.temperature=0.0
# planner.return_condition=reduce, DD at w = 1 from planner.sigma_max=2.5, CP at w = 3 and planner.times=[2.5,0.2].
# Pick the teacher's checkpoint from the deployed start (benchmarks/scores.py --curve-sigma-max 2.5): on training seed 1
# a curve from T = 80 stopped at 20k steps (DD N = 20 60.9, CP N = 2 60.8), while from 2.5 that teacher scored 62.1,
# 76.2 and 85.2 at 20k, 30k and 40k steps (seed 1000).
name: halfcheetah-medium-expert
dataset_id: cplan/halfcheetah/medium-expert-v0
task: halfcheetah
goal_key: null
datasets_root: null
cache_root: null
gym_id: HalfCheetah-v5
gym_kwargs: {}
max_episode_steps: 1000
reference_scores: null  # [min, max] returns to normalise scores by; null: the package's table
