"""Private: small synthetic Minari datasets (random values, chosen episode lengths and end flags) for tests and
benchmarks. They go through ``minari.create_dataset_from_buffers``, so they are real Minari datasets on disk.
"""

from __future__ import annotations

import warnings
from typing import Sequence

import gymnasium as gym
import numpy as np

__all__ = ["write_synthetic_minari"]


def write_synthetic_minari(
    dataset_id: str,
    episode_lengths: Sequence[int],
    terminated: Sequence[bool] | None = None,
    obs_dim: int = 3,
    action_dim: int = 2,
    goal_dim: int | None = None,
    seed: int = 0,
):
    """Writes a Minari dataset under ``$MINARI_DATASETS_PATH`` and returns the ``minari.MinariDataset``.

    Args:
        dataset_id (str): Minari id, e.g. ``"test/tiny-v0"``.
        episode_lengths (sequence of int): steps ``T`` of each episode.
        terminated (sequence of bool, optional): whether each episode ends by termination (else by truncation).
            Defaults to alternating True, False, ...
        obs_dim (int, optional): state size. Defaults to 3.
        action_dim (int, optional): action size. Defaults to 2.
        goal_dim (int, optional): if given, a Dict observation space with keys ``observation``, ``achieved_goal``
            and ``desired_goal`` (the last two of this size), as PointMaze.
        seed (int, optional): numpy seed. Defaults to 0.
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    if terminated is None:
        terminated = [i % 2 == 0 for i in range(len(episode_lengths))]
    state_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    if goal_dim is None:
        observation_space = state_space
    else:
        goal_space = gym.spaces.Box(-np.inf, np.inf, (goal_dim,), np.float32)
        observation_space = gym.spaces.Dict(
            {"observation": state_space, "achieved_goal": goal_space, "desired_goal": goal_space}
        )
    action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
    buffers = []
    for i, (length, term) in enumerate(zip(episode_lengths, terminated)):
        obs = rng.normal(size=(length + 1, obs_dim)).astype(np.float32)
        if goal_dim is not None:
            obs = {
                "observation": obs,
                "achieved_goal": rng.normal(size=(length + 1, goal_dim)).astype(np.float32),
                "desired_goal": rng.normal(size=(length + 1, goal_dim)).astype(np.float32),
            }
        ends = np.zeros(length, dtype=bool)
        ends[-1] = True
        buffers.append(
            EpisodeBuffer(
                id=i,
                observations=obs,
                actions=rng.uniform(-1, 1, size=(length, action_dim)).astype(np.float32),
                rewards=rng.normal(size=length),
                terminations=ends & bool(term),
                truncations=ends & (not term),
            )
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # minari warns about every missing optional metadata field
        return minari.create_dataset_from_buffers(
            dataset_id,
            buffers,
            observation_space=observation_space,
            action_space=action_space,
            author="torchrl_cplan tests",
            author_email="none",
            code_permalink="none",
            algorithm_name="random",
            description="synthetic test data",
        )
