# @package _global_
eval: {episodes: 10, seeds: [0], num_envs: 10, cp_steps: [1, 2, 4], dd_steps: [5, 10, 20]}
