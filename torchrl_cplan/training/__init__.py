"""Training: the shared gradient-step loop, EMA of weights, exact-resume state, loggers, distributed set-up."""

from torchrl_cplan.training.distributed import (
    DistributedContext,
    check_replicas,
    init_distributed,
    parameters_fingerprint,
)
from torchrl_cplan.training.ema import ExponentialMovingAverage
from torchrl_cplan.training.logging import make_logger, read_csv_scalar, wandb_mode
from torchrl_cplan.training.loop import (
    StopOnSignal,
    Throughput,
    autocast,
    grad_norm_clip,
    gradient_steps,
    make_optimizer,
    native_bf16,
    optimizer_step,
)
from torchrl_cplan.training.state import capture_rng_state, restore_rng_state, warmup_schedule

__all__ = [
    "DistributedContext",
    "ExponentialMovingAverage",
    "StopOnSignal",
    "Throughput",
    "autocast",
    "capture_rng_state",
    "check_replicas",
    "grad_norm_clip",
    "gradient_steps",
    "init_distributed",
    "make_logger",
    "make_optimizer",
    "native_bf16",
    "optimizer_step",
    "parameters_fingerprint",
    "read_csv_scalar",
    "restore_rng_state",
    "wandb_mode",
    "warmup_schedule",
]
