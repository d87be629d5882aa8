"""TorchRL loss modules: EDM teacher, inverse dynamics, their sum (eq. 4), guided consistency distillation."""

from torchrl_cplan.objectives.consistency import GuidedConsistencyDistillationLoss
from torchrl_cplan.objectives.edm import EDMLoss
from torchrl_cplan.objectives.inverse_dynamics import InverseDynamicsLoss
from torchrl_cplan.objectives.teacher import TeacherObjective

__all__ = ["EDMLoss", "GuidedConsistencyDistillationLoss", "InverseDynamicsLoss", "TeacherObjective"]
