"""The teacher's objective (the paper's eq. 4): the EDM loss plus the inverse dynamics loss."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn

__all__ = ["TeacherObjective"]


class TeacherObjective(nn.Module):
    """Eq. 4: the EDM loss on windows plus ``inverse_dynamics_weight`` times the inverse dynamics loss.

    One module, so that one optimiser and one ``DistributedDataParallel`` wrapper cover both networks.

    Args:
        edm_loss: an :class:`~torchrl_cplan.objectives.EDMLoss` (reads the windows).
        inverse_dynamics_loss: an :class:`~torchrl_cplan.objectives.InverseDynamicsLoss` (reads the transitions).
        inverse_dynamics_weight: the weight of the second term (Decision Diffuser: 1).

    ``forward(windows, transitions)`` returns ``(loss, metrics)``: the scalar to minimise and a detached
    TensorDict with ``loss_edm``, ``loss_inverse_dynamics`` and the two losses' metrics.
    """

    def __init__(self, edm_loss: nn.Module, inverse_dynamics_loss: nn.Module, inverse_dynamics_weight: float = 1.0):
        super().__init__()
        self.edm_loss = edm_loss
        self.inverse_dynamics_loss = inverse_dynamics_loss
        self.inverse_dynamics_weight = float(inverse_dynamics_weight)

    def forward(self, windows: TensorDict, transitions: TensorDict) -> tuple[torch.Tensor, TensorDict]:
        out = self.edm_loss(windows).update(self.inverse_dynamics_loss(transitions))
        total = out["loss_edm"] + self.inverse_dynamics_weight * out["loss_inverse_dynamics"]
        return total, out.detach()
