"""TorchRL loss modules: EDM teacher, inverse dynamics, guided consistency distillation."""

from torchrl_cplan.objectives.consistency import GuidedConsistencyDistillationLoss
from torchrl_cplan.objectives.edm import EDMLoss
from torchrl_cplan.objectives.inverse_dynamics import InverseDynamicsLoss

__all__ = ["EDMLoss", "GuidedConsistencyDistillationLoss", "InverseDynamicsLoss"]
