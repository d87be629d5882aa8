# Teacher learning rate, warm-up and horizon H (random search).
#   wandb sweep examples/sweeps/teacher_lr_horizon.yaml && wandb agent <entity>/<project>/<sweep id>
program: examples/train_teacher.py
method: random
metric: {name: train/loss_edm, goal: minimize}
parameters:
  logger: {value: wandb}
  optim.lr: {distribution: log_uniform_values, min: 1.0e-4, max: 3.0e-3}
  optim.warmup_steps: {values: [0, 200, 1000]}
  replay_buffer.horizon: {values: [16, 32, 64]}
command:
  - ${env}
  - python
  - ${program}
  - ${args_no_hyphens}
