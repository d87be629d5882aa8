# @package _global_
# The paper's appendix (values per stage in stage_preset/<stage>_paper.yaml): Adam lr 1e-4, batch 512, 2e5 steps,
# p = 0.25, H = 32, C = 8, N = 2, w in [0, 1], Decision Diffuser's U-Net (dim 128, dim_mults (1, 4, 8)).
preset_name: paper
