# PointMaze Large (Gymnasium-Robotics), data from the project's waypoint controller: `cplan data make pointmaze-large`.
# goal_key appends the goal to the state (data and environment), which makes the plans goal-conditioned.
name: pointmaze-large
dataset_id: cplan/pointmaze/large-v0
task: pointmaze-large
goal_key: desired_goal
datasets_root: null   # Minari datasets root; null: $MINARI_DATASETS_PATH or ~/.minari/datasets
cache_root: null      # converted-data cache; null: $TORCHRL_CPLAN_CACHE or ~/.cache/torchrl_cplan
gym_id: PointMaze_Large-v3
gym_kwargs: {continuing_task: true, reset_target: false, reward_type: sparse}
max_episode_steps: 800
reference_scores: null  # [min, max] returns to normalise scores by; null: the package's table
