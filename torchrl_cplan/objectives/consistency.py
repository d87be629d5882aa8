"""GuidedConsistencyDistillationLoss: one-stage guided consistency distillation (the paper's Algorithm 1)."""

from __future__ import annotations

import contextlib

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from torchrl.objectives import LossModule

from torchrl_cplan._utils import ValidateArgs, append_dims, check_finite
from torchrl_cplan.modules.edm import ConsistencyPrecond, EDMPrecond, karras_sigmas
from torchrl_cplan.modules.sampling import HeunPlanSampler, guided_denoise, heun_step
from torchrl_cplan.objectives._inputs import (
    check_next_state_weight,
    masked_mean,
    next_state_row_weights,
    read_windows,
    write_known,
)
from torchrl_cplan.objectives.edm import EDMLoss


class GuidedConsistencyDistillationLoss(ValidateArgs, LossModule):
    """Distils a guided EDM teacher into a consistency student that takes the guidance scale w as input.

    Algorithm 1: ``n ~ U{1, ..., N-1}``, ``w ~ U[w_min, w_max]``, ``x_{t_{n+1}} = x0 + t_{n+1} z``; one teacher ODE
    step from ``t_{n+1}`` to ``t_n`` with the guided derivative ``(x - D_w(x)) / t``,
    ``D_w = (w + 1) D(x, c) - w D(x, null)`` (Heun by default, Euler as an option); the loss is
    ``d(f_theta(x_{t_{n+1}}, w, c, t_{n+1}), f_theta-(x_hat_{t_n}, w, c, t_n))`` over the planned, valid rows,
    with the history (rows ``0..C``) written into every network input. The target parameters ``theta-`` come
    from ``convert_to_functional(..., create_target_params=True)``; update them with
    ``torchrl.objectives.SoftUpdate(loss, eps=mu)``. The teacher's parameters are buffers: frozen, outside
    every optimizer built from ``loss.parameters()``.

    Args:
        student: a :class:`ConsistencyPrecond` (e.g. ``ConsistencyPrecond.from_teacher(teacher)``).
        teacher: the trained :class:`EDMPrecond`.
        history_length: C.
        num_scales: N, the size of the Karras grid of eq. 2.
        guidance_scale_min, guidance_scale_max: w's range (paper: 0 and 1).
        solver: ``"heun"`` or ``"euler"``, the teacher ODE step.
        distance: ``"l2"`` (squared L2, the paper's) or ``"pseudo_huber"`` (Song & Dhariwal 2023).
        huber_c: the pseudo-Huber constant, on the per-element RMS scale.
        weighting: ``"uniform"`` (lambda = 1, the paper's and Song et al. 2023's CD) or ``"inverse_step"``
            (lambda(t_n) = 1 / (t_{n+1} - t_n), Song & Dhariwal 2023), the per-sample loss weight.
        goal_conditioned: the last row is known too (see :class:`~torchrl_cplan.objectives.EDMLoss`).
        next_state_weight: the weight of the next-state row ``C + 1`` (the one the inverse dynamics reads) in the
            row mean of the distance; 1 (the default, the paper's) is the plain mean, the authors' code uses 10.
        zero_start_sigma: ``s``, the first time of a deterministic plan (the planner at ``temperature=0`` starts
            from the zero latent there), or ``None`` (the default, Algorithm 1 as written). Where it is set, a share
            ``zero_start_share`` of the windows whose ``t_{n+1} <= s`` is drawn where such a plan travels instead of
            on Algorithm 1's noisy shell: ``x_{t_{n+1}} = (1 - t_{n+1} / s) x0 + u t_{n+1} z``, ``u ~ U[0, 1]``, the
            straight path from zero at ``s`` to the window (the teacher's ODE path when its denoiser is constant),
            widened towards the shell. The teacher step and the target are taken from there as from any input.
        zero_start_share: that share, in ``[0, 1]``.
        zero_start_ode_steps: K > 0 adds a direct term at the plan's own first input (needs ``zero_start_sigma``):
            for the first ``zero_start_ode_share`` of the batch, the student's output from the zero latent at ``s``
            (history written in) is pulled to the teacher's guided plan from there, K Heun levels from ``s`` down
            (:class:`~torchrl_cplan.modules.sampling.HeunPlanSampler`, the Decision Diffuser planner's sampler, at
            ``temperature=0``, ``sigma_max=s``), in the same distance and row weights, times
            ``zero_start_ode_weight``. Output ``loss_zero_start`` beside ``loss_consistency``. 0 (the default): off.
        zero_start_ode_share: the share of the batch that term takes (at least one window), in ``(0, 1]``.
        zero_start_ode_weight: its weight.
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.
        inference_dtype: run the no-grad half of the step (the teacher's ODE step and the target network) under
            ``torch.autocast`` in this dtype (e.g. ``torch.bfloat16``), their outputs cast back to the data's
            dtype; the student's forward and backward stay as the caller runs them. ``None`` (the default): no
            autocast of its own.
        validate_args: check that the inputs and the loss are finite (a device sync per call); ``None``: the
            class default (on, see :class:`~torchrl_cplan._utils.ValidateArgs`). Shapes are always checked.

    Input keys are those of :class:`~torchrl_cplan.objectives.EDMLoss`. Output: ``loss_consistency`` and the
    metrics ``consistency_rmse`` and ``guidance_scale_mean``.
    """

    _loss_mask_key = None
    student_network: ConsistencyPrecond
    student_network_params: TensorDictParams
    target_student_network_params: TensorDictParams
    teacher_network: EDMPrecond
    teacher_network_params: TensorDictParams

    _AcceptedKeys = EDMLoss._AcceptedKeys  # the same window keys as the teacher's loss

    default_keys = _AcceptedKeys

    def __init__(
        self,
        student: ConsistencyPrecond,
        teacher: EDMPrecond,
        *,
        history_length: int,
        num_scales: int = 40,
        guidance_scale_min: float = 0.0,
        guidance_scale_max: float = 1.0,
        solver: str = "heun",
        distance: str = "l2",
        huber_c: float = 0.00054,
        weighting: str = "uniform",
        goal_conditioned: bool = False,
        next_state_weight: float = 1.0,
        zero_start_sigma: float | None = None,
        zero_start_share: float = 0.0,
        zero_start_ode_steps: int = 0,
        zero_start_ode_share: float = 0.25,
        zero_start_ode_weight: float = 1.0,
        reduction: str = "mean",
        inference_dtype: torch.dtype | None = None,
        validate_args: bool | None = None,
    ):
        super().__init__()
        self._init_validate_args(validate_args)
        self.next_state_weight = check_next_state_weight(next_state_weight)
        if solver not in ("heun", "euler"):
            raise ValueError(f"solver must be 'heun' or 'euler', found {solver!r}.")
        if distance not in ("l2", "pseudo_huber"):
            raise ValueError(f"distance must be 'l2' or 'pseudo_huber', found {distance!r}.")
        if weighting not in ("uniform", "inverse_step"):
            raise ValueError(f"weighting must be 'uniform' or 'inverse_step', found {weighting!r}.")
        if not guidance_scale_min <= guidance_scale_max:
            raise ValueError(
                f"Need guidance_scale_min <= guidance_scale_max, found {guidance_scale_min}, {guidance_scale_max}."
            )
        if zero_start_sigma is not None and not zero_start_sigma > 0:
            raise ValueError(f"zero_start_sigma must be positive or None, found {zero_start_sigma}.")
        if not 0.0 <= zero_start_share <= 1.0:
            raise ValueError(f"zero_start_share must be in [0, 1], found {zero_start_share}.")
        if int(zero_start_ode_steps) != zero_start_ode_steps or zero_start_ode_steps < 0:
            raise ValueError(f"zero_start_ode_steps must be a non-negative integer, found {zero_start_ode_steps}.")
        if zero_start_ode_steps > 0 and zero_start_sigma is None:
            raise ValueError("zero_start_ode_steps > 0 needs zero_start_sigma (the plan's first time s).")
        if not 0.0 < zero_start_ode_share <= 1.0 or not zero_start_ode_weight >= 0:
            raise ValueError(
                f"Need 0 < zero_start_ode_share <= 1 and zero_start_ode_weight >= 0, found "
                f"{zero_start_ode_share} and {zero_start_ode_weight}."
            )
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', found {reduction!r}.")
        if student.obs_dim != teacher.obs_dim:
            raise ValueError(f"student and teacher obs_dim differ: {student.obs_dim} vs {teacher.obs_dim}.")
        self.history_length = int(history_length)
        self.num_scales = int(num_scales)
        self.guidance_scale_min, self.guidance_scale_max = float(guidance_scale_min), float(guidance_scale_max)
        self.solver, self.distance, self.huber_c = solver, distance, float(huber_c)
        self.weighting = weighting
        self.goal_conditioned = bool(goal_conditioned)
        self.reduction = reduction
        self.zero_start_sigma = None if zero_start_sigma is None else float(zero_start_sigma)
        self.zero_start_share = float(zero_start_share)
        self.zero_start_ode_steps = int(zero_start_ode_steps)
        self.zero_start_sampler = (
            HeunPlanSampler(self.zero_start_ode_steps, teacher.sigma_min, self.zero_start_sigma, temperature=0.0)
            if self.zero_start_ode_steps > 0
            else None
        )
        self.zero_start_ode_share = float(zero_start_ode_share)
        self.zero_start_ode_weight = float(zero_start_ode_weight)
        if inference_dtype is not None and not isinstance(inference_dtype, torch.dtype):
            raise TypeError(f"inference_dtype must be a torch.dtype or None, found {inference_dtype!r}.")
        self.inference_dtype = inference_dtype
        self.register_buffer("sigmas", karras_sigmas(num_scales, teacher.sigma_min, teacher.sigma_max))

        self.convert_to_functional(student, "student_network", create_target_params=True)
        # The frozen teacher: parameters stored as buffers, so that no optimizer ever sees them.
        teacher_params = TensorDict.from_module(teacher).detach().clone()
        self.teacher_network_params = TensorDictParams(teacher_params, no_convert=True)
        self.__dict__["teacher_network"] = teacher

    in_keys = EDMLoss.in_keys  # the same window keys as the teacher's loss

    @property
    def out_keys(self) -> list[str]:
        keys = ["loss_consistency", "consistency_rmse", "guidance_scale_mean"]
        return keys + (["loss_zero_start", "zero_start_rmse"] if self.zero_start_ode_steps > 0 else [])

    def _teacher_step(self, x, t_cur, t_next, return_to_go, w, x0):
        """One guided ODE step of the teacher from ``t_cur`` to ``t_next`` (per-sample ``[*B]`` times)."""

        x_next = heun_step(
            lambda y, t: guided_denoise(self.teacher_network, y, t, return_to_go, w),
            x,
            t_cur,
            t_next,
            second_order=self.solver == "heun",
            inpaint=lambda y: self._known(y, x0),
        )
        return self._known(x_next, x0)

    def _inputs(self, x0: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``x_{t}`` for windows ``x0 [*B, L, D]`` at times ``t [*B]``: ``x0 + t z`` (Algorithm 1, line 5), and for a
        share of the windows with ``t <= zero_start_sigma`` the zero-start path ``(1 - t / s) x0 + u t z``."""
        z = torch.randn_like(x0)
        x = x0 + append_dims(t, x0.ndim) * z
        if self.zero_start_sigma is None or self.zero_start_share == 0.0:
            return x
        s = self.zero_start_sigma
        u = torch.rand(t.shape, device=t.device, dtype=t.dtype)
        path = append_dims(1 - t / s, x0.ndim) * x0 + append_dims(u * t, x0.ndim) * z
        chosen = (torch.rand(t.shape, device=t.device) < self.zero_start_share) & (t <= s)
        return torch.where(append_dims(chosen, x0.ndim), path, x)

    def _zero_start_plan(self, x0, return_to_go, w):
        """The teacher's guided plan from the zero latent at ``s`` (history of ``x0`` written in), the start input:
        the Decision Diffuser planner's own sampler at ``temperature=0``."""
        start = self._known(torch.zeros_like(x0), x0)
        with self.teacher_network_params.to_module(self.teacher_network):
            plan = self.zero_start_sampler(
                self.teacher_network,
                torch.zeros_like(x0),  # the unit noise, scaled by the temperature 0
                return_to_go=return_to_go,
                guidance_scale=w,
                inpaint=lambda y: self._known(y, x0),
                validate_args=False,
            )
        return start, plan

    def _distance(self, prediction, target, loss_mask, rows):
        """The per-sample distance and its squared error over the planned, valid rows."""
        mse = masked_mean((prediction - target) ** 2, loss_mask, rows)
        if self.distance == "l2":
            return mse, mse
        return (mse + self.huber_c**2).sqrt() - self.huber_c, mse

    def _known(self, x, x0):
        return write_known(x, x0, self.history_length, self.goal_conditioned)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x0, return_to_go, loss_mask = read_windows(self, tensordict, self.teacher_network.obs_dim)
        batch_shape, device, dtype = x0.shape[:-2], x0.device, x0.dtype
        # Algorithm 1, line 4: n ~ U{1..N-1} (0-based: t_n = sigmas[n], t_{n+1} = sigmas[n + 1]); w ~ U[w_min, w_max].
        n = torch.randint(0, self.num_scales - 1, batch_shape, device=device)
        t_n, t_next = self.sigmas[n].to(dtype), self.sigmas[n + 1].to(dtype)
        w = torch.empty(batch_shape, device=device, dtype=dtype).uniform_(
            self.guidance_scale_min, self.guidance_scale_max
        )
        # Line 5: x_{t_{n+1}} ~ N(x0, t_{n+1}^2 I) (or on a deterministic plan's path), history written in.
        x_next = self._known(self._inputs(x0, t_next), x0)
        # (no context of its own without inference_dtype: autocast(enabled=False) would switch off a caller's autocast)
        inference = (
            contextlib.nullcontext()
            if self.inference_dtype is None
            else torch.autocast(device.type, dtype=self.inference_dtype)
        )
        with torch.no_grad(), inference:
            if self.zero_start_ode_steps > 0:  # the direct term's windows: the first share of the (random) batch
                m = max(1, round(self.zero_start_ode_share * batch_shape.numel()))
                flat = (x0.flatten(0, -3)[:m], return_to_go.flatten(0, -2)[:m], w.flatten()[:m])
                start, plan = self._zero_start_plan(*flat)
                plan = plan.to(dtype)
            # Line 6: the guided teacher ODE step; line 7's target f_theta-(x_hat_{t_n}, w, c, t_n).
            with self.teacher_network_params.to_module(self.teacher_network):
                x_hat = self._teacher_step(x_next, t_next, t_n, return_to_go, w, x0).to(dtype)
            with self.target_student_network_params.to_module(self.student_network):
                target = self.student_network(x_hat, t_n, return_to_go=return_to_go, guidance_scale=w).to(dtype)
        with self.student_network_params.to_module(self.student_network):
            prediction = self.student_network(x_next, t_next, return_to_go=return_to_go, guidance_scale=w)
        rows = next_state_row_weights(x0.shape[-2], self.history_length, self.next_state_weight, x0.device)
        loss, mse = self._distance(prediction, target, loss_mask, rows)
        if self.weighting == "inverse_step":
            loss = loss / (t_next - t_n)
        if self.validate_args:
            check_finite("loss_consistency", loss.detach())
        out = {
            "loss_consistency": self._reduce_loss(loss),
            "consistency_rmse": mse.detach().mean().sqrt(),
            "guidance_scale_mean": w.mean(),
        }
        if self.zero_start_ode_steps > 0:
            s = torch.full(flat[2].shape, self.zero_start_sigma, device=device, dtype=dtype)
            with self.student_network_params.to_module(self.student_network):
                start_prediction = self.student_network(start, s, return_to_go=flat[1], guidance_scale=flat[2])
            start_loss, start_mse = self._distance(start_prediction, plan, loss_mask.flatten(0, -2)[:m], rows)
            if self.validate_args:
                check_finite("loss_zero_start", start_loss.detach())
            out["loss_zero_start"] = self.zero_start_ode_weight * self._reduce_loss(start_loss)
            out["zero_start_rmse"] = start_mse.detach().mean().sqrt()
        return TensorDict(out, batch_size=[])
