# HalfCheetah-v5 medium-replay, generated locally with the D4RL recipe: `cplan data make halfcheetah-medium-replay` (not the D4RL files).
name: halfcheetah-medium-replay
dataset_id: cplan/halfcheetah/medium-replay-v0
task: halfcheetah
goal_key: null
datasets_root: null
cache_root: null
gym_id: HalfCheetah-v5
gym_kwargs: {}
max_episode_steps: 1000
reference_scores: null  # [min, max] returns to normalise scores by; null: the package's table
