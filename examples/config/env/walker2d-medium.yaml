# Walker2d-v5 medium, generated locally with the D4RL recipe: `cplan data make walker2d-medium` (not the D4RL files).
name: walker2d-medium
dataset_id: cplan/walker2d/medium-v0
task: walker2d
goal_key: null
datasets_root: null
cache_root: null
gym_id: Walker2d-v5
gym_kwargs: {}
max_episode_steps: 1000
reference_scores: null  # [min, max] returns to normalise scores by; null: the package's table
