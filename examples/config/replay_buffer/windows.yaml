# Trajectory windows [B, C + H, D] (torchrl_cplan/data/windows.py) and (s, a, s') transitions of the same batch size.
batch_size: 512
history_length: 8     # C
horizon: 32           # H
gamma: 0.99           # return-to-go discount
truncation: bootstrap # tails of truncated episodes: bootstrap | ignore
normalizer: gaussian  # gaussian | minmax
