# @package _global_
# The long preset: the cpu preset's networks and batch, trained for a converged run on 2 cores (hours, resumable);
# benchmarks/scores.py --until-plateau stops each stage on the evaluation seed. Values per stage in
# stage_preset/<stage>_long.yaml. Precision: float32 until benchmarks/results/train_throughput.json shows that bf16
# autocast (1.2-1.3x here) reaches the same loss: hopper-medium-expert seed 0 with train.amp=true scored DD N = 20
# 42.3 / 51.4 at 10k / 20k steps (10 episodes each), where a float32 run had scored 57.1 / 89.6 (docs/results.md).
preset_name: long
