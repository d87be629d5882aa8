# The planner's guidance scale w and number of sampling steps N (consistency planner by default; add
# `planner: {value: dd}` for the Decision Diffuser baseline). Evaluates a fixed checkpoint (the quickstart's by default).
#   wandb sweep examples/sweeps/planner_guidance_steps.yaml && wandb agent <entity>/<project>/<sweep id>
program: examples/evaluate.py
method: grid
metric: {name: eval/normalized_score, goal: maximize}
parameters:
  checkpoint: {value: runs/quickstart/distill/checkpoint.pt}
  logger: {value: wandb}
  planner.guidance_scale: {values: [0.0, 0.5, 1.0, 1.5, 2.0]}
  planner.num_steps: {values: [1, 2, 4]}
  eval.episodes: {value: 20}
  eval.seeds: {value: "[0,1]"}
command:
  - ${env}
  - python
  - ${program}
  - ${args_no_hyphens}
