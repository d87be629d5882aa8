"""Networks, EDM / consistency preconditioning and samplers."""

from torchrl_cplan.modules.edm import ConsistencyPrecond, EDMPrecond, karras_sigmas
from torchrl_cplan.modules.embeddings import FourierFeatures, GuidanceEmbedding, NoiseEmbedding, ReturnEmbedding
from torchrl_cplan.modules.inverse_dynamics import InverseDynamics
from torchrl_cplan.modules.planner import OpenLoopPlanner, TrajectoryPlanner
from torchrl_cplan.modules.planner_samplers import ConsistencyPlanSampler, HeunPlanSampler
from torchrl_cplan.modules.samplers import (
    consistency_sampler,
    consistency_times,
    guided_denoise,
    heun_sampler,
    inpaint_history,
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
    "ReturnEmbedding",
    "TemporalUnet",
    "OpenLoopPlanner",
    "TrajectoryPlanner",
    "consistency_sampler",
    "consistency_times",
    "guided_denoise",
    "heun_sampler",
    "inpaint_history",
    "karras_sigmas",
]
