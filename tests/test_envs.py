"""torchrl_cplan.envs: evaluation environments from a checkpoint's dataset section and first-episode returns."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_cplan.envs import (
    first_episode_mask,
    first_episode_returns,
    first_success_steps,
    make_eval_env,
    max_episode_steps,
)

HOPPER = {"env": {"gym_id": "Hopper-v5", "gym_kwargs": {}}, "obs_dim": 11}


def rollout(done: list[list[int]], reward: list[list[float]]) -> TensorDict:
    d = torch.tensor(done, dtype=torch.bool).unsqueeze(-1)
    r = torch.tensor(reward).unsqueeze(-1)
    return TensorDict({"next": {"done": d, "reward": r}}, batch_size=d.shape[:2])


def test_first_episode_mask_stops_after_the_first_done():
    td = rollout([[0, 0, 1, 0, 1], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], [[1.0] * 5] * 3)
    expected = [[1, 1, 1, 0, 0], [1, 1, 1, 1, 1], [1, 0, 0, 0, 0]]
    assert first_episode_mask(td).tolist() == [[bool(v) for v in row] for row in expected]


def test_first_episode_returns_sum_the_first_episode_only():
    td = rollout([[0, 1, 0], [0, 0, 1]], [[1.0, 2.0, 100.0], [0.0, 0.0, 0.0]])
    returns, success = first_episode_returns(td)
    np.testing.assert_allclose(returns, [3.0, 0.0])
    assert success.tolist() == [True, False]


def test_first_success_steps_count_to_the_first_reward_of_the_first_episode():
    # env 0: goal at its 2nd step; env 1: a reward only after its first done (not counted); env 2: at its 1st step
    td = rollout(
        [[0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], [[0.0, 1.0, 1.0, 0.0], [0.0, 0.0, 1.0, 1.0], [1.0, 0, 0, 0]]
    )
    steps = first_success_steps(td)
    np.testing.assert_array_equal(steps[[0, 2]], [2.0, 1.0])
    assert np.isnan(steps[1])


def test_max_episode_steps_is_the_registered_limit():
    assert max_episode_steps(HOPPER) == 1000


def test_make_eval_env_without_planner_checks_the_state_size():
    env = make_eval_env(HOPPER, num_envs=1)
    try:
        assert env.observation_spec["observation"].shape[-1] == 11
        assert env.reset()["observation"].dtype == torch.float32
    finally:
        env.close()
    with pytest.raises(ValueError, match="12-d states"):
        make_eval_env({**HOPPER, "obs_dim": 12})
    with pytest.raises(ValueError, match="dataset.env.gym_id"):
        make_eval_env({"obs_dim": 11})
