"""Training helpers for the examples: EMA of weights, exact-resume state, loggers, distributed set-up."""

from torchrl_cplan.trainers.distributed import DistributedContext, init_distributed, parameters_fingerprint
from torchrl_cplan.trainers.ema import ExponentialMovingAverage
from torchrl_cplan.trainers.logging import make_logger, wandb_mode
from torchrl_cplan.trainers.state import capture_rng_state, restore_rng_state, warmup_schedule

__all__ = [
    "DistributedContext",
    "ExponentialMovingAverage",
    "capture_rng_state",
    "init_distributed",
    "make_logger",
    "parameters_fingerprint",
    "restore_rng_state",
    "wandb_mode",
    "warmup_schedule",
]
