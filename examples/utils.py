"""``make_*`` factories shared by the example scripts (TorchRL sota-implementations style).

Every factory takes a section of the hydra config; the scripts own the gradient-step loops. Inputs are checked here,
before any training starts: a dataset that is not there, a checkpoint that is missing or whose networks do not fit
the data (state or action size), or a config key that does not exist (hydra's struct mode) all fail at once.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from pathlib import Path
from typing import Any, Mapping

import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict
from torch import nn
from torchrl._utils import logger as torchrl_logger

from torchrl_cplan.checkpoint import load_checkpoint, model_config, save_checkpoint
from torchrl_cplan.data import Normalizer, OfflineDataset, load_dataset
from torchrl_cplan.trainers import (
    DistributedContext,
    capture_rng_state,
    init_distributed,
    warmup_schedule,
)
from torchrl_cplan.trainers import make_logger as _make_logger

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
def goal_augmented(data: OfflineDataset, goal_key: str) -> OfflineDataset:
    """The same dataset with ``goal_key`` appended to every state: ``observation = [s, g]`` (and for ``"next"``).

    A goal-reaching dataset (PointMaze) becomes a goal-conditioned one: the plan carries the goal in its last
    columns, the history fixes it, and the evaluation environment appends the same key
    (:func:`make_eval_env`), so that planner, inverse dynamics and normaliser need nothing goal-specific.
    """
    steps = data.steps
    for key in (goal_key, ("next", goal_key)):
        if key not in steps.keys(include_nested=True):
            raise KeyError(
                f"Dataset {data.dataset_id!r} has no key {key!r} to append to the states "
                f"(env.goal_key={goal_key!r}); found {sorted(map(str, steps.keys(True, True)))}."
            )
    n = steps.batch_size
    new = steps.select(*[k for k in steps.keys() if k not in ("observation", "next")]).to_tensordict()
    new["observation"] = torch.cat([steps["observation"], steps[goal_key]], -1)
    nxt = steps["next"].exclude("observation").to_tensordict()
    nxt["observation"] = torch.cat([steps["next", "observation"], steps["next", goal_key]], -1)
    new["next"] = nxt
    assert new.batch_size == n
    return OfflineDataset(new, data.episodes, data.dataset_id, data.metadata, data.cache_path)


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
    if datasets_root:
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(os.path.expanduser(datasets_root))
    distributed = ctx is not None and ctx.enabled
    if distributed and not ctx.is_main:
        ctx.barrier()
    try:
        data = load_dataset(dataset_id, cache_root=cache_root)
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


def make_window_buffer(
    data: OfflineDataset,
    *,
    history_length: int,
    horizon: int,
    batch_size: int,
    gamma: float,
    truncation: str,
    normalizer: Normalizer,
    generator: torch.Generator,
    device,
):
    """The TorchRL replay buffer of ``[B, C + H, D]`` windows (see :mod:`torchrl_cplan.data.windows`)."""
    return data.windows(
        history_length=history_length,
        horizon=horizon,
        batch_size=batch_size,
        gamma=gamma,
        truncation=truncation,
        normalizer=normalizer,
        device=device,
        generator=generator,
    )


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


class TeacherObjective(nn.Module):
    """Eq. 4: the EDM loss on windows plus ``weight`` times the inverse dynamics loss on transitions.

    One module so that one optimiser and one ``DistributedDataParallel`` wrapper cover both networks.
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


# ------------------------------------------------------------------------------------------------------ optimiser
def make_optimizer(optim_cfg: DictConfig, params) -> tuple[torch.optim.Optimizer, Any]:
    """Adam (or AdamW) with a linear warm-up that does not depend on the run length."""
    params = [p for p in params if p.requires_grad]
    if optim_cfg.name == "adam":
        opt = torch.optim.Adam(params, lr=optim_cfg.lr, weight_decay=optim_cfg.weight_decay)
    elif optim_cfg.name == "adamw":
        opt = torch.optim.AdamW(params, lr=optim_cfg.lr, weight_decay=optim_cfg.weight_decay)
    else:
        raise ValueError(f"optim.name must be adam or adamw, found {optim_cfg.name!r}.")
    return opt, warmup_schedule(opt, optim_cfg.warmup_steps)


def autocast(device: torch.device, enabled: bool):
    """bf16 autocast on CPU or CUDA when ``train.amp`` is set (a no-op otherwise)."""
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=bool(enabled))


def grad_norm_clip(params, max_norm: float | None) -> torch.Tensor:
    params = [p for p in params if p.grad is not None]
    if max_norm:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    return torch.linalg.vector_norm(torch.stack([p.grad.detach().norm() for p in params]))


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


class StopOnSignal:
    """Turns the first Ctrl-C (SIGINT) or SIGTERM into a flag the loop checks between gradient steps.

    The loop then writes a checkpoint of a consistent state (never half a step) and stops; a second Ctrl-C
    interrupts at once. Checkpoints are written atomically, so the last one on disk is always whole.
    """

    def __init__(self):
        self.requested = False
        self._previous = {}

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread
                pass
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False


def write_checkpoint(path: str | os.PathLike, payload: dict, ctx: DistributedContext) -> None:
    """Rank 0 writes ``payload`` atomically; every rank waits for it."""
    if ctx.is_main:
        save_checkpoint(path, payload)
    ctx.barrier()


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


class Throughput:
    """Steps per second over the last logging interval."""

    def __init__(self, step: int):
        self.step, self.time = step, time.perf_counter()

    def __call__(self, step: int) -> float:
        now = time.perf_counter()
        rate = (step - self.step) / max(now - self.time, 1e-9)
        self.step, self.time = step, now
        return rate


def check_replicas(module: nn.Module, ctx: DistributedContext, path: str | os.PathLike | None = None) -> list:
    """Gathers every rank's :func:`parameters_fingerprint`, writes them to ``path`` (rank 0) and raises a
    ``RuntimeError`` if the replicas' weights differ (data parallelism must keep them identical)."""
    import json

    import torch.distributed as dist

    from torchrl_cplan.trainers import parameters_fingerprint

    local = parameters_fingerprint(module).to(ctx.device)
    if not ctx.enabled:
        return [local.tolist()]
    gathered = [torch.zeros_like(local) for _ in range(ctx.world_size)]
    dist.all_gather(gathered, local)
    rows = [g.tolist() for g in gathered]
    if ctx.is_main and path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps({"world_size": ctx.world_size, "fingerprints": rows}))
    if any(r != rows[0] for r in rows):
        raise RuntimeError(f"The {ctx.world_size} replicas' weights differ: {rows}.")
    return rows


# ------------------------------------------------------------------------------------------------- environments
def _base_env(gym_id: str, gym_kwargs: Mapping, max_episode_steps: int | None, device):
    from torchrl.envs import GymEnv

    kwargs = dict(gym_kwargs)
    if max_episode_steps:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    if gym_id.startswith("PointMaze"):
        from torchrl_cplan.data.generation.maze import private_maze_files  # registers the PointMaze ids

        with private_maze_files():
            return GymEnv(gym_id, device=device, **kwargs)
    return GymEnv(gym_id, device=device, **kwargs)


def make_eval_env(
    dataset: Mapping,
    planner,
    *,
    num_envs: int = 1,
    parallel: bool = False,
    max_episode_steps: int | None = None,
    device="cpu",
):
    """The evaluation environment of a checkpoint's ``dataset`` section, batched, with the planner's transforms.

    ``SerialEnv`` (or ``ParallelEnv``) of ``num_envs`` Gym environments, float32 observations, the goal appended
    to the state when the data was goal-augmented (``goal_key``), then ``planner.make_env_transforms()``. Raises a
    ``ValueError`` when the environment's state size differs from the checkpoint's.
    """
    from functools import partial

    from torchrl.envs import CatTensors, Compose, DoubleToFloat, ParallelEnv, SerialEnv, TransformedEnv

    env_info = dataset.get("env") or {}
    if not env_info.get("gym_id"):
        raise ValueError("The checkpoint's dataset section names no environment (dataset.env.gym_id).")
    make = partial(_base_env, env_info["gym_id"], env_info.get("gym_kwargs") or {}, max_episode_steps, "cpu")
    base = (ParallelEnv if parallel else SerialEnv)(num_envs, make) if num_envs > 1 else make()
    transforms = [DoubleToFloat()]
    goal_key = dataset.get("goal_key")
    if goal_key:
        transforms.append(CatTensors(["observation", goal_key], "observation", del_keys=False, sort=False))
    env = TransformedEnv(base, Compose(*transforms))
    obs_dim = env.observation_spec["observation"].shape[-1]
    if obs_dim != planner.obs_dim:
        env.close()
        raise ValueError(
            f"Environment {env_info['gym_id']!r} gives {obs_dim}-d states (goal_key={goal_key!r}), "
            f"the checkpoint's networks take {planner.obs_dim}-d states."
        )
    env.append_transform(planner.make_env_transforms())
    return env.to(device) if str(device) != "cpu" else env


@contextlib.contextmanager
def eval_env(dataset: Mapping, planner, **kwargs):
    """:func:`make_eval_env` as a context: the environment is closed on exit (errors included), and torch's
    thread count, which TorchRL's batched environments raise when they close, is put back to what it was."""
    threads = torch.get_num_threads()
    env = make_eval_env(dataset, planner, **kwargs)
    try:
        yield env
    finally:
        if not env.is_closed:  # a batched env that never started is closed already, and closing it raises
            env.close()
        torch.set_num_threads(threads)
