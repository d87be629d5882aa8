# Distillation learning rate and batch size, from a fixed stage-1 checkpoint (the quickstart's by default).
#   wandb sweep examples/sweeps/distill_lr_batch.yaml && wandb agent <entity>/<project>/<sweep id>
program: examples/distill.py
method: grid
metric: {name: train/loss_consistency, goal: minimize}
parameters:
  teacher_checkpoint: {value: runs/quickstart/teacher/checkpoint.pt}
  logger: {value: wandb}
  optim.lr: {values: [1.0e-4, 3.0e-4, 1.0e-3]}
  replay_buffer.batch_size: {values: [128, 256, 512]}
command:
  - ${env}
  - python
  - ${program}
  - ${args_no_hyphens}
