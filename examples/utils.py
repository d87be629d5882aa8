"""``make_*`` factories shared by the example scripts (TorchRL sota-implementations style).

Every factory takes a section of the hydra config and calls the package; the loop itself is
:func:`torchrl_cplan.training.gradient_steps`, each script supplying its ``update()``. Inputs are checked here,
before any training starts: a dataset that is not there, a checkpoint that is missing or whose networks do not fit
the data (state or action size), or a config key that does not exist (hydra's struct mode) all fail at once.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping

import torch
from omegaconf import DictConfig, OmegaConf
from torch import nn
from torchrl._utils import logger as torchrl_logger

from torchrl_cplan.checkpoint import load_checkpoint, model_config, save_checkpoint
from torchrl_cplan.data import OfflineDataset, goal_augmented, load_dataset
from torchrl_cplan.training import (
    DistributedContext,
    ExponentialMovingAverage,
    capture_rng_state,
    check_replicas,
    gradient_steps,
    init_distributed,
    native_bf16,
)
from torchrl_cplan.training import make_logger as _make_logger
from torchrl_cplan.training import make_optimizer as _make_optimizer

CONFIG_DIR = Path(__file__).resolve().parent / "config"


# --------------------------------------------------------------------------------------------------------- set-up
def setup(cfg: DictConfig) -> DistributedContext:
    """Process group, device, threads and seeds. Returns the :class:`DistributedContext`."""
    ctx = init_distributed(cfg.device)
    if cfg.get("num_threads"):
        torch.set_num_threads(int(cfg.num_threads))
    seed_everything(int(cfg.seed))
    if ctx.is_main and cfg.get("train") is not None:
        torchrl_logger.info(f"{cfg.stage}: {training_path(cfg.train, ctx.device)}")
    return ctx


def training_path(train_cfg: DictConfig, device: torch.device) -> str:
    """What a training run executes, in words: device, precision, compilation and threads."""
    precision = "bf16 autocast (float32 weights)" if train_cfg.get("amp") else "float32"
    if train_cfg.get("inference_amp") and not train_cfg.get("amp"):
        precision += " (the teacher step and target in bf16 autocast)"
    if (train_cfg.get("amp") or train_cfg.get("inference_amp")) and not native_bf16(device):
        precision += " [no native bf16 on this device: emulated, expect it slower than float32]"
    compiled = "torch.compile (inductor)" if train_cfg.get("compile") else "eager"
    return f"{device}, {precision}, {compiled}, {torch.get_num_threads()} threads"


def seed_everything(seed: int) -> None:
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def resolved_config(cfg: DictConfig) -> dict:
    """The full resolved configuration as plain containers (what goes to the logger and the checkpoint)."""
    return OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)


# ----------------------------------------------------------------------------------------------------------- data
def make_offline_data(
    dataset_id: str,
    goal_key: str | None = None,
    datasets_root: str | None = None,
    cache_root: str | None = None,
    ctx: DistributedContext | None = None,
) -> OfflineDataset:
    """Loads the dataset (a clear ``FileNotFoundError`` naming how to generate it when it is not there).

    Under torchrun the main rank converts (or opens) the cache first and the other ranks open it after a barrier, so
    that no two processes build the same cache entry at once.
    """
    distributed = ctx is not None and ctx.enabled
    if distributed and not ctx.is_main:
        ctx.barrier()
    try:
        data = load_dataset(dataset_id, cache_root=cache_root, datasets_root=datasets_root)
    finally:
        if distributed and ctx.is_main:
            ctx.barrier()  # also on failure: the other ranks then fail with the same clear error
    return goal_augmented(data, goal_key) if goal_key else data


def dataset_section(env_cfg: Mapping, data: OfflineDataset) -> dict:
    """The checkpoint's ``dataset`` section: where the data came from and how states were built."""
    root = env_cfg.get("datasets_root")
    return {
        "id": data.dataset_id,
        "task": env_cfg.get("task"),
        "goal_key": env_cfg.get("goal_key"),
        "datasets_root": os.path.abspath(os.path.expanduser(root)) if root else None,
        "obs_dim": data.obs_dim,
        "action_dim": data.action_dim,
        "num_steps": len(data),
        "num_episodes": data.num_episodes,
        "env": {"gym_id": env_cfg.get("gym_id"), "gym_kwargs": dict(env_cfg.get("gym_kwargs") or {})},
        "reference_scores": _as_list(env_cfg.get("reference_scores")),
    }


def _as_list(value):
    return None if value is None else [float(v) for v in value]


def start_options(replay_buffer: Mapping, default: Mapping | None = None) -> dict:
    """``replay_buffer.start_steps`` / ``start_share`` (oversampled episode starts; 0 and 0.0 when absent). Values
    that are ``None`` (a student's "as its teacher") come from ``default``."""
    default = {"start_steps": 0, "start_share": 0.0} if default is None else default
    values = {key: replay_buffer.get(key) for key in ("start_steps", "start_share")}
    return {key: default[key] if value is None else value for key, value in values.items()}


def per_rank_batch(batch_size: int, ctx: DistributedContext) -> int:
    """The global batch split over the ranks (it must divide evenly)."""
    if batch_size % ctx.world_size:
        raise ValueError(f"replay_buffer.batch_size={batch_size} is not divisible by the {ctx.world_size} processes.")
    return batch_size // ctx.world_size


# -------------------------------------------------------------------------------------------------------- networks
def make_model_config(cfg: DictConfig, data: OfflineDataset) -> dict:
    """The checkpoint's ``model`` section from the ``network`` and ``replay_buffer`` groups and the data."""
    net, rb = cfg.network, cfg.replay_buffer
    return model_config(
        data.obs_dim,
        data.action_dim,
        history_length=rb.history_length,
        horizon=rb.horizon,
        dim=net.dim,
        dim_mults=tuple(net.dim_mults),
        kernel_size=net.kernel_size,
        inverse_dynamics_hidden=tuple(net.inverse_dynamics_hidden),
        action_low=net.action_low,
        action_high=net.action_high,
        sigma_data=net.sigma_data,
        sigma_min=net.sigma_min,
        sigma_max=net.sigma_max,
    )


def check_fits(model: Mapping, data: OfflineDataset, path: str | os.PathLike) -> None:
    """Raises a ``ValueError`` when a checkpoint's networks do not fit the dataset's state or action size."""
    for name, have in (("obs_dim", data.obs_dim), ("action_dim", data.action_dim)):
        if model[name] != have:
            raise ValueError(
                f"Checkpoint {str(path)!r} was trained with {name}={model[name]}, but dataset "
                f"{data.dataset_id!r} has {name}={have}. Use the dataset (and env.goal_key) the checkpoint was "
                f"trained on."
            )


# ------------------------------------------------------------------------------------------------------ optimiser
def make_optimizer(optim_cfg: DictConfig, params) -> tuple[torch.optim.Optimizer, Any]:
    """Adam (or AdamW) with a linear warm-up and an optional cosine decay, fixed by the ``optim`` section, not by
    the run length (so that runs extended in chunks resume exactly)."""
    return _make_optimizer(
        params,
        name=optim_cfg.name,
        lr=optim_cfg.lr,
        weight_decay=optim_cfg.weight_decay,
        warmup_steps=optim_cfg.warmup_steps,
        decay_steps=optim_cfg.get("decay_steps"),
        min_lr=optim_cfg.get("min_lr", 0.0),
    )


def make_ema(module: nn.Module, optim_cfg: DictConfig) -> ExponentialMovingAverage:
    """The sampling EMA of ``optim``: ``ema_decay`` at most, warmed up by ``ema_rampup_ratio`` (EDM's ramp) when set."""
    return ExponentialMovingAverage(module, optim_cfg.ema_decay, rampup_ratio=optim_cfg.get("ema_rampup_ratio"))


def resume_ema(ema: ExponentialMovingAverage, state: Mapping) -> None:
    """Loads a checkpoint's EMA (weights and update count) into one from :func:`make_ema`, whose decay and ramp (the
    config's) apply from here on, so that a resumed run can try another horizon on the same weights."""
    decay, rampup_ratio = ema.decay, ema.rampup_ratio
    ema.load_state_dict(state)
    ema.decay, ema.rampup_ratio = decay, rampup_ratio


# --------------------------------------------------------------------------------------------------------- logging
def make_logger(
    cfg: DictConfig, ctx: DistributedContext, state_dict: Mapping | None = None, resume_step: int | None = None
):
    """The TorchRL logger of rank 0 (others log nothing), with the full resolved config.

    ``resume_step``: the step a run resumes from; csv rows the interrupted run logged after it are dropped.
    """
    if not ctx.is_main or cfg.logger.backend in (None, "", "none"):
        return None
    lg = cfg.logger
    return _make_logger(
        lg.backend,
        lg.log_dir,
        lg.exp_name,
        project=lg.project,
        mode=lg.mode,
        config=resolved_config(cfg),
        state_dict=state_dict,
        resume_step=resume_step,
    )


def log_metrics(logger, metrics: Mapping[str, float], step: int) -> None:
    if logger is None:
        return
    for name, value in metrics.items():
        logger.log_scalar(name, float(value), step=step)


# ---------------------------------------------------------------------------------------------------- checkpoints
def load_resume(cfg: DictConfig, stage: str) -> dict | None:
    """The checkpoint to resume from (``checkpoint.resume=true``), checked to be of this stage, or ``None``."""
    if not cfg.checkpoint.resume:
        return None
    payload = load_checkpoint(cfg.checkpoint.path, require=("model", "training"))
    found = payload["training"].get("stage")
    if found != stage:
        raise ValueError(
            f"Checkpoint {cfg.checkpoint.path!r} was written by the {found!r} stage, not {stage!r}: "
            f"it cannot be resumed here."
        )
    return payload


def training_state(step: int, generators: Mapping[str, torch.Generator], **extra) -> dict:
    """The checkpoint's ``training`` section: step, RNG states and whatever the stage adds."""
    return {"step": int(step), "rng": capture_rng_state(generators), **extra}


def write_checkpoint(path: str | os.PathLike, payload: dict, ctx: DistributedContext) -> None:
    """Rank 0 writes ``payload`` atomically; every rank waits for it."""
    if ctx.is_main:
        save_checkpoint(path, payload)
    ctx.barrier()


def run_gradient_steps(
    cfg: DictConfig, ctx: DistributedContext, update, *, step: int, logger, payload, desc: str, postfix
) -> tuple[int, bool]:
    """:func:`torchrl_cplan.training.gradient_steps` with the config's steps, logging and checkpoint cadence: the
    metrics go to ``logger``, ``payload(step)`` to ``checkpoint.path``. Returns ``(step, interrupted)``."""
    return gradient_steps(
        update,
        step=step,
        total_steps=cfg.train.steps,
        log_every=cfg.logger.log_every,
        checkpoint_every=cfg.train.checkpoint_every,
        on_log=lambda step, metrics: log_metrics(logger, metrics, step),
        on_checkpoint=lambda step: write_checkpoint(cfg.checkpoint.path, payload(step), ctx),
        desc=desc,
        progress=ctx.is_main and cfg.logger.progress,
        postfix=postfix,
    )


def finish(
    cfg: DictConfig, payload: dict, module: nn.Module, ctx: DistributedContext, *, interrupted: bool, step: int
) -> str:
    """End of a training stage: the final checkpoint, the replica check, then ``KeyboardInterrupt`` if interrupted."""
    write_checkpoint(cfg.checkpoint.path, payload, ctx)
    check_replicas(module, ctx, f"{cfg.run_dir}/replicas.json")
    ctx.close()
    if interrupted:
        raise KeyboardInterrupt(f"interrupted at step {step}; checkpoint written to {cfg.checkpoint.path}")
    return str(cfg.checkpoint.path)
