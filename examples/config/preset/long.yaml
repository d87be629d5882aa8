# @package _global_
# The long preset: the cpu preset's networks and batch, trained for a converged run on 2 cores (hours, resumable),
# on the fastest path measured here that keeps the loss (bf16 autocast on AMX: benchmarks/results/train_throughput.json).
# Values per stage in stage_preset/<stage>_long.yaml; benchmarks/scores.py stops each stage on the evaluation seed.
preset_name: long
