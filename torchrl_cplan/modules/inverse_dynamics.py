"""The inverse dynamics model ``a_k = h(s_k, s_{k+1})`` of the paper's eq. 3 (Decision Diffuser's design)."""

from __future__ import annotations

from typing import Sequence

import torch
from torch import nn

from torchrl_cplan._utils import check_trailing_shape


class InverseDynamics(nn.Module):
    """MLP ``(s_k, s_{k+1}) -> a_k`` with its output bounded to the action range through a tanh.

    Args:
        obs_dim: state size (the states are the normalised ones the planner produces).
        action_dim: action size.
        hidden_sizes: widths of the hidden layers (Decision Diffuser: 256, 256).
        action_low, action_high: bounds of the action space (scalars or ``[action_dim]``); default ``[-1, 1]``.
        activation: hidden activation class.

    Examples:
        >>> h = InverseDynamics(obs_dim=11, action_dim=3)
        >>> a = h(torch.randn(5, 11), torch.randn(5, 11))
        >>> a.shape, bool(a.abs().max() <= 1)
        (torch.Size([5, 3]), True)
    """

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        hidden_sizes: Sequence[int] = (256, 256),
        action_low: torch.Tensor | float = -1.0,
        action_high: torch.Tensor | float = 1.0,
        activation: type[nn.Module] = nn.ReLU,
    ):
        super().__init__()
        self.obs_dim, self.action_dim = int(obs_dim), int(action_dim)
        low = torch.as_tensor(action_low, dtype=torch.float32).expand(action_dim).clone()
        high = torch.as_tensor(action_high, dtype=torch.float32).expand(action_dim).clone()
        if not bool((high > low).all()) or not bool(torch.isfinite(low).all() & torch.isfinite(high).all()):
            raise ValueError(f"Need finite action_low < action_high, found {low.tolist()} and {high.tolist()}.")
        self.register_buffer("action_loc", (high + low) / 2)
        self.register_buffer("action_scale", (high - low) / 2)
        layers, width = [], 2 * obs_dim
        for size in hidden_sizes:
            layers += [nn.Linear(width, size), activation()]
            width = size
        layers.append(nn.Linear(width, action_dim))
        self.mlp = nn.Sequential(*layers)

    def forward(self, observation: torch.Tensor, next_observation: torch.Tensor) -> torch.Tensor:
        """``observation, next_observation: [*B, obs_dim]`` -> ``action: [*B, action_dim]`` inside the bounds."""
        check_trailing_shape("observation", observation, (self.obs_dim,))
        check_trailing_shape("next_observation", next_observation, (self.obs_dim,))
        if observation.shape != next_observation.shape:
            raise ValueError(
                f"observation and next_observation must have the same shape, found "
                f"{list(observation.shape)} and {list(next_observation.shape)}."
            )
        out = self.mlp(torch.cat([observation, next_observation], dim=-1))
        return self.action_loc + self.action_scale * torch.tanh(out)
