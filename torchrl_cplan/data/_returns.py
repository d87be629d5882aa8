"""Private: discounted returns-to-go over flat episodes, vectorised (no loop over steps), and their scale."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["discounted_return_to_go", "TRUNCATION_MODES"]

TRUNCATION_MODES = ("bootstrap", "ignore")


def discounted_return_to_go(
    reward: Tensor,
    episode_start: Tensor,
    episode_length: Tensor,
    episode_terminated: Tensor,
    gamma: float = 0.99,
    truncation: str = "bootstrap",
) -> Tensor:
    """``G_k = sum_{t=k}^{T-1} gamma^(t-k) r_t (+ tail)`` for every step ``k`` of every episode, in float64.

    The sum is a segmented suffix scan done by doubling: after the pass with stride ``d``, ``G_i`` holds the
    discounted sum of ``r_i .. r_{i+2d-1}`` clipped to the episode end, so ``ceil(log2(max T))`` vectorised passes
    suffice. With ``truncation="bootstrap"``, an episode whose last step is not terminal (time limit, or the data
    ends mid-episode) gets the tail ``gamma^(T-k) * rbar / (1 - gamma)``, ``rbar`` the episode's mean reward;
    ``"ignore"`` adds nothing. Terminated episodes never get a tail (the terminal state absorbs with reward 0).

    Args:
        reward (Tensor): ``[N]`` rewards, episodes stored contiguously.
        episode_start (Tensor): ``[E]`` first row of each episode.
        episode_length (Tensor): ``[E]`` length ``T`` of each episode.
        episode_terminated (Tensor): ``[E]`` bool, last step terminal.
        gamma (float): discount in ``[0, 1]``; ``1`` (the undiscounted sum) only with ``truncation="ignore"``.
        truncation (str): ``"bootstrap"`` or ``"ignore"``.

    Returns:
        Tensor: ``[N]`` float64 returns-to-go.
    """
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1]; found {gamma}.")
    if truncation not in TRUNCATION_MODES:
        raise ValueError(f"truncation must be one of {TRUNCATION_MODES}; found {truncation!r}.")
    if gamma == 1.0 and truncation == "bootstrap":
        raise ValueError(
            "gamma = 1 (the undiscounted return-to-go) needs truncation='ignore': the bootstrapped tail "
            "rbar / (1 - gamma) of a truncated episode diverges."
        )
    reward = reward.reshape(-1).to(torch.float64)
    n = reward.shape[0]
    length = episode_length.to(torch.int64)
    last = torch.repeat_interleave(episode_start + length - 1, length)  # [N] last row of the step's episode
    rows = torch.arange(n)
    g = reward.clone()
    stride = 1
    while stride < int(length.max()):
        ahead = rows + stride
        ok = ahead <= last
        g = g + torch.where(ok, gamma**stride * g[ahead.clamp_max(n - 1)], torch.zeros((), dtype=g.dtype))
        stride *= 2
    if truncation == "bootstrap":
        seg = torch.repeat_interleave(torch.arange(length.shape[0]), length)
        mean_reward = torch.zeros(length.shape[0], dtype=torch.float64).index_add_(0, seg, reward) / length
        remaining = (last - rows + 1).to(torch.float64)  # T - k
        tail = gamma**remaining * mean_reward[seg] / (1.0 - gamma)
        g = g + torch.where(episode_terminated.reshape(-1)[seg], torch.zeros((), dtype=g.dtype), tail)
    return g
