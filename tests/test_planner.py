import functools

import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import GymEnv, ParallelEnv, SerialEnv, TransformedEnv

from torchrl_cplan import TrajectoryPlanner
from torchrl_cplan.checkpoint import (
    build_inverse_dynamics,
    build_student,
    build_teacher,
    model_config,
    save_checkpoint,
)
from torchrl_cplan.data import Normalizer
from torchrl_cplan.modules import ConsistencyPlanSampler, HeunPlanSampler, consistency_times, karras_sigmas

OBS, ACT, C, H = 11, 3, 4, 8


def make_parts(seed=0):
    torch.manual_seed(seed)
    cfg = model_config(OBS, ACT, history_length=C, horizon=H, dim=8, dim_mults=(1, 2), inverse_dynamics_hidden=(32,))
    normalizer = Normalizer.fit(torch.randn(500, OBS) * 2 + 1)
    return cfg, build_teacher(cfg), build_student(cfg), build_inverse_dynamics(cfg), normalizer


def make_planner(method="cp", num_steps=2, **kwargs):
    cfg, teacher, student, h, normalizer = make_parts()
    kwargs.setdefault("history_length", C)
    kwargs.setdefault("horizon", H)
    if method == "cp":
        return TrajectoryPlanner.consistency(student, h, normalizer, num_steps=num_steps, **kwargs)
    return TrajectoryPlanner.decision_diffuser(teacher, h, normalizer, num_steps=num_steps, **kwargs)


def hopper(**kwargs):
    return GymEnv("Hopper-v5", **kwargs)


def _worker(make, policy):
    """A ParallelEnv worker with its own transforms (the README's per-worker layout)."""
    return TransformedEnv(make(), policy.make_env_transforms())


class Recorder(nn.Module):
    """Wraps a network and records its inputs (a forward pre-hook on the raw network)."""

    def __init__(self):
        super().__init__()
        self.inputs = []

    def hook(self, module, args):
        self.inputs.append(args[0].detach().clone())


class TestTrajectoryPlanner:
    def test_hopper_rollout_shapes_bounds_and_seed(self):
        env = hopper()
        planner = make_planner(action_spec=env.action_spec, seed=3)
        env = TransformedEnv(env, planner.make_env_transforms())
        env.set_seed(0)
        first = env.rollout(50, planner, break_when_any_done=False)
        assert first["action"].shape == (50, ACT)
        low, high = env.action_spec.space.low, env.action_spec.space.high
        assert bool(((first["action"] >= low) & (first["action"] <= high)).all())
        assert torch.isfinite(first["action"]).all()
        planner.set_seed(3)
        env.set_seed(0)
        again = env.rollout(50, planner, break_when_any_done=False)
        assert torch.equal(first["action"], again["action"])
        planner.set_seed(4)
        env.set_seed(0)
        assert not torch.equal(first["action"], env.rollout(50, planner, break_when_any_done=False)["action"])

    @pytest.mark.parametrize("env_cls", [SerialEnv, ParallelEnv])
    def test_batched_envs_with_partial_resets(self, env_cls):
        # Different time limits per worker force resets at different steps.
        makers = [functools.partial(hopper, max_episode_steps=7 + 3 * i) for i in range(4)]
        base = env_cls(4, makers) if env_cls is SerialEnv else env_cls(4, makers, mp_start_method="fork")
        planner = make_planner(action_spec=base.action_spec, seed=0)
        env = TransformedEnv(base, planner.make_env_transforms())
        try:
            env.set_seed(0)
            rollout = env.rollout(50, planner, break_when_any_done=False)
        finally:
            env.close()
        assert rollout.shape == (4, 50) and rollout["action"].shape == (4, 50, ACT)
        history = rollout["observation_history"].reshape(4, 50, C + 1, OBS)
        steps = rollout["step_count"][..., 0]
        for i in range(4):
            resets = (steps[i] == 0).nonzero().flatten().tolist()
            assert len(resets) >= 3  # resets happened on this worker ...
            for t in resets:  # ... and its history restarted: every row is the first observation
                assert torch.equal(history[i, t], rollout["observation"][i, t].expand(C + 1, OBS).to(history.dtype))
            t = resets[1] + 1
            assert torch.equal(history[i, t, -1], rollout["observation"][i, t]) and torch.equal(
                history[i, t, -2], rollout["observation"][i, t - 1]
            )
        # Worker time limits differ, so the reset steps differ across workers.
        assert len({tuple((steps[i] == 0).nonzero().flatten().tolist()) for i in range(4)}) == 4

    def test_collector(self):
        planner = make_planner(seed=0)
        collector = Collector(
            lambda: TransformedEnv(hopper(), planner.make_env_transforms()),
            planner,
            frames_per_batch=20,
            total_frames=40,
        )
        batches = [b for b in collector]
        collector.shutdown()
        assert len(batches) == 2 and batches[0]["action"].shape == (20, ACT)

    @pytest.mark.parametrize("method", ["cp", "dd"])
    def test_history_inpainted_before_every_call_and_after_the_last(self, method):
        planner = make_planner(method, num_steps=3, return_plan=True)
        rec = Recorder()
        planner.denoiser.model.register_forward_pre_hook(rec.hook)
        history = torch.randn(5, C + 1, OBS) * 2 + 1
        td = planner(TensorDict({"observation_history": history.reshape(5, -1)}, [5]))
        assert len(rec.inputs) == planner.network_calls
        known = planner.normalizer.normalize(history)
        for x_in in rec.inputs:
            ratio = x_in[:5, : C + 1] / known  # the network sees c_in(t) * the clean normalised history
            torch.testing.assert_close(ratio, ratio[:, :1, :1].expand_as(ratio), rtol=1e-4, atol=1e-5)
        # The returned plan starts with the observed current state (environment units).
        torch.testing.assert_close(td["plan"][:, 0], history[:, -1], rtol=1e-5, atol=1e-5)

    def test_inverse_dynamics_gets_the_observed_current_state(self):
        """Regression test: the authors' code fed the network's output at the current slot to h."""
        planner = make_planner("cp")

        class Garbage(nn.Module):  # a "consistency model" whose output is far from the history everywhere
            obs_dim, sigma_min, sigma_max = OBS, 0.002, 80.0

            def forward(self, x, sigma, **kwargs):
                return torch.full_like(x, 100.0)

        planner.denoiser = Garbage()
        seen = []
        planner.inverse_dynamics.register_forward_pre_hook(lambda m, args: seen.append(args))
        history = torch.randn(3, C + 1, OBS)
        planner(TensorDict({"observation_history": history.reshape(3, -1)}, [3]))
        current, nxt = seen[0]
        torch.testing.assert_close(current, planner.normalizer.normalize(history[:, -1]))
        assert torch.equal(nxt, torch.full_like(nxt, 100.0))

    def test_partial_history_is_repadded_with_the_first_state(self):
        planner = make_planner("cp")
        rec = Recorder()
        planner.denoiser.model.register_forward_pre_hook(rec.hook)
        history = torch.randn(2, C + 1, OBS)
        zeros = history.clone()
        zeros[0, : C - 1] = 0.0  # sample 0 is at step 1: only its last two rows are real
        td = TensorDict({"observation_history": zeros.reshape(2, -1), "step_count": torch.tensor([[1], [C + 3]])}, [2])
        planner(td)
        known = planner.normalizer.normalize(history)
        x_in = rec.inputs[0][:2, : C + 1]
        c_in = x_in[1, 0, 0] / known[1, 0, 0]
        expected0 = known[0, C - 1].expand(C, OBS)
        torch.testing.assert_close(x_in[0, :C] / c_in, expected0, rtol=1e-4, atol=1e-4)
        torch.testing.assert_close(x_in[1] / c_in, known[1], rtol=1e-4, atol=1e-4)

    def test_goal_written_into_the_last_row(self):
        planner = make_planner("dd", num_steps=2, goal_key="desired_goal", goal_dims=[0, 1], return_plan=True)
        history, goal = torch.randn(2, C + 1, OBS), torch.randn(2, 2)
        td = planner(TensorDict({"observation_history": history.reshape(2, -1), "desired_goal": goal}, [2]))
        torch.testing.assert_close(td["plan"][:, -1, :2], goal, rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(td["plan"][:, -1, 2:], torch.zeros(2, OBS - 2), rtol=1e-5, atol=1e-5)

    def test_per_call_target_return_and_guidance(self):
        planner = make_planner("cp", seed=0)
        history = torch.randn(2, (C + 1) * OBS)
        a = planner(TensorDict({"observation_history": history}, [2]))["action"]
        planner.set_seed(0)
        b = planner(
            TensorDict(
                {
                    "observation_history": history,
                    "target_return": torch.zeros(2, 1),
                    "guidance_scale": torch.tensor([0.0, 3.0]),
                },
                [2],
            )
        )["action"]
        assert a.shape == b.shape and not torch.equal(a, b)

    def test_state_dict_and_checkpoint_round_trip(self, tmp_path):
        cfg, teacher, student, h, normalizer = make_parts(seed=1)
        for p in student.parameters():
            p.data.normal_(0, 0.2)
        planner = TrajectoryPlanner.consistency(
            student, h, normalizer, history_length=C, horizon=H, seed=5, guidance_scale=0.7
        )
        history = TensorDict({"observation_history": torch.randn(3, (C + 1) * OBS)}, [3])
        expected = planner(history.clone())["action"]
        # state_dict into a fresh planner
        _, _, student2, h2, _ = make_parts(seed=2)
        fresh = TrajectoryPlanner.consistency(
            student2, h2, Normalizer.identity(OBS), history_length=C, horizon=H, seed=5, guidance_scale=0.7
        )
        fresh.load_state_dict(planner.state_dict())
        torch.testing.assert_close(fresh(history.clone())["action"], expected)
        # one checkpoint file, read in a "later process"
        path = save_checkpoint(
            tmp_path / "ckpt.pt",
            {
                "model": cfg,
                "student": student.state_dict(),
                "teacher": teacher.state_dict(),
                "inverse_dynamics": h.state_dict(),
                "normalizer": normalizer.state_dict(),
                "planner": planner.config(),
            },
        )
        loaded = TrajectoryPlanner.from_checkpoint(path, "cp", num_steps=2, seed=5)
        torch.testing.assert_close(loaded(history.clone())["action"], expected)
        assert TrajectoryPlanner.from_checkpoint(path, "dd", num_steps=3).network_calls == 5

    def test_checkpoint_errors(self, tmp_path):
        cfg, teacher, student, h, normalizer = make_parts()
        with pytest.raises(FileNotFoundError, match="nope.pt"):
            TrajectoryPlanner.from_checkpoint(tmp_path / "nope.pt")
        path = save_checkpoint(
            tmp_path / "t.pt",
            {
                "model": cfg,
                "teacher": teacher.state_dict(),
                "inverse_dynamics": h.state_dict(),
                "normalizer": normalizer.state_dict(),
            },
        )
        with pytest.raises(ValueError, match="student"):
            TrajectoryPlanner.from_checkpoint(path, "cp")
        bad_cfg = dict(cfg, obs_dim=OBS + 1)
        path = save_checkpoint(
            tmp_path / "bad.pt",
            {
                "model": bad_cfg,
                "teacher": teacher.state_dict(),
                "inverse_dynamics": h.state_dict(),
                "normalizer": normalizer.state_dict(),
            },
        )
        with pytest.raises(ValueError, match="teacher"):
            TrajectoryPlanner.from_checkpoint(path, "dd")
        (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
        with pytest.raises(ValueError, match="junk.pt"):
            TrajectoryPlanner.from_checkpoint(tmp_path / "junk.pt")

    def test_the_two_constructors_differ_only_in_the_sampler(self):
        cfg, teacher, student, h, normalizer = make_parts()
        cp = TrajectoryPlanner.consistency(student, h, normalizer, num_steps=2, history_length=C, horizon=H)
        dd = TrajectoryPlanner.decision_diffuser(teacher, h, normalizer, num_steps=20, history_length=C, horizon=H)
        assert isinstance(cp.sampler, ConsistencyPlanSampler) and isinstance(dd.sampler, HeunPlanSampler)
        assert type(cp) is type(dd)
        assert cp.inverse_dynamics is dd.inverse_dynamics and cp.normalizer is dd.normalizer
        assert (cp.network_calls, dd.network_calls) == (2, 39)
        assert ConsistencyPlanSampler(40).network_calls == 40  # the paper's largest N
        same = ("horizon", "history_length", "target_return", "guidance_scale", "in_keys", "out_keys", "goal_key")
        assert all(getattr(cp, k) == getattr(dd, k) for k in same)

    def test_both_planners_first_noise_level(self):
        cfg, teacher, student, h, normalizer = make_parts()
        dd = TrajectoryPlanner.decision_diffuser(teacher, h, normalizer, num_steps=5, sigma_max=5.0)
        expected = karras_sigmas(5, teacher.sigma_min, 5.0).flip(0).tolist()
        assert dd.sampler.sigmas == pytest.approx(expected) and dd.sampler.sigmas[0] == pytest.approx(5.0)
        assert TrajectoryPlanner.decision_diffuser(teacher, h, normalizer, num_steps=5).sampler.sigmas[0] == 80.0
        cp = TrajectoryPlanner.consistency(student, h, normalizer, num_steps=2, sigma_max=5.0)
        assert cp.sampler.times == pytest.approx(consistency_times(2, 40, student.sigma_min, 5.0))
        assert cp.sampler.times[0] == pytest.approx(5.0) and cp.network_calls == 2
        assert TrajectoryPlanner.consistency(student, h, normalizer, num_steps=2).sampler.times[0] == 80.0

    def test_decision_diffuser_churn(self):
        td = TensorDict({"observation_history": torch.randn(3, C + 1, OBS)}, [3])

        def act(planner):
            return planner(td.clone())["action"]

        ode, churned = make_planner("dd", 5, seed=0), make_planner("dd", 5, seed=0, S_churn=10.0)
        assert churned.network_calls == ode.network_calls == 9 and "S_churn=10.0" in repr(churned.sampler)
        a = act(churned)
        churned.set_seed(0)
        assert torch.equal(a, act(churned))  # the churn noise comes from the planner's seeded generator
        assert not torch.allclose(a, act(ode))
        with pytest.raises(ValueError, match="S_churn"):
            HeunPlanSampler(5, S_churn=-1.0)

    @pytest.mark.parametrize("method", ["cp", "dd"])
    def test_temperature(self, method):
        """``temperature`` reaches the sampler; 0 is the DETERMINISTIC mode's zero latent."""
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        td = TensorDict({"observation_history": torch.randn(3, C + 1, OBS)}, [3])
        cold = make_planner(method, 2, seed=0, temperature=0.0)
        assert cold.sampler.temperature == 0.0
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            deterministic = make_planner(method, 2, seed=1)(td.clone())["action"]
        torch.testing.assert_close(cold(td.clone())["action"], deterministic, rtol=0, atol=0)
        warm, half = make_planner(method, 2, seed=0), make_planner(method, 2, seed=0, temperature=0.5)
        assert not torch.allclose(warm(td.clone())["action"], half(td.clone())["action"])

    def test_episode_latent(self):
        """One latent per episode: drawn where ``is_init`` is set, carried otherwise; with Heun at S_churn = 0 it is
        the only noise, so a carried latent and the same history give the same action."""
        planner = make_planner("dd", 3, seed=0, episode_latent=True)
        assert "plan_latent" in planner.out_keys and "is_init" in planner.in_keys
        history = torch.randn(2, C + 1, OBS)
        start = TensorDict({"observation_history": history, "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
        first = planner(start.clone())
        z = first["plan_latent"]
        assert z.shape == (2, C + H, OBS) and z.std() > 0.5
        carried = first.clone().set("is_init", torch.zeros(2, 1, dtype=torch.bool))
        again = planner(carried)
        assert torch.equal(again["plan_latent"], z) and torch.equal(again["action"], first["action"])
        fresh = planner(start.clone())  # a new episode: a new latent, so (almost surely) a new action
        assert not torch.equal(fresh["plan_latent"], z) and not torch.equal(fresh["action"], first["action"])
        partial = first.clone().set("is_init", torch.tensor([[True], [False]]))
        out = planner(partial)["plan_latent"]
        assert not torch.equal(out[0], z[0]) and torch.equal(out[1], z[1])
        # without the option every plan draws afresh
        plain = make_planner("dd", 3, seed=0)
        assert "plan_latent" not in plain(start.clone()).keys()
        # a first call outside an environment draws afresh; a carried latent needs is_init to tell episodes apart
        assert planner(TensorDict({"observation_history": history}, [2]))["plan_latent"].shape == z.shape
        with pytest.raises(KeyError, match="is_init"):
            planner(TensorDict({"observation_history": history, "plan_latent": z}, [2]))
        with pytest.raises(ValueError, match="plan_latent"):
            planner(first.clone().set("plan_latent", torch.zeros(2, C + H, OBS + 1)))
        # a deterministic call (zero latent, no noise) passes the episode's latent through unchanged
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        with set_exploration_type(ExplorationType.DETERMINISTIC):
            assert torch.equal(planner(carried.clone())["plan_latent"], z)
            assert not planner(start.clone())["plan_latent"].any()  # none carried yet: the zero latent it used
            assert not planner(first.clone())["plan_latent"].any()  # an episode starts (is_init): its zero latent

    @pytest.mark.parametrize("layout", ["serial", "parallel-per-worker"])
    def test_episode_latent_rollout_with_partial_resets(self, layout):
        """The primer carries the latent through env.step; each reset (every `limit` steps) draws a new one."""
        limits = (5, 7)
        planner = make_planner("cp", seed=0, episode_latent=True)
        makers = [functools.partial(hopper, max_episode_steps=m) for m in limits]
        if layout == "serial":
            env = TransformedEnv(SerialEnv(2, makers), planner.make_env_transforms())
        else:
            env = ParallelEnv(2, [functools.partial(_worker, m, planner) for m in makers], mp_start_method="fork")
        try:
            env.set_seed(0)
            z = env.rollout(12, planner, break_when_any_done=False)["plan_latent"]
        finally:
            if not env.is_closed:
                env.close()
        assert z.shape == (2, 12, C + H, OBS)
        for i, limit in enumerate(limits):
            kept = [torch.equal(z[i, t], z[i, t - 1]) for t in range(1, 12)]
            assert kept == [t % limit != 0 for t in range(1, 12)], (limit, kept)

    def test_open_loop(self):
        env = SerialEnv(2, hopper)
        planner = make_planner("cp", action_spec=env.action_spec, seed=0)
        calls = []
        planner.denoiser.model.register_forward_pre_hook(lambda m, a: calls.append(1))
        env = TransformedEnv(env, planner.make_env_transforms())
        actor = planner.open_loop(4)
        rollout = env.rollout(12, actor, break_when_any_done=False)
        assert rollout["action"].shape == (2, 12, ACT)
        assert not rollout["next", "done"].any()
        assert len(calls) == 3 * planner.network_calls  # one plan every 4 steps (no episode ended in 12 steps)
        # built through the constructor around the same modules, with this planner's options
        inner = actor.actor
        assert type(inner) is TrajectoryPlanner and inner is not planner
        assert (inner.action_steps, planner.action_steps) == (4, 1)
        for name in ("denoiser", "sampler", "inverse_dynamics", "normalizer", "action_spec"):
            assert getattr(inner, name) is getattr(planner, name)
        assert torch.equal(inner.action_low, planner.action_low) and inner._seed == planner._seed

    @pytest.mark.parametrize("layout", ["serial", "parallel", "parallel-per-worker", "collector-per-worker"])
    def test_open_loop_in_every_layout_with_partial_resets(self, layout):
        """The cache of planned actions survives env.step wherever the transforms sit; resets re-plan at once."""
        n, limits = 4, (7, 10)
        planner = make_planner("cp", seed=0)
        policy = planner.open_loop(n)
        makers = [functools.partial(hopper, max_episode_steps=m) for m in limits]
        if layout == "serial":
            env = TransformedEnv(SerialEnv(2, makers), policy.make_env_transforms())
        elif layout == "parallel":
            env = TransformedEnv(ParallelEnv(2, makers, mp_start_method="fork"), policy.make_env_transforms())
        else:
            env = ParallelEnv(2, [functools.partial(_worker, m, policy) for m in makers], mp_start_method="fork")
        try:
            env.set_seed(0)
            if layout.startswith("collector"):
                collector = Collector(env, policy, frames_per_batch=2 * 14, total_frames=2 * 14)
                rollout = next(iter(collector))
                collector.shutdown()
            else:
                rollout = env.rollout(14, policy, break_when_any_done=False)
        finally:
            if not env.is_closed:
                env.close()
        assert rollout["action"].shape == (2, 14, ACT)
        for i, limit in enumerate(limits):  # counts 1..n, restarted by every reset (each `limit` steps)
            expected = [1 + (t % limit) % n for t in range(14)]
            assert rollout["counter"][i, :, 0].tolist() == expected

    def test_open_loop_actions_follow_the_plan(self):
        """The n executed actions are h(s_k, s_k+1), h(s_k+1, s_k+2), ... along one plan, the first from the
        observed state: the planner's action_steps as a constructor argument gives them directly."""
        cfg, teacher, student, h, normalizer = make_parts()
        history = TensorDict({"observation_history": torch.randn(2, (C + 1) * OBS)}, [2])
        one = TrajectoryPlanner.consistency(student, h, normalizer, history_length=C, horizon=H, seed=0)
        many = TrajectoryPlanner.consistency(
            student, h, normalizer, history_length=C, horizon=H, seed=0, action_steps=3, return_plan=True
        )
        out = many(history.clone())
        assert out["action"].shape == (2, 3, ACT)
        torch.testing.assert_close(out["action"][:, 0], one(history.clone())["action"])
        plan = normalizer.normalize(out["plan"])
        with torch.no_grad():
            torch.testing.assert_close(out["action"][:, 1], h(plan[:, 1], plan[:, 2]).clamp(-1, 1))
        with pytest.raises(ValueError, match="action_steps must be in"):
            TrajectoryPlanner.consistency(student, h, normalizer, history_length=C, horizon=H, action_steps=H)

    def test_bad_input(self):
        planner = make_planner("cp")
        with pytest.raises(KeyError, match="make_env_transforms"):
            planner(TensorDict({"observation": torch.randn(2, OBS)}, [2]))
        with pytest.raises(ValueError, match="observation_history"):
            planner(TensorDict({"observation_history": torch.randn(2, (C + 1) * (OBS + 1))}, [2]))
        nan = torch.randn(2, (C + 1) * OBS)
        nan[1, 3] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            planner(TensorDict({"observation_history": nan}, [2]))
        with pytest.raises(ValueError, match="target_return"):
            planner(
                TensorDict(
                    {"observation_history": torch.randn(2, (C + 1) * OBS), "target_return": torch.full((2, 1), 1.5)},
                    [2],
                )
            )
        with pytest.raises(ValueError, match="target_return"):
            make_planner("cp", target_return=-0.1)

    def test_step_count_input(self):
        """Integral floats are cast (``env.reset().float()``); other counts raise naming the key and the shape."""
        planner = make_planner("cp", seed=0)
        history = torch.randn(2, (C + 1) * OBS)

        def act(step_count):
            planner.set_seed(0)
            return planner(TensorDict({"observation_history": history, "step_count": step_count}, [2]))["action"]

        expected = act(torch.tensor([[1], [C + 3]]))
        torch.testing.assert_close(act(torch.tensor([[1.0], [C + 3.0]])), expected, rtol=0, atol=0)
        with pytest.raises(ValueError, match="'step_count' must hold whole step counts"):
            act(torch.tensor([[1.5], [2.0]]))
        with pytest.raises(ValueError, match=r"'step_count' must have shape \[\*B, 1\].*found \[2, 3\]"):
            act(torch.zeros(2, 3, dtype=torch.long))
        with pytest.raises(ValueError, match="'step_count' must be >= 0"):
            act(torch.tensor([[1], [-2]]))

    @pytest.mark.parametrize("method", ["cp", "dd"])
    def test_validate_args_switch(self, method):
        """Off, the value checks (syncs) are skipped: a NaN history gives NaN actions; on, it raises naming the key.
        Valid inputs give the same actions either way; key and shape errors stay."""
        checked, unchecked = make_planner(method, seed=0), make_planner(method, seed=0, validate_args=False)
        assert checked.validate_args and not unchecked.validate_args
        td = TensorDict(
            {"observation_history": torch.randn(2, (C + 1) * OBS), "step_count": torch.tensor([[1], [9]])}, [2]
        )
        assert torch.equal(checked(td.clone())["action"], unchecked(td.clone())["action"])
        nan = td.clone()
        nan["observation_history"][1, 3] = float("nan")
        with pytest.raises(ValueError, match="'observation_history' contains NaN"):
            checked(nan.clone())
        out = unchecked(nan.clone())["action"]
        assert out.shape == (2, ACT) and torch.isnan(out[1]).all() and torch.isfinite(out[0]).all()
        unchecked(TensorDict({**td, "target_return": torch.full((2, 1), 1.5)}, [2]))  # no range check either
        with pytest.raises(ValueError, match="observation_history"):  # a shape check reads no value: it stays
            unchecked(TensorDict({"observation_history": torch.randn(2, (C + 1) * OBS + 1)}, [2]))
        with pytest.raises(KeyError, match="make_env_transforms"):
            unchecked(TensorDict({"observation": torch.randn(2, OBS)}, [2]))

    def test_validate_args_class_default(self):
        from torchrl_cplan._utils import ValidateArgs

        try:
            TrajectoryPlanner.set_default_validate_args(False)  # this class only
            assert not make_planner("cp").validate_args and make_planner("cp", validate_args=True).validate_args
        finally:
            del TrajectoryPlanner._validate_args_default  # back to the shared default
        assert make_planner("cp").validate_args
        try:
            ValidateArgs.set_default_validate_args(False)  # every class that has not set its own
            assert not make_planner("cp").validate_args
        finally:
            ValidateArgs.set_default_validate_args(True)
        assert make_planner("cp", validate_args=False).open_loop(2).actor.validate_args is False

    def test_validate_args_off_syncs_nothing_in_the_planner(self, monkeypatch):
        """With validate_args=False, no check of the planner reads a tensor value (each would be a host sync)."""
        import torchrl_cplan.modules.planner as planner_module

        planner = make_planner("cp", seed=0, validate_args=False)
        calls = []
        import torchrl_cplan.modules.sampling as sampling_module

        monkeypatch.setattr(planner_module, "check_finite", lambda *a: calls.append("check_finite"))
        monkeypatch.setattr(sampling_module, "check_finite", lambda *a: calls.append("sampler_check_finite"))
        for name in ("_check_action", "_check_step_count", "_check_target_return", "_check_guidance_scale"):
            monkeypatch.setattr(planner, name, lambda *a, _n=name: calls.append(_n))
        td = {"observation_history": torch.randn(2, (C + 1) * OBS), "step_count": torch.tensor([[1], [9]])}
        planner(TensorDict({**td, "target_return": torch.ones(2, 1), "guidance_scale": torch.ones(2)}, [2]))
        assert calls == []
        planner.validate_args = True
        planner(TensorDict({**td, "target_return": torch.ones(2, 1), "guidance_scale": torch.ones(2)}, [2]))
        assert set(calls) == {"check_finite", "_check_action", "_check_step_count", "_check_target_return"} | {
            "_check_guidance_scale",
            "sampler_check_finite",
        }

    def test_load_planner_from_a_file_or_its_dictionary(self, tmp_path):
        from torchrl_cplan.checkpoint import load_checkpoint, load_planner

        cfg, teacher, student, h, normalizer = make_parts(seed=1)
        payload = {
            "model": cfg,
            "student": student.state_dict(),
            "teacher": teacher.state_dict(),
            "inverse_dynamics": h.state_dict(),
            "normalizer": normalizer.state_dict(),
            "planner": {"guidance_scale": 0.5},
        }
        path = save_checkpoint(tmp_path / "ckpt.pt", payload)
        history = TensorDict({"observation_history": torch.randn(3, (C + 1) * OBS)}, [3])
        expected = TrajectoryPlanner.from_checkpoint(path, "dd", num_steps=3, seed=2)(history.clone())["action"]
        for source in (path, load_checkpoint(path)):
            planner = load_planner(source, "dd", num_steps=3, seed=2)
            assert type(planner) is TrajectoryPlanner and planner.guidance_scale == 0.5
            torch.testing.assert_close(planner(history.clone())["action"], expected, rtol=0, atol=0)
        assert load_planner(path, "cp", compile=True).compiled
        with pytest.raises(ValueError, match="lacks the section"):
            load_planner({k: v for k, v in load_checkpoint(path).items() if k != "student"}, "cp")
        with pytest.raises(ValueError, match="not a torchrl_cplan checkpoint"):
            load_planner(payload, "cp")  # no format: not written by save_checkpoint
        with pytest.raises(ValueError, match="method must be"):
            load_planner(path, "ddpm")

        class Mine(TrajectoryPlanner):
            pass

        assert type(Mine.from_checkpoint(path, "cp")) is Mine

    def test_guidance_scale_outside_the_distilled_range(self, tmp_path):
        cfg, teacher, student, h, normalizer = make_parts()
        student.guidance_range = (0.0, 1.0)
        history = torch.randn(2, (C + 1) * OBS)

        def call(planner, w):
            return planner(TensorDict({"observation_history": history, "guidance_scale": torch.full((2,), w)}, [2]))

        planner = TrajectoryPlanner.consistency(student, h, normalizer, history_length=C, horizon=H)
        call(planner, 0.5)  # inside: nothing
        with pytest.warns(UserWarning, match=r"outside \[0.0, 1.0\], the range the student was distilled for"):
            call(planner, -0.5)
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("error")
            call(planner, -0.5)  # warned once
            call(
                TrajectoryPlanner.consistency(
                    student, h, normalizer, history_length=C, horizon=H, guidance_check="off"
                ),
                3.0,
            )
        strict = TrajectoryPlanner.consistency(
            student, h, normalizer, history_length=C, horizon=H, guidance_check="raise"
        )
        with pytest.raises(ValueError, match="outside"):
            call(strict, 1.5)
        with pytest.raises(ValueError, match="outside"):
            TrajectoryPlanner.consistency(
                student, h, normalizer, history_length=C, horizon=H, guidance_scale=2.0, guidance_check="raise"
            )
        with pytest.raises(ValueError, match="'guidance_scale' .*is NaN"):
            call(planner, float("nan"))
        with pytest.raises(ValueError, match="guidance_scale .*is NaN"):
            make_planner("dd", guidance_scale=float("nan"))
        # the checkpoint carries the range: its own section, else the distillation config of older files
        common = {
            "model": cfg,
            "student": student.state_dict(),
            "inverse_dynamics": h.state_dict(),
            "normalizer": normalizer.state_dict(),
        }
        path = save_checkpoint(tmp_path / "a.pt", {**common, "guidance_range": [0.0, 2.0]})
        assert TrajectoryPlanner.from_checkpoint(path, "cp").denoiser.guidance_range == (0.0, 2.0)
        path = save_checkpoint(
            tmp_path / "b.pt", {**common, "config": {"loss": {"guidance_scale_min": 0.0, "guidance_scale_max": 1.0}}}
        )
        assert TrajectoryPlanner.from_checkpoint(path, "cp").denoiser.guidance_range == (0.0, 1.0)
        assert (
            TrajectoryPlanner.from_checkpoint(save_checkpoint(tmp_path / "c.pt", common), "cp").denoiser.guidance_range
            is None
        )

    @pytest.mark.parametrize("method, options", [("cp", {}), ("dd", {"S_churn": 40.0})])
    def test_deterministic_exploration_type(self, method, options):
        """DETERMINISTIC: a zero latent, no injected noise: equal inputs give equal actions, whatever the seed."""
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        history = TensorDict({"observation_history": torch.randn(3, (C + 1) * OBS)}, [3])
        planner = make_planner(method, num_steps=2, seed=0, return_plan=True, **options)
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            first = planner(history.clone())
            planner.set_seed(123)
            second = planner(history.clone())
        torch.testing.assert_close(second["action"], first["action"], rtol=0, atol=0)
        torch.testing.assert_close(second["plan"], first["plan"], rtol=0, atol=0)
        sampled = [planner(history.clone())["action"] for _ in range(2)]  # default (random) mode: samples
        assert not torch.equal(sampled[0], sampled[1]) and not torch.equal(sampled[0], first["action"])
        if method == "cp":  # the chain by hand: f(0 at T), then f(x0 + sqrt(t^2 - eps^2) * 0 at t) = f(x0 at t)
            times = planner.sampler.times
            f = planner.denoiser
            known = planner.normalizer.normalize(history["observation_history"].reshape(3, C + 1, OBS))

            def inpaint(x):
                return torch.cat([known, x[:, C + 1 :]], dim=1)

            kw = {"return_to_go": torch.ones(3, 1), "guidance_scale": torch.ones(3)}
            with torch.no_grad():
                x = f(inpaint(torch.zeros(3, C + H, OBS)), torch.full((3,), times[0]), **kw)
                x = inpaint(f(inpaint(x), torch.full((3,), times[1]), **kw))
            torch.testing.assert_close(planner.normalizer.normalize(first["plan"]), x[:, C:], rtol=1e-5, atol=1e-5)

    def test_unbatched_and_device_argument(self):
        planner = make_planner("dd", num_steps=2, device="cpu", return_plan=True)
        td = planner(TensorDict({"observation_history": torch.randn((C + 1) * OBS)}, []))
        assert td["action"].shape == (ACT,) and td["plan"].shape == (H, OBS)
        assert planner.device == torch.device("cpu")

    @pytest.mark.parametrize("method", ["cp", "dd"])
    def test_compiled_denoiser_gives_the_same_actions(self, method):
        # aot_eager traces the denoiser with dynamo and AOTAutograd (what inductor would get) without a C++ build
        history = TensorDict({"observation_history": torch.randn(3, (C + 1) * OBS)}, [3])
        eager = make_planner(method, num_steps=2, seed=0, return_plan=True)
        compiled = make_planner(method, num_steps=2, seed=0, return_plan=True)
        graphs = []

        def backend(gm, example_inputs):
            graphs.append(gm)
            return torch._dynamo.lookup_backend("aot_eager")(gm, example_inputs)

        compiled.compile_denoiser(backend=backend, fullgraph=True)
        a, b = eager(history.clone()), compiled(history.clone())
        assert graphs, "the compiled planner never ran its denoiser through torch.compile"
        torch.testing.assert_close(b["plan"], a["plan"], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(b["action"], a["action"], rtol=1e-5, atol=1e-5)

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
    def test_cuda(self):
        planner = make_planner("cp", device="cuda", seed=0)
        td = planner(TensorDict({"observation_history": torch.randn(2, (C + 1) * OBS)}, [2]))
        assert td["action"].device.type == "cuda"
