# @package _global_
eval: {episodes: 50, seeds: [0, 1, 2], num_envs: 10, cp_steps: [1, 2, 4], dd_steps: [5, 10, 20, 40]}
