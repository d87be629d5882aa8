# PointMaze U-Maze (Gymnasium-Robotics), data from the project's waypoint controller: `cplan data make pointmaze-umaze`.
# goal_key appends the goal to the state (data and environment), which makes the plans goal-conditioned.
name: pointmaze-umaze
dataset_id: cplan/pointmaze/umaze-v0
task: pointmaze-umaze
goal_key: desired_goal
datasets_root: null   # Minari datasets root; null: $MINARI_DATASETS_PATH or ~/.minari/datasets
cache_root: null      # converted-data cache; null: $TORCHRL_CPLAN_CACHE or ~/.cache/torchrl_cplan
gym_id: PointMaze_UMaze-v3
gym_kwargs: {continuing_task: true, reset_target: false, reward_type: sparse}
max_episode_steps: 300
reference_scores: null  # [min, max] returns to normalise scores by; null: the package's table
