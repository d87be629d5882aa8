# Evaluation of the planners from a checkpoint, paper preset: the consistency planner (student) and the Decision
# Diffuser baseline (teacher, Heun), in many environments at once.
#   python examples/evaluate.py --config-name evaluate_paper checkpoint=runs/distill/X/checkpoint.pt                 # planner=cp, N=2
#   python examples/evaluate.py --config-name evaluate_paper checkpoint=... planner=dd planner.num_steps=20 eval.seeds=[0,1,2]
#   python examples/evaluate.py --config-name evaluate_paper checkpoint=... eval.compare=true   # both planners over cp_steps / dd_steps
#   python examples/evaluate.py --config-name evaluate_paper checkpoint=... planner=dd planner.S_churn=40   # DD with EDM's stochastic sampler
defaults:
  - planner: cp            # cp | dd
  - logger: csv
  - _self_

stage: evaluate
preset: paper
seed: 0
device: auto
num_threads: null
run_dir: runs/${stage}/${now:%Y%m%d-%H%M%S}
checkpoint: ???            # a checkpoint with `student` (cp) and/or `teacher` (dd)

eval:
  episodes: 50             # per seed
  seeds: [0, 1, 2]
  num_envs: 10             # environments stepped together (one batched planner call per step)
  parallel: false          # ParallelEnv (one process per environment) instead of SerialEnv
  max_episode_steps: null  # null: the environment's registered limit
  compare: false           # evaluate both planners over cp_steps and dd_steps (the paper's Figure 2)
  cp_steps: [1, 2, 4]
  dd_steps: [5, 10, 20, 40]
  plot: true
  draw_plans: true         # mazes: the plans of the first episode drawn over the maze
output: ${run_dir}/results.json

hydra:
  run: {dir: "${run_dir}"}
  sweep: {dir: "${run_dir}", subdir: "${hydra.job.num}"}
  job: {chdir: false}
  output_subdir: .hydra
