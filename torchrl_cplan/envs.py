"""TorchRL evaluation environments for a checkpoint's data, and what an evaluation reads off their rollouts.

A checkpoint's ``dataset`` section names the Gymnasium environment its data came from (``env.gym_id``,
``env.gym_kwargs``) and how states were built (``goal_key``: PointMaze's goal appended to the state).
:func:`make_eval_env` builds that environment (batched), with the same states and the planner's transforms;
:func:`max_episode_steps` is its registered time limit; :func:`first_episode_returns` reads the return of each
environment's first episode off ``[E, T]`` rollouts, :func:`first_success_steps` the steps it took to the goal.

Examples:
    >>> from torchrl_cplan import TrajectoryPlanner  # doctest: +SKIP
    >>> from torchrl_cplan.checkpoint import load_checkpoint  # doctest: +SKIP
    >>> planner = TrajectoryPlanner.from_checkpoint("runs/distill/x/checkpoint.pt")  # doctest: +SKIP
    >>> dataset = load_checkpoint("runs/distill/x/checkpoint.pt")["dataset"]  # doctest: +SKIP
    >>> with eval_env(dataset, planner, num_envs=10) as env:  # doctest: +SKIP
    ...     rollout = env.rollout(max_episode_steps(dataset), planner, break_when_any_done=False)
    >>> returns, success = first_episode_returns(rollout)  # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
from functools import partial
from typing import Any, Mapping

import numpy as np
import torch
from torchrl.envs.transforms import TargetReturn

__all__ = [
    "ReturnToGoCondition",
    "eval_env",
    "first_episode_mask",
    "first_episode_returns",
    "first_success_steps",
    "make_eval_env",
    "make_gym_env",
    "max_episode_steps",
]


def _register(gym_id: str) -> None:
    if gym_id.startswith("PointMaze"):
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)


def max_episode_steps(dataset: Mapping) -> int:
    """The registered time limit of the environment a checkpoint's ``dataset`` section names."""
    import gymnasium as gym

    gym_id = _gym_id(dataset)
    _register(gym_id)
    return int(gym.spec(gym_id).max_episode_steps)


def _gym_id(dataset: Mapping) -> str:
    gym_id = (dataset.get("env") or {}).get("gym_id")
    if not gym_id:
        raise ValueError("The checkpoint's dataset section names no environment (dataset.env.gym_id).")
    return gym_id


def make_gym_env(gym_id: str, gym_kwargs: Mapping | None = None, max_episode_steps: int | None = None, device="cpu"):
    """One TorchRL ``GymEnv`` (PointMaze's ids registered first, with private copies of its maze files)."""
    from torchrl.envs import GymEnv

    kwargs = dict(gym_kwargs or {})
    if max_episode_steps:
        kwargs["max_episode_steps"] = int(max_episode_steps)
    if gym_id.startswith("PointMaze"):
        from torchrl_cplan.data.generation.maze import private_maze_files  # registers the PointMaze ids

        with private_maze_files():
            return GymEnv(gym_id, device=device, **kwargs)
    return GymEnv(gym_id, device=device, **kwargs)


class ReturnToGoCondition(TargetReturn):
    """The planner's return condition, updated by the rewards received (TorchRL's ``TargetReturn``,
    ``mode="reduce"``, in the data's normalised units).

    The condition starts at ``target_return`` (normalised, in [0, 1]) at every reset and follows the
    return-to-go recursion of the data it was trained on, ``G_{k+1} = (G_k - r_k) / gamma`` in raw units
    (``G = min + g (max - min)`` with ``return_stats``' ``gamma``, ``min``, ``max``), clamped to [0, 1]. With
    the undiscounted return-to-go (``gamma = 1``, truncation ``"ignore"``) it is the return still to collect
    to reach the target: the condition of Decision Transformer and of a public Decision Diffuser reproduction
    on halfcheetah. The paper's planner keeps the target fixed instead (no transform).

    Args:
        target_return (float): the normalised condition at a reset.
        return_stats (Mapping): the checkpoint's ``return_stats`` (``gamma``, ``min``, ``max``).
        in_key: the reward key. Defaults to ``"reward"``.
        out_key: the condition key the planner reads (its ``target_return_key``). Defaults to
            ``"target_return"``.

    Examples:
        >>> from torchrl.envs import GymEnv, TransformedEnv
        >>> stats = {"gamma": 1.0, "min": 0.0, "max": 100.0}  # CartPole pays 1 per step
        >>> env = TransformedEnv(GymEnv("CartPole-v1"), ReturnToGoCondition(1.0, stats))
        >>> env.rollout(3)["next", "target_return"].flatten().tolist()  # 1 - (rewards so far) / 100
        [0.9900000095367432, 0.9800000190734863, 0.9700000286102295]
    """

    def __init__(self, target_return: float, return_stats: Mapping, in_key="reward", out_key="target_return"):
        missing = [k for k in ("gamma", "min", "max") if k not in return_stats]
        if missing:
            raise KeyError(f"return_stats lacks {missing} (a checkpoint's 'return_stats' section has them).")
        self.gamma, self.low, self.high = (float(return_stats[k]) for k in ("gamma", "min", "max"))
        if not 0.0 < self.gamma <= 1.0 or not self.high > self.low:
            raise ValueError(f"return_stats needs 0 < gamma <= 1 and max > min, found {dict(return_stats)}.")
        if not 0.0 <= float(target_return) <= 1.0:
            raise ValueError(f"target_return must lie in [0, 1] (normalised), found {target_return}.")
        super().__init__(float(target_return), mode="reduce", in_keys=[in_key], out_keys=[out_key])

    def _apply_transform(self, reward: torch.Tensor, target_return: torch.Tensor) -> torch.Tensor:
        return reduced_return_condition(target_return, reward, self.gamma, self.low, self.high)


def reduced_return_condition(
    condition: torch.Tensor, reward: torch.Tensor, gamma: float, low: float, high: float
) -> torch.Tensor:
    """The normalised return condition after ``reward``: ``G' = (G - r) / gamma`` in raw units
    (``G = low + condition (high - low)``), normalised back and clamped to [0, 1]; ``condition``'s dtype kept.

    Examples:
        >>> reduced_return_condition(torch.tensor([1.0]), torch.tensor([10.0]), 1.0, 0.0, 100.0)
        tensor([0.9000])
    """
    span = high - low
    raw = (low + condition * span - reward) / gamma
    return ((raw - low) / span).clamp(0.0, 1.0).to(condition.dtype)


def make_eval_env(
    dataset: Mapping,
    planner: Any = None,
    *,
    num_envs: int = 1,
    parallel: bool = False,
    max_episode_steps: int | None = None,
    return_condition: str = "fixed",
    return_stats: Mapping | None = None,
    device="cpu",
):
    """The evaluation environment of a checkpoint's ``dataset`` section, batched, with the planner's transforms.

    ``SerialEnv`` (or ``ParallelEnv``) of ``num_envs`` Gym environments, float32 observations, the goal appended
    to the state when the data was goal-augmented (``goal_key``), then ``planner.make_env_transforms()`` (none
    when ``planner`` is ``None``, e.g. for a policy that reads ``observation`` only). ``return_condition``:
    ``"fixed"`` (the paper: the planner's ``target_return`` at every step) or ``"reduce"`` (a
    :class:`ReturnToGoCondition` from the planner's ``target_return``, updated by the rewards received, with the
    checkpoint's ``return_stats``; the planner reads it per call).

    Raises:
        ValueError: the section names no environment, or the environment's state size differs from the
            planner's (or, without a planner, from the section's ``obs_dim``), or ``return_condition`` is
            neither, or ``"reduce"`` comes without a planner or ``return_stats``.
    """
    if return_condition not in ("fixed", "reduce"):
        raise ValueError(f"return_condition must be 'fixed' or 'reduce', found {return_condition!r}.")
    if return_condition == "reduce" and (planner is None or return_stats is None):
        raise ValueError("return_condition='reduce' needs the planner and the checkpoint's return_stats.")
    from torchrl.envs import CatTensors, Compose, DoubleToFloat, ParallelEnv, SerialEnv, TransformedEnv

    gym_id = _gym_id(dataset)
    gym_kwargs = (dataset.get("env") or {}).get("gym_kwargs") or {}
    make = partial(make_gym_env, gym_id, gym_kwargs, max_episode_steps, "cpu")
    base = (ParallelEnv if parallel else SerialEnv)(num_envs, make) if num_envs > 1 else make()
    transforms = [DoubleToFloat()]
    goal_key = dataset.get("goal_key")
    if goal_key:
        transforms.append(CatTensors(["observation", goal_key], "observation", del_keys=False, sort=False))
    env = TransformedEnv(base, Compose(*transforms))
    obs_dim = env.observation_spec["observation"].shape[-1]
    expected = planner.obs_dim if planner is not None else dataset.get("obs_dim")
    if expected is not None and obs_dim != int(expected):
        env.close()
        raise ValueError(
            f"Environment {gym_id!r} gives {obs_dim}-d states (goal_key={goal_key!r}), "
            f"the checkpoint's networks take {expected}-d states."
        )
    if return_condition == "reduce":
        env.append_transform(
            ReturnToGoCondition(planner.target_return, return_stats, out_key=planner.target_return_key)
        )
    if planner is not None:
        env.append_transform(planner.make_env_transforms())
    return env.to(device) if str(device) != "cpu" else env


@contextlib.contextmanager
def eval_env(dataset: Mapping, planner: Any = None, **kwargs):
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


def first_episode_mask(rollout) -> torch.Tensor:
    """``[E, T]`` bool: the steps of ``[E, T]`` rollouts up to and including each environment's first ``done``."""
    done = rollout["next", "done"].squeeze(-1).long()
    return (done.cumsum(-1) - done) == 0


def first_episode_returns(rollout) -> tuple[np.ndarray, np.ndarray]:
    """Return and success (any positive reward) of the first episode of each environment of ``[E, T]`` rollouts."""
    first = rollout["next", "reward"].squeeze(-1) * first_episode_mask(rollout)
    return first.sum(-1).double().numpy(), (first > 0).any(-1).numpy()


def first_success_steps(rollout) -> np.ndarray:
    """``[E]`` float: the environment steps of each environment's first episode up to and including its first
    positive reward (a maze's goal reached), ``nan`` where the first episode never reaches it."""
    first = (rollout["next", "reward"].squeeze(-1) > 0) & first_episode_mask(rollout)
    steps = first.long().argmax(-1).double().numpy() + 1.0
    return np.where(first.any(-1).numpy(), steps, np.nan)
