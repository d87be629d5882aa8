"""torchrl_cplan.envs: evaluation environments from a checkpoint's dataset section and first-episode returns."""

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_cplan.envs import (
    ReturnToGoCondition,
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


def expected_conditions(rollout, target, gamma, low, high):
    """The condition the planner should read at each step of ``[T]`` rollout: the target after every reset, then
    ``G' = (G - r) / gamma`` in raw units, normalised and clamped (a plain loop)."""
    out, g = [], target
    for k in range(rollout.shape[0]):
        out.append(g)
        raw = (low + g * (high - low) - float(rollout["next", "reward"][k])) / gamma
        g = target if bool(rollout["next", "done"][k]) else min(max((raw - low) / (high - low), 0.0), 1.0)
    return out


@pytest.mark.parametrize("gamma", [1.0, 0.5])
def test_return_to_go_condition_follows_the_return_recursion(gamma):
    from torchrl.envs import GymEnv, TransformedEnv

    stats = {"gamma": gamma, "min": 0.0, "max": 100.0, "truncation": "ignore"}
    env = TransformedEnv(GymEnv("CartPole-v1"), ReturnToGoCondition(0.1, stats))  # CartPole pays 1 per step
    env.set_seed(0)
    td = env.rollout(40, break_when_any_done=False)  # random actions: CartPole falls, resets and goes on
    assert bool(td["next", "done"].any())  # the reset path is exercised
    got = td["target_return"].flatten().tolist()
    np.testing.assert_allclose(got, expected_conditions(td, 0.1, gamma, 0.0, 100.0), atol=1e-6)
    if gamma == 0.5:  # 0.1 -> 0.18 -> 0.34 -> 0.66 -> clamped at 1: the discounted recursion, exactly
        np.testing.assert_allclose(got[:5], [0.1, 0.18, 0.34, 0.66, 1.0], atol=1e-6)
    else:
        np.testing.assert_allclose(got[:3], [0.1, 0.09, 0.08], atol=1e-6)
    env.close()


def test_return_to_go_condition_errors_name_what_is_wrong():
    with pytest.raises(KeyError, match="max"):
        ReturnToGoCondition(1.0, {"gamma": 1.0, "min": 0.0})
    with pytest.raises(ValueError, match="max > min"):
        ReturnToGoCondition(1.0, {"gamma": 1.0, "min": 1.0, "max": 1.0})
    with pytest.raises(ValueError, match="target_return"):
        ReturnToGoCondition(1.5, {"gamma": 1.0, "min": 0.0, "max": 1.0})
    with pytest.raises(ValueError, match="return_condition"):
        make_eval_env(HOPPER, return_condition="decrement")
    with pytest.raises(ValueError, match="return_stats"):
        make_eval_env(HOPPER, return_condition="reduce")


def test_eval_env_hands_the_reduced_condition_to_the_planner():
    from test_planner import make_planner

    planner = make_planner(validate_args=True)  # a per-call target outside [0, 1] would raise
    seen = []
    forward = planner.forward

    def spy(td):
        seen.append(td["target_return"].clone())
        return forward(td)

    planner.forward = spy
    stats = {"gamma": 1.0, "min": 0.0, "max": 20.0}
    env = make_eval_env(HOPPER, planner, num_envs=2, return_condition="reduce", return_stats=stats)
    try:
        env.set_seed(0)
        td = env.rollout(4, planner, break_when_any_done=False)
    finally:
        env.close()
    assert len(seen) == 4 and torch.equal(torch.stack(seen, 1), td["target_return"])
    for e in range(2):
        np.testing.assert_allclose(
            td["target_return"][e].flatten().tolist(), expected_conditions(td[e], 1.0, 1.0, 0.0, 20.0), atol=1e-6
        )
    assert bool((td["target_return"][:, -1] < 1.0).all())  # hopper's rewards lowered it
