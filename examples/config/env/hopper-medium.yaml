# Hopper-v5 medium, generated locally with the D4RL recipe: `cplan data make hopper-medium` (not the D4RL files).
name: hopper-medium
dataset_id: cplan/hopper/medium-v0
task: hopper
goal_key: null
datasets_root: null
cache_root: null
gym_id: Hopper-v5
gym_kwargs: {}
max_episode_steps: 1000
reference_scores: null  # [min, max] returns to normalise scores by; null: the package's table
