# @package _global_
eval: {episodes: 50, seeds: [0], num_envs: 25, cp_steps: [1, 2, 4], dd_steps: [5, 10, 20]}
