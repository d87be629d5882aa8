# The quickstart: one command, nothing from outside the repository.
#   python examples/quickstart.py
# 1. generates a PointMaze U-Maze dataset with the project's waypoint controller (goal appended to the state),
# 2. trains the EDM teacher + inverse dynamics, 3. distils the consistency student, 4. evaluates both planners,
# then prints a table (planner, N, ms per action, normalised score) and saves the plots under run_dir.
run_dir: runs/quickstart
device: cpu
num_threads: 1          # one thread per process: robust on a shared 2-core machine
seed: 0
dataset: {name: pointmaze-umaze, steps: 100000, seed: 0}
# Overrides of each stage's config (examples/config/<stage>.yaml, cpu preset): a short horizon and a small batch give
# many updates per CPU minute; the goal in the state makes H = 16 enough (the plan only has to head to the goal).
teacher:
  - replay_buffer.batch_size=128
  - replay_buffer.horizon=16
  - replay_buffer.history_length=4
  - train.steps=2500
  - train.checkpoint_every=500
distill:
  - replay_buffer.batch_size=128
  - optim.lr=3.0e-4     # 800 steps: the larger rate learns more in a short run (the cpu preset's 1e-4 is for 4k+)
  - optim.decay_steps=800   # cosine to 0 over the run: a constant lr erodes the student's low-noise accuracy
  - train.steps=800
  - train.checkpoint_every=500
evaluate:
  - eval.compare=true
  - eval.episodes=10
  - eval.num_envs=10
  - eval.cp_steps=[1,2,4]
  - eval.dd_steps=[5,10]
  - planner.sigma_max=5.0   # CP's first call at t = 5, not T = 80 (docs/results.md: where the planners start); DD keeps T
logger: csv

hydra:
  run: {dir: "${run_dir}"}
  job: {chdir: false}
  output_subdir: .hydra
