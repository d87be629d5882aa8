import pytest
import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import SoftUpdate

from torchrl_cplan import (
    ConsistencyPrecond,
    EDMLoss,
    EDMPrecond,
    GuidedConsistencyDistillationLoss,
    InverseDynamics,
    InverseDynamicsLoss,
    TemporalUnet,
)

C, H, D = 2, 6, 3


def windows(batch=8, nested=False):
    td = TensorDict(
        {
            "observation": torch.randn(batch, C + H, D),
            "return_to_go": torch.rand(batch, 1),
            "mask": torch.ones(batch, C + H, dtype=torch.bool),
        },
        [batch],
    )
    if nested:
        td = TensorDict({"data": td}, [batch])
    return td


def teacher_and_student():
    teacher = EDMPrecond(TemporalUnet(obs_dim=D, dim=8, dim_mults=(1, 2)))
    return teacher, ConsistencyPrecond.from_teacher(teacher)


class OracleDenoiser(nn.Module):
    """Returns the clean window exactly on the rows that carry a loss and garbage elsewhere."""

    obs_dim = D
    sigma_data = 0.5

    def __init__(self, x0, garbage_rows):
        super().__init__()
        self.x0, self.garbage_rows, self.inputs, self.drop_masks = x0, garbage_rows, [], []
        self.dummy = nn.Parameter(torch.zeros(()))

    def loss_weight(self, sigma):
        return (sigma**2 + 0.25) / (0.5 * sigma) ** 2

    def forward(self, x, sigma, return_to_go=None, drop_mask=None):
        self.inputs.append(x.detach().clone())
        self.drop_masks.append(drop_mask)
        out = self.x0.clone()
        out[self.garbage_rows] = 1e3
        return out + 0 * self.dummy


class TestEDMLoss:
    def test_keys_scalar_and_gradients(self):
        teacher, _ = teacher_and_student()
        loss = EDMLoss(teacher, history_length=C)
        out = loss(windows())
        assert set(out.keys()) == {"loss_edm", "denoising_mse", "sigma_mean"}
        assert all(k.startswith("loss") for k in out.keys() if "loss" in k)
        assert out["loss_edm"].shape == ()
        out["loss_edm"].backward()
        assert all(p.grad is not None for p in teacher.parameters())

    def test_history_and_padding_carry_no_loss(self):
        td = windows()
        td["mask"][:, -2:] = False  # padded tail
        x0 = td["observation"]
        rows = torch.zeros(8, C + H, dtype=torch.bool)
        rows[:, : C + 1] = True
        rows[:, -2:] = True
        oracle = OracleDenoiser(x0, rows)
        out = EDMLoss(oracle, history_length=C)(td)
        assert out["loss_edm"].item() == 0.0
        # The history (C rows and the current state) is written into the noisy input.
        assert torch.equal(oracle.inputs[0][:, : C + 1], x0[:, : C + 1])
        assert not torch.equal(oracle.inputs[0][:, C + 1 :], x0[:, C + 1 :])
        # An error on a planned valid row is counted.
        rows[:, -3] = True
        assert EDMLoss(OracleDenoiser(x0, rows), history_length=C)(td)["loss_edm"].item() > 0

    @pytest.mark.parametrize("p", [0.0, 1.0])
    def test_condition_dropout(self, p):
        oracle = OracleDenoiser(torch.zeros(8, C + H, D), torch.zeros(8, C + H, dtype=torch.bool))
        EDMLoss(oracle, history_length=C, p_uncond=p)(windows())
        assert bool((oracle.drop_masks[0] == bool(p)).all())

    def test_condition_dropout_rate(self):
        oracle = OracleDenoiser(torch.zeros(4000, C + H, D), torch.zeros(4000, C + H, dtype=torch.bool))
        EDMLoss(oracle, history_length=C, p_uncond=0.25)(windows(4000))
        assert abs(oracle.drop_masks[0].float().mean().item() - 0.25) < 0.03

    def test_reduction_none_and_nested_keys(self):
        teacher, _ = teacher_and_student()
        loss = EDMLoss(teacher, history_length=C, reduction="none")
        loss.set_keys(observation=("data", "observation"), return_to_go=("data", "return_to_go"), mask=("data", "mask"))
        assert loss(windows(5, nested=True))["loss_edm"].shape == (5,)

    def test_bad_input(self):
        loss = EDMLoss(teacher_and_student()[0], history_length=C)
        td = windows()
        with pytest.raises(KeyError, match="return_to_go"):
            loss(td.exclude("return_to_go"))
        with pytest.raises(ValueError, match="observation"):
            loss(td.set("observation", torch.randn(8, C + H, D + 1)))
        td = windows()
        td["observation"][0, 3, 1] = float("inf")
        with pytest.raises(ValueError, match="NaN or inf"):
            loss(td)
        with pytest.raises(ValueError, match="return_to_go"):
            loss(windows().set("return_to_go", torch.rand(8, 2)))
        with pytest.raises(ValueError, match="mask"):
            loss(windows().set("mask", torch.ones(8, C + H - 1, dtype=torch.bool)))
        with pytest.raises(ValueError, match="history_length"):
            EDMLoss(teacher_and_student()[0], history_length=C + H)(windows())

    def test_loss_falls(self):
        torch.manual_seed(0)
        teacher, _ = teacher_and_student()
        loss = EDMLoss(teacher, history_length=C)
        opt = torch.optim.Adam(loss.parameters(), lr=3e-3)
        td = windows(32)
        td["observation"] = td["observation"] * 0.3 + torch.linspace(-1, 1, C + H)[None, :, None]

        def evaluate():
            torch.manual_seed(123)
            return sum(loss(td)["loss_edm"].item() for _ in range(10))

        before = evaluate()
        for _ in range(300):
            opt.zero_grad()
            loss(td)["loss_edm"].backward()
            opt.step()
        assert evaluate() < 0.5 * before


class TestInverseDynamicsLoss:
    def transitions(self, batch=16):
        return TensorDict(
            {
                "observation": torch.randn(batch, 4),
                ("next", "observation"): torch.randn(batch, 4),
                "action": torch.rand(batch, 2) * 2 - 1,
            },
            [batch],
        )

    def test_keys_value_and_gradients(self):
        h = InverseDynamics(obs_dim=4, action_dim=2)
        loss = InverseDynamicsLoss(h)
        td = self.transitions()
        out = loss(td)
        expected = (h(td["observation"], td["next", "observation"]) - td["action"]).pow(2).mean()
        torch.testing.assert_close(out["loss_inverse_dynamics"], expected)
        out["loss_inverse_dynamics"].backward()
        assert all(p.grad is not None for p in h.parameters())

    def test_reduction_none_nested_keys_and_errors(self):
        loss = InverseDynamicsLoss(InverseDynamics(obs_dim=4, action_dim=2), reduction="none")
        loss.set_keys(observation=("data", "obs"), next_observation=("data", "next_obs"), action=("data", "act"))
        td = self.transitions(6)
        nested = TensorDict(
            {"data": {"obs": td["observation"], "next_obs": td["next", "observation"], "act": td["action"]}}, [6]
        )
        assert loss(nested)["loss_inverse_dynamics"].shape == (6,)
        with pytest.raises(KeyError, match="act"):
            loss(nested.exclude(("data", "act")))
        with pytest.raises(ValueError, match="act"):
            loss(nested.set(("data", "act"), torch.rand(6, 3)))

    def test_loss_falls(self):
        torch.manual_seed(0)
        h = InverseDynamics(obs_dim=4, action_dim=2, hidden_sizes=(64, 64))
        loss = InverseDynamicsLoss(h)
        td = self.transitions(64)
        td["action"] = torch.tanh(td["next", "observation"][:, :2] - td["observation"][:, :2])
        opt = torch.optim.Adam(h.parameters(), lr=1e-3)
        before = loss(td)["loss_inverse_dynamics"].item()
        for _ in range(300):
            opt.zero_grad()
            loss(td)["loss_inverse_dynamics"].backward()
            opt.step()
        assert loss(td)["loss_inverse_dynamics"].item() < 0.1 * before


class TestGuidedConsistencyDistillationLoss:
    def test_keys_and_gradients_student_only(self):
        teacher, student = teacher_and_student()
        loss = GuidedConsistencyDistillationLoss(student, teacher, history_length=C, num_scales=10)
        SoftUpdate(loss, eps=0.95)
        out = loss(windows())
        assert set(out.keys()) == {"loss_consistency", "consistency_rmse", "guidance_scale_mean"}
        assert out["loss_consistency"].shape == ()
        out["loss_consistency"].backward()
        params = list(loss.parameters())
        assert len(params) == len(list(student.parameters()))
        assert all(p.grad is not None for p in params)
        assert all(p.grad is None for p in teacher.parameters())
        assert all(t.grad is None for t in loss.teacher_network_params.values(True, True))
        assert all(t.grad is None for t in loss.target_student_network_params.values(True, True))
        teacher_ids = {id(t) for t in loss.teacher_network_params.values(True, True)}
        assert not teacher_ids & {id(p) for p in params}

    def test_soft_update_moves_target_by_one_minus_mu(self):
        teacher, student = teacher_and_student()
        loss = GuidedConsistencyDistillationLoss(student, teacher, history_length=C, num_scales=10)
        updater = SoftUpdate(loss, eps=0.9)
        with torch.no_grad():
            for p in loss.parameters():
                p.add_(torch.randn_like(p))
        trainable = [k for k, v in loss.student_network_params.items(True, True) if v.requires_grad]
        assert len(trainable) == len(list(loss.parameters()))
        source = loss.student_network_params.clone().detach()
        before = loss.target_student_network_params.clone().detach()
        updater.step()
        after = loss.target_student_network_params
        for key in trainable:
            value = before.get(key)
            expected = value + (1 - 0.9) * (source.get(key) - value)
            torch.testing.assert_close(after.get(key), expected, rtol=1e-6, atol=1e-7)

    def test_zero_start_inputs_follow_the_path_from_zero_below_its_sigma(self):
        """zero_start_sigma s: a chosen window at t <= s is (1 - t / s) x0 + u t z (zero at s, the window at 0,
        between the path and the shell by u ~ U[0, 1]); above s, or unchosen, Algorithm 1's x0 + t z."""
        teacher, student = teacher_and_student()
        x0 = torch.randn(400, C + H, D)
        t = torch.cat([torch.full((300,), 1.5), torch.full((100,), 4.0)])
        plain = GuidedConsistencyDistillationLoss(student, teacher, history_length=C, num_scales=10)
        zero = GuidedConsistencyDistillationLoss(
            student, teacher, history_length=C, num_scales=10, zero_start_sigma=2.0, zero_start_share=1.0
        )
        torch.manual_seed(3)
        shell = plain._inputs(x0, t)
        torch.manual_seed(3)
        moved = zero._inputs(x0, t)
        torch.manual_seed(3)
        z, u = torch.randn_like(x0), torch.rand(400)
        torch.testing.assert_close(shell, x0 + t[:, None, None] * z)
        expected = (1 - 1.5 / 2.0) * x0[:300] + (u[:300] * 1.5)[:, None, None] * z[:300]
        torch.testing.assert_close(moved[:300], expected)
        torch.testing.assert_close(moved[300:], shell[300:])  # above s: the shell
        torch.manual_seed(5)
        at_s = zero._inputs(x0[:50], torch.full((50,), 2.0))  # at s itself: u s z, no x0 left
        torch.manual_seed(5)
        z, u = torch.randn_like(x0[:50]), torch.rand(50)
        torch.testing.assert_close(at_s, (2.0 * u)[:, None, None] * z)
        half = GuidedConsistencyDistillationLoss(
            student, teacher, history_length=C, num_scales=10, zero_start_sigma=2.0, zero_start_share=0.5
        )
        torch.manual_seed(4)
        mixed = half._inputs(x0[:300], t[:300])
        torch.manual_seed(4)
        z = torch.randn_like(x0[:300])
        on_shell = torch.isclose(mixed, x0[:300] + 1.5 * z).all(dim=(-2, -1)).float().mean().item()
        assert 0.35 < on_shell < 0.65  # about half of the windows kept on the shell
        for bad in ({"zero_start_sigma": 0.0}, {"zero_start_sigma": 1.0, "zero_start_share": 1.5}):
            with pytest.raises(ValueError, match="zero_start"):
                GuidedConsistencyDistillationLoss(student, teacher, history_length=C, **bad)

    def test_zero_start_ode_term_pulls_the_start_to_the_teachers_plan(self):
        """zero_start_ode_steps K: with a constant denoiser c the ODE from zero at s is the line (1 - t/s) c, which
        Heun follows exactly, so the plan is c on the planned rows; the term is the student's distance to it at
        (zero latent, s) on the first share of the batch, K Heun levels = 2K - 1 teacher calls on those windows."""

        class ConstantTeacher(EDMPrecond):
            def forward(self, x, sigma, return_to_go=None, drop_mask=None):
                calls.append(x.shape[0])
                return self.c.expand_as(x) + 0 * self.dummy

        calls, student_inputs = [], []
        teacher = ConstantTeacher(TemporalUnet(obs_dim=D, dim=8, dim_mults=(1, 2)))
        teacher.c, teacher.dummy = torch.randn(C + H, D), nn.Parameter(torch.zeros(()))
        student = ConsistencyPrecond.from_teacher(EDMPrecond(TemporalUnet(obs_dim=D, dim=8, dim_mults=(1, 2))))
        student.model.register_forward_pre_hook(lambda m, args: student_inputs.append(args[0].detach().clone()))
        td, out, losses = windows(8), {}, {}
        for weight in (1.0, 3.0):
            loss = losses[weight] = GuidedConsistencyDistillationLoss(
                student,
                teacher,
                history_length=C,
                num_scales=10,
                zero_start_sigma=2.0,
                zero_start_ode_steps=4,
                zero_start_ode_share=0.25,
                zero_start_ode_weight=weight,
                reduction="none",
            )
            calls.clear()
            out[weight] = loss(td)
        assert set(out[1.0].keys()) >= {"loss_consistency", "loss_zero_start", "zero_start_rmse"}
        assert calls == [4] * 7 + [16, 16]  # 2K - 1 guided calls on the 2 start windows, then the Heun step
        start = student_inputs[-1]  # the start's student call, after the batch's
        assert start.shape == (2, C + H, D) and bool((start[:, C + 1 :] == 0).all())
        with loss.student_network_params.to_module(loss.student_network):
            x = td["observation"][:2].clone()
            x[:, C + 1 :] = 0
            pred = loss.student_network(
                x, torch.full((2,), 2.0), return_to_go=td["return_to_go"][:2], guidance_scale=torch.zeros(2)
            )
        expected = ((pred - teacher.c)[:, C + 1 :] ** 2).mean(dim=(-2, -1))
        assert out[1.0]["loss_zero_start"].shape == (2,)
        # (the student ignores w only at init: from_teacher starts its w-embedding at zero)
        torch.testing.assert_close(out[1.0]["loss_zero_start"], expected, rtol=1e-4, atol=1e-6)
        torch.testing.assert_close(out[3.0]["loss_zero_start"], 3 * expected, rtol=1e-4, atol=1e-6)
        out[1.0]["loss_zero_start"].sum().backward()
        # the student's parameters (the only ones an optimizer sees; tensordict 0.14's to_module also lists a frozen
        # teacher's top-level parameter, such as ``dummy`` here, among the loss's parameters after a call)
        student_params = list(losses[1.0].student_network_params.parameters())
        assert student_params and all(p.grad is not None for p in student_params)
        with pytest.raises(ValueError, match="zero_start_sigma"):
            GuidedConsistencyDistillationLoss(student, teacher, history_length=C, zero_start_ode_steps=2)
        for bad in ({"zero_start_ode_steps": -1}, {"zero_start_ode_share": 0.0}, {"zero_start_ode_weight": -1.0}):
            with pytest.raises(ValueError, match="zero_start_ode"):
                GuidedConsistencyDistillationLoss(student, teacher, history_length=C, zero_start_sigma=1.0, **bad)

    def test_history_inpainted_in_every_network_call(self):
        teacher, student = teacher_and_student()
        seen = []
        for module in (teacher.model, student.model):
            module.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
        loss = GuidedConsistencyDistillationLoss(student, teacher, history_length=C, num_scales=10)
        td = windows(4)
        loss(td)
        # Teacher Heun (2 batched CFG calls), target, student: 4 calls, each with the c_in-scaled history.
        assert len(seen) == 4
        hist = td["observation"][:, : C + 1]
        for x_in in seen:
            ratio = x_in[:4, : C + 1] / hist  # c_in(t) * history, same per sample
            assert torch.allclose(ratio, ratio[:, :1, :1].expand_as(ratio), rtol=1e-4)

    def test_inference_dtype_autocasts_the_no_grad_calls_only(self):
        teacher, student = teacher_and_student()
        autocast = []  # per network call: (grad enabled, autocast on, its dtype)
        for module in (teacher.model, student.model):
            module.register_forward_pre_hook(
                lambda m, args: autocast.append(
                    (torch.is_grad_enabled(), torch.is_autocast_enabled("cpu"), torch.get_autocast_dtype("cpu"))
                )
            )
        td, out = windows(6), {}
        for dtype in (None, torch.bfloat16):
            loss = GuidedConsistencyDistillationLoss(
                student, teacher, history_length=C, num_scales=10, inference_dtype=dtype, reduction="none"
            )
            autocast.clear()
            torch.manual_seed(5)
            out[dtype] = loss(td)["loss_consistency"]
            # teacher Heun (2 calls) and target under no_grad, then the student's forward with grad
            assert [g for g, _, _ in autocast] == [False, False, False, True]
            assert [on for _, on, _ in autocast] == [dtype is not None] * 3 + [False]
        assert all(d == torch.bfloat16 for _, _, d in autocast[:3])
        assert out[torch.bfloat16].dtype == torch.float32
        out[torch.bfloat16].sum().backward()
        assert all(p.grad is not None and p.grad.dtype == torch.float32 for p in loss.parameters())
        # the same draws: bf16 changes the target by its rounding only
        torch.testing.assert_close(out[torch.bfloat16], out[None], rtol=0.1, atol=1e-3)
        with pytest.raises(TypeError, match="inference_dtype"):
            GuidedConsistencyDistillationLoss(student, teacher, history_length=C, inference_dtype="bf16")
        # without inference_dtype, a caller's autocast (train.amp) still covers every call
        loss = GuidedConsistencyDistillationLoss(student, teacher, history_length=C, num_scales=10)
        autocast.clear()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss(td)
        assert [on for _, on, _ in autocast] == [True] * 4

    def test_euler_solver_and_reduction_none_and_nested_keys(self):
        teacher, student = teacher_and_student()
        loss = GuidedConsistencyDistillationLoss(
            student, teacher, history_length=C, solver="euler", distance="pseudo_huber", reduction="none", num_scales=10
        )
        loss.set_keys(observation=("data", "observation"), return_to_go=("data", "return_to_go"), mask=("data", "mask"))
        out = loss(windows(5, nested=True))
        assert out["loss_consistency"].shape == (5,) and bool((out["loss_consistency"] >= 0).all())

    def test_inverse_step_weighting_divides_by_the_step(self):
        teacher, student = teacher_and_student()
        td = windows(6)
        out = {}
        for weighting in ("uniform", "inverse_step"):
            loss = GuidedConsistencyDistillationLoss(
                student, teacher, history_length=C, num_scales=10, weighting=weighting, reduction="none"
            )
            torch.manual_seed(3)
            out[weighting] = loss(td)["loss_consistency"]
        torch.manual_seed(3)
        n = torch.randint(0, 9, (6,))  # the loss's first draw: the grid index of each sample
        step = loss.sigmas[n + 1] - loss.sigmas[n]
        torch.testing.assert_close(out["inverse_step"], out["uniform"] / step.float())

    def test_bad_arguments(self):
        teacher, student = teacher_and_student()
        with pytest.raises(ValueError, match="weighting"):
            GuidedConsistencyDistillationLoss(student, teacher, history_length=C, weighting="snr")
        with pytest.raises(ValueError, match="solver"):
            GuidedConsistencyDistillationLoss(student, teacher, history_length=C, solver="rk4")
        with pytest.raises(ValueError, match="guidance_scale_min"):
            GuidedConsistencyDistillationLoss(
                student, teacher, history_length=C, guidance_scale_min=2, guidance_scale_max=1
            )
        loss = GuidedConsistencyDistillationLoss(student, teacher, history_length=C)
        with pytest.raises(KeyError, match="observation"):
            loss(windows().exclude("observation"))

    def test_loss_falls(self):
        torch.manual_seed(0)
        teacher, student = teacher_and_student()
        loss = GuidedConsistencyDistillationLoss(student, teacher, history_length=C, num_scales=10)
        updater = SoftUpdate(loss, eps=0.95)
        opt = torch.optim.Adam(loss.parameters(), lr=1e-3)
        td = windows(32)

        def evaluate():
            torch.manual_seed(7)
            return sum(loss(td)["loss_consistency"].item() for _ in range(10))

        before = evaluate()
        for _ in range(200):
            opt.zero_grad()
            loss(td)["loss_consistency"].backward()
            opt.step()
            updater.step()
        assert evaluate() < 0.75 * before


@pytest.mark.parametrize("make_loss", ["edm", "consistency"])
def test_goal_conditioned_last_row_is_known(make_loss):
    teacher, student = teacher_and_student()
    seen = []
    for module in (teacher.model, student.model):
        module.register_forward_pre_hook(lambda m, args: seen.append(args[0].detach().clone()))
    if make_loss == "edm":
        loss = EDMLoss(teacher, history_length=C, goal_conditioned=True)
    else:
        loss = GuidedConsistencyDistillationLoss(
            student, teacher, history_length=C, goal_conditioned=True, num_scales=10
        )
    td = windows(4)
    loss(td)
    last = td["observation"][:, -1]
    for x_in in seen:
        ratio = x_in[:4, -1] / last  # c_in(t) * last state
        assert torch.allclose(ratio, ratio[:, :1].expand_as(ratio), rtol=1e-4)
    # and the last row carries no loss: an oracle exact everywhere else scores zero
    rows = torch.zeros(4, C + H, dtype=torch.bool)
    rows[:, : C + 1] = True
    rows[:, -1] = True
    assert (
        EDMLoss(OracleDenoiser(td["observation"], rows), history_length=C, goal_conditioned=True)(td)["loss_edm"].item()
        == 0
    )


class TestValidateArgs:
    """The value checks (NaN / inf, a device sync) behind ``validate_args``; shape checks always run."""

    def losses(self, **kwargs):
        teacher, student = teacher_and_student()
        return {
            "edm": EDMLoss(teacher, history_length=C, **kwargs),
            "consistency": GuidedConsistencyDistillationLoss(student, teacher, history_length=C, **kwargs),
        }

    @pytest.mark.parametrize("name", ["edm", "consistency"])
    def test_off_skips_value_checks_and_keeps_the_loss(self, name):
        checked, unchecked = self.losses()[name], self.losses(validate_args=False)[name]
        assert checked.validate_args and not unchecked.validate_args
        unchecked.load_state_dict(checked.state_dict())
        td = windows()
        torch.manual_seed(0)
        a = checked(td.clone())
        torch.manual_seed(0)
        b = unchecked(td.clone())
        key = "loss_edm" if name == "edm" else "loss_consistency"
        torch.testing.assert_close(a[key], b[key])
        bad = windows()
        bad["observation"][0, 3, 1] = float("nan")
        with pytest.raises(ValueError, match="observation"):
            checked(bad)
        assert not torch.isfinite(unchecked(bad)[key])  # not checked: the NaN goes through
        with pytest.raises(ValueError, match="observation"):  # shapes are always checked
            unchecked(td.set("observation", torch.randn(8, C + H, D + 1)))

    def test_inverse_dynamics_and_class_default(self):
        h = InverseDynamics(obs_dim=4, action_dim=2)
        td = TestInverseDynamicsLoss().transitions()
        td["action"][0, 0] = float("inf")
        with pytest.raises(ValueError, match="action"):
            InverseDynamicsLoss(h)(td)
        try:
            InverseDynamicsLoss.set_default_validate_args(False)
            assert not InverseDynamicsLoss(h).validate_args
            assert InverseDynamicsLoss(h, validate_args=True).validate_args
            assert EDMLoss(teacher_and_student()[0], history_length=C).validate_args  # another class: unchanged
            InverseDynamicsLoss(h)(td)  # no error
        finally:
            InverseDynamicsLoss.set_default_validate_args(True)


class TestNextStateWeight:
    """``next_state_weight``: the row mean puts weight w on row C + 1 (the next state) and 1 on the other planned rows,
    normalised by the weights' sum."""

    planned = H - 1  # rows C+1 .. C+H-1

    def test_edm_loss_closed_form(self):
        td = windows()
        x0 = td["observation"]
        rows = torch.zeros(8, C + H, dtype=torch.bool)
        rows[:, C + 1] = True  # an error on the next-state row only
        losses = {}
        for w in (1.0, 10.0):
            torch.manual_seed(0)
            losses[w] = EDMLoss(OracleDenoiser(x0, rows), history_length=C, next_state_weight=w, reduction="none")(td)[
                "loss_edm"
            ]
        # weighted mean of one erroneous row: w e / (w + P - 1) against e / P
        ratio = 10.0 * self.planned / (10.0 + self.planned - 1)
        torch.testing.assert_close(losses[10.0], losses[1.0] * ratio)

    def test_consistency_loss_is_the_weighted_row_mean(self):
        teacher, student = teacher_and_student()
        td = windows(6)
        out = {}
        for w in (1.0, 2.0, 5.0):
            loss = GuidedConsistencyDistillationLoss(
                student, teacher, history_length=C, num_scales=10, next_state_weight=w, reduction="none"
            )
            torch.manual_seed(3)
            out[w] = loss(td)["loss_consistency"].double()
        # L_w = (S + (w - 1) r) / (w + P - 1) with S = P L_1 the sum of the row means and r the next-state row's
        P = self.planned
        S = P * out[1.0]
        r = out[2.0] * (P + 1) - S  # from w = 2
        torch.testing.assert_close(out[5.0], (S + 4 * r) / (P + 4))
        assert not torch.allclose(out[5.0], out[1.0])

    def test_bad_weight(self):
        teacher, student = teacher_and_student()
        with pytest.raises(ValueError, match="next_state_weight"):
            EDMLoss(teacher, history_length=C, next_state_weight=0.0)
        with pytest.raises(ValueError, match="next_state_weight"):
            GuidedConsistencyDistillationLoss(student, teacher, history_length=C, next_state_weight=-1.0)
