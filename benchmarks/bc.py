"""The behaviour-cloning baseline of the score benchmark: an MLP ``s -> a`` trained with TorchRL's ``BCLoss``.

Trained on the same data (the normalised states of the same transition buffer) for the same number of gradient steps
as the planners' teacher; evaluated as a TorchRL policy that normalises its observation itself.
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MLP
from torchrl.objectives import BCLoss

from torchrl_cplan.progress import progress_bar


class _Normalize(nn.Module):
    def __init__(self, normalizer: nn.Module):
        super().__init__()
        self.normalizer = normalizer

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.normalizer.normalize(observation.to(torch.float32))


def make_bc_policy(
    normalizer: nn.Module, obs_dim: int, action_dim: int, hidden: Sequence[int] = (256, 256)
) -> tuple[TensorDictSequential, TensorDictModule]:
    """Returns ``(policy, actor)``: the policy reads raw ``observation``; the actor reads normalised states."""
    mlp = nn.Sequential(
        MLP(in_features=obs_dim, out_features=action_dim, num_cells=list(hidden), activation_class=nn.ReLU), nn.Tanh()
    )
    actor = TensorDictModule(mlp, in_keys=["observation_normalized"], out_keys=["action"])
    normalize = TensorDictModule(_Normalize(normalizer), in_keys=["observation"], out_keys=["observation_normalized"])
    return TensorDictSequential(normalize, actor), actor


def train_bc(
    transitions,
    normalizer,
    obs_dim: int,
    action_dim: int,
    steps: int,
    lr: float = 3e-4,
    device: str = "cpu",
    progress: bool = True,
) -> TensorDictSequential:
    """``steps`` Adam steps of MSE behaviour cloning on ``transitions`` (a buffer of normalised ``observation``)."""
    policy, actor = make_bc_policy(normalizer, obs_dim, action_dim)
    policy = policy.to(device)
    loss = BCLoss(actor, loss_function="mse")
    optimizer = torch.optim.Adam(loss.parameters(), lr=lr)
    for _ in progress_bar(range(steps), desc="behaviour cloning", disable=not progress):
        batch = transitions.sample().to(device)
        batch = batch.select("observation", "action").rename_key_("observation", "observation_normalized")
        optimizer.zero_grad()
        loss(batch)["loss_bc"].backward()
        optimizer.step()
    return policy.eval()
