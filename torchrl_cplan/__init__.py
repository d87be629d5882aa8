"""torchrl_cplan: planning with consistency models for offline RL, TorchRL-native.

The pure tensor core (networks, preconditioning, samplers) lives in :mod:`torchrl_cplan.modules`, the TorchRL
loss modules in :mod:`torchrl_cplan.objectives`, the offline data in :mod:`torchrl_cplan.data`.
"""

from torchrl_cplan.modules import (
    ConsistencyPrecond,
    EDMPrecond,
    InverseDynamics,
    OpenLoopPlanner,
    TemporalUnet,
    TrajectoryPlanner,
    consistency_sampler,
    consistency_times,
    heun_sampler,
    karras_sigmas,
)
from torchrl_cplan.objectives import EDMLoss, GuidedConsistencyDistillationLoss, InverseDynamicsLoss

__version__ = "0.1.0"

__all__ = [
    "ConsistencyPrecond",
    "EDMLoss",
    "EDMPrecond",
    "GuidedConsistencyDistillationLoss",
    "InverseDynamics",
    "InverseDynamicsLoss",
    "OpenLoopPlanner",
    "TemporalUnet",
    "TrajectoryPlanner",
    "consistency_sampler",
    "consistency_times",
    "heun_sampler",
    "karras_sigmas",
]
