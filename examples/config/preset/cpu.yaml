# @package _global_
# The CPU preset: sized so that each stage runs in minutes on 2 cores and still learns (values per stage in
# stage_preset/<stage>_cpu.yaml: a ~1M-parameter U-Net, batch 256, a larger learning rate with warm-up).
preset_name: cpu
