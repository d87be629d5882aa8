"""Networks, EDM / consistency preconditioning and samplers."""

from torchrl_cplan.modules.edm import ConsistencyPrecond, EDMPrecond, karras_sigmas
from torchrl_cplan.modules.embeddings import FourierFeatures, GuidanceEmbedding, NoiseEmbedding, ReturnEmbedding
from torchrl_cplan.modules.export import PlannerProgram, export_planner
from torchrl_cplan.modules.inverse_dynamics import InverseDynamics
from torchrl_cplan.modules.planner import OpenLoopPlanner, TrajectoryPlanner
from torchrl_cplan.modules.sampling import (
    ConsistencyPlanSampler,
    HeunPlanSampler,
    ODEConsistencySampler,
    consistency_sampler,
    consistency_times,
    guided_denoise,
    heun_sampler,
    heun_step,
    inpaint_history,
    to_d,
)
from torchrl_cplan.modules.unet import TemporalUnet

__all__ = [
    "ConsistencyPlanSampler",
    "ConsistencyPrecond",
    "HeunPlanSampler",
    "EDMPrecond",
    "FourierFeatures",
    "GuidanceEmbedding",
    "InverseDynamics",
    "NoiseEmbedding",
    "ODEConsistencySampler",
    "ReturnEmbedding",
    "TemporalUnet",
    "OpenLoopPlanner",
    "PlannerProgram",
    "TrajectoryPlanner",
    "consistency_sampler",
    "consistency_times",
    "export_planner",
    "guided_denoise",
    "heun_sampler",
    "heun_step",
    "inpaint_history",
    "karras_sigmas",
    "to_d",
]
