"""Ahead-of-time export of a planner: one ``.pt2`` package (``torch.export`` + AOTInductor) that needs torch alone.

:func:`export_planner` (or :meth:`TrajectoryPlanner.export <torchrl_cplan.modules.TrajectoryPlanner.export>`)
traces :class:`PlannerProgram`, the planner's whole computation as a plain module, tensors in and tensors out: the
normaliser, the history re-padding (``step_count``) and inpainting, every sampler step (unrolled: ``N`` is fixed per
planner), the inverse dynamics and the action clamp. A process without ``torchrl_cplan`` runs it in two lines::

    import torch
    policy = torch._inductor.aoti_load_package("planner.pt2")
    action = policy(observation_history, noise)  # [B, (C+1) * obs_dim], [B, K, C+H, obs_dim] float32 -> [B, A]

The noise is an input: ``K = PlannerProgram.noise_draws`` standard normal draws of ``[B, C+H, obs_dim]``, in the
order the eager planner draws them from its generator (the latent first, then one per re-noising step: the
consistency sampler's ``N - 1``, or the Heun sampler's churned steps), so that equal noise gives the eager planner's
actions (:meth:`PlannerProgram.sample_noise` draws them; zeros are ``ExplorationType.DETERMINISTIC``). The target
return and the guidance scale are the planner's, fixed at export. The batch size is fixed at export too. Nothing is
validated inside the artifact (no input check reads values, none syncs): check the inputs before the call. The
package's metadata (``policy.get_metadata()``) lists the shapes and the planner's settings.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import torch
from torch import nn

from torchrl_cplan.modules.sampling import ConsistencyPlanSampler, HeunPlanSampler, guided_denoise, heun_step

if TYPE_CHECKING:
    from torchrl_cplan.modules.planner import TrajectoryPlanner

FORMAT = "torchrl_cplan.planner/1"


class PlannerProgram(nn.Module):
    """A planner's computation as a plain module: ``(observation_history, noise[, step_count][, goal]) -> action``.

    It holds the planner (so its networks, normaliser and action bounds) and runs the planner's own tensor steps
    (``_repad``, ``_goal_row``, inpainting, ``_actions``, ``_clamp``) around the sampler's steps written out for
    explicit noise, with the schedule taken from the planner's sampler (:class:`ConsistencyPlanSampler` or
    :class:`HeunPlanSampler`).

    Args:
        planner: a :class:`~torchrl_cplan.modules.TrajectoryPlanner` with one of the two samplers.
        step_count: take ``step_count [B, 1]`` (int64, keyword) and re-pad the history like the planner does.

    Inputs: ``observation_history [B, (C+1) * obs_dim]`` (CatFrames' layout) or ``[B, C+1, obs_dim]``, ``noise [B,
    K, C+H, obs_dim]``, ``step_count [B, 1]`` (with ``step_count=True``) and ``goal [B, goal_dim]`` (a planner with
    a ``goal_key``). Output: the action ``[B, action_dim]`` (``[B, n, action_dim]`` with ``action_steps = n > 1``),
    and the plan ``[B, H, obs_dim]`` in environment units after it when the planner has ``return_plan``.

    Examples:
        >>> from torchrl_cplan.checkpoint import model_config, build_student, build_inverse_dynamics
        >>> from torchrl_cplan.data import Normalizer
        >>> from torchrl_cplan.modules import TrajectoryPlanner
        >>> cfg = model_config(3, 2, history_length=2, horizon=8, dim=8, dim_mults=(1, 2))
        >>> planner = TrajectoryPlanner.consistency(build_student(cfg), build_inverse_dynamics(cfg),
        ...                                         Normalizer.identity(3), num_steps=2, history_length=2, horizon=8)
        >>> program = PlannerProgram(planner)
        >>> program.noise_draws, program.noise_shape
        (2, (2, 10, 3))
        >>> program(torch.randn(4, 9), program.sample_noise(4)).shape
        torch.Size([4, 2])
    """

    def __init__(self, planner: "TrajectoryPlanner", *, step_count: bool = False):
        super().__init__()
        sampler = planner.sampler
        self.planner = planner
        self.with_step_count = bool(step_count)
        self.with_goal = planner.goal_key is not None
        if isinstance(sampler, ConsistencyPlanSampler):
            self.kind = "cp"
            self._times = [float(t) for t in sampler.times]
            self._eps = float(sampler.sigma_min)
            self.noise_draws = len(self._times)
        elif isinstance(sampler, HeunPlanSampler):
            self.kind = "dd"
            self._steps = _heun_schedule(sampler)
            self._sigma_max = float(sampler.sigmas[0])
            self.noise_draws = 1 + sum(scale is not None for _, _, scale in self._steps)
        else:
            raise TypeError(
                f"Only planners with a ConsistencyPlanSampler or a HeunPlanSampler can be exported, found {sampler!r}."
            )
        self._tau = float(sampler.temperature)

    @property
    def noise_shape(self) -> tuple[int, int, int]:
        """``(K, C + H, obs_dim)``: the noise input's shape after the batch dimension."""
        p = self.planner
        return self.noise_draws, p.history_length + p.horizon, p.obs_dim

    def sample_noise(
        self, batch: int, generator: torch.Generator | None = None, *, deterministic: bool = False
    ) -> torch.Tensor:
        """``[batch, K, C+H, obs_dim]`` standard normal noise, drawn as the eager planner draws it from a generator
        seeded alike (``generator``, e.g. ``torch.Generator().manual_seed(seed)`` for a planner with ``seed=seed``);
        zeros with ``deterministic`` (the planner under ``ExplorationType.DETERMINISTIC``)."""
        k, length, dim = self.noise_shape
        device = self.planner.device
        if deterministic:
            return torch.zeros(batch, k, length, dim, device=device)
        draws = [torch.randn((batch, length, dim), generator=generator, device=device) for _ in range(k)]
        return torch.stack(draws, dim=1)

    def example_inputs(self, batch: int) -> tuple[tuple[torch.Tensor, ...], dict[str, torch.Tensor]]:
        """``(args, kwargs)`` of the right shapes for ``batch`` (what the export traces)."""
        p = self.planner
        device = p.device
        args = (torch.randn(batch, (p.history_length + 1) * p.obs_dim, device=device), self.sample_noise(batch))
        kwargs = {}
        if self.with_step_count:
            kwargs["step_count"] = torch.full((batch, 1), p.history_length + 1, dtype=torch.long, device=device)
        if self.with_goal:
            size = len(p.goal_dims) if p.goal_dims is not None else p.obs_dim
            kwargs["goal"] = torch.zeros(batch, size, device=device)
        return args, kwargs

    def forward(
        self,
        observation_history: torch.Tensor,
        noise: torch.Tensor,
        step_count: torch.Tensor | None = None,
        goal: torch.Tensor | None = None,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        p = self.planner
        C = p.history_length
        history = observation_history.reshape(-1, C + 1, p.obs_dim).to(torch.float32)
        batch = history.shape[0]
        if step_count is not None:
            history = p._repad(history, step_count.reshape(-1).long())
        known = p.normalizer.normalize(history)
        goal_row = None if goal is None else p._goal_row(goal.reshape(batch, -1).to(torch.float32))
        inpaint = p._inpainter(known, goal_row)
        return_to_go = torch.full((batch,), p.target_return, device=history.device)[:, None]
        guidance_scale = torch.full((batch,), p.guidance_scale, device=history.device)
        noise = noise.to(torch.float32)
        if self.kind == "cp":
            plan = self._consistency(noise, return_to_go, guidance_scale, inpaint)
        else:
            plan = self._heun(noise, return_to_go, guidance_scale, inpaint)
        action = p._clamp(p._actions(known[:, -1], plan))
        if p.return_plan:
            return action, p.normalizer.unnormalize(plan[:, C:])
        return action

    @staticmethod
    def _level(t: float, x: torch.Tensor) -> torch.Tensor:
        return torch.full(x.shape[:-2], t, dtype=x.dtype, device=x.device)

    def _consistency(self, noise, return_to_go, guidance_scale, inpaint: Callable) -> torch.Tensor:
        """:func:`~torchrl_cplan.modules.sampling.consistency_sampler` with the re-noising ``z`` from ``noise``."""
        f = self.planner.denoiser
        kwargs = {"return_to_go": return_to_go, "guidance_scale": guidance_scale}
        times, eps = self._times, self._eps
        x = self._tau * times[0] * noise[:, 0]
        x = f(inpaint(x), self._level(times[0], x), **kwargs)
        for i, t in enumerate(times[1:], start=1):
            x = x + self._tau * math.sqrt(t**2 - eps**2) * noise[:, i]
            x = f(inpaint(x), self._level(t, x), **kwargs)
        return inpaint(x)

    def _heun(self, noise, return_to_go, guidance_scale, inpaint: Callable) -> torch.Tensor:
        """:func:`~torchrl_cplan.modules.sampling.heun_sampler` with the churn noise from ``noise``."""
        denoiser = self.planner.denoiser

        def denoise(y: torch.Tensor, sigma: float) -> torch.Tensor:
            return guided_denoise(denoiser, y, self._level(sigma, y), return_to_go, guidance_scale)

        x, k = self._tau * self._sigma_max * noise[:, 0], 1
        for t_hat, t_next, scale in self._steps:
            if scale is not None:
                x = x + scale * noise[:, k]
                k += 1
            x = heun_step(denoise, x, t_hat, t_next, second_order=t_next > 0, inpaint=inpaint)
        return inpaint(x)

    def metadata(self, batch: int) -> dict[str, str]:
        """What a loader needs to know, as the package's string metadata."""
        p = self.planner
        inputs = [
            f"observation_history [{batch}, {(p.history_length + 1) * p.obs_dim}] float32",
            f"noise [{batch}, {', '.join(map(str, self.noise_shape))}] float32",
        ]
        if self.with_step_count:
            inputs.append(f"step_count [{batch}, 1] int64 (keyword)")
        if self.with_goal:
            inputs.append(f"goal [{batch}, goal_dim] float32 (keyword)")
        action = [batch, p.action_dim] if p.action_steps == 1 else [batch, p.action_steps, p.action_dim]
        outputs = [f"action {action}"] + ([f"plan [{batch}, {p.horizon}, {p.obs_dim}]"] if p.return_plan else [])
        values: dict[str, Any] = {
            "format": FORMAT,
            "method": self.kind,
            "num_steps": p.sampler.num_steps,
            "network_calls": p.network_calls,
            "noise_draws": self.noise_draws,
            "batch_size": batch,
            "obs_dim": p.obs_dim,
            "action_dim": p.action_dim,
            "history_length": p.history_length,
            "horizon": p.horizon,
            "action_steps": p.action_steps,
            "target_return": p.target_return,
            "guidance_scale": p.guidance_scale,
            "inputs": "; ".join(inputs),
            "outputs": "; ".join(outputs),
        }
        return {key: value if isinstance(value, str) else json.dumps(value) for key, value in values.items()}


def _heun_schedule(sampler: HeunPlanSampler) -> list[tuple[float, float, float | None]]:
    """``(t_hat, t_next, churn noise scale or None)`` per step, as :func:`heun_sampler` computes them from the
    sampler's :attr:`~HeunPlanSampler.sampled_churn`."""
    levels = [float(s) for s in sampler.sigmas] + [0.0]
    churn = sampler.sampled_churn
    num_steps = len(levels) - 1
    steps = []
    for t_cur, t_next in zip(levels[:-1], levels[1:]):
        in_range = churn["S_min"] <= t_cur <= churn["S_max"]
        gamma = min(churn["S_churn"] / num_steps, math.sqrt(2) - 1) if in_range else 0.0
        t_hat = t_cur * (1 + gamma)
        scale = math.sqrt(t_hat**2 - t_cur**2) * churn["S_noise"] if gamma > 0 else None
        steps.append((t_hat, t_next, scale))
    return steps


def export_planner(
    planner: "TrajectoryPlanner",
    path: str | Path,
    batch_size: int = 1,
    *,
    step_count: bool = False,
    inductor_configs: dict[str, Any] | None = None,
) -> Path:
    """Writes ``planner`` as one AOTInductor package at ``path`` (a ``.pt2`` file) for ``batch_size`` histories.

    ``torch.export.export`` traces :class:`PlannerProgram` (in eval mode, without gradients; the modules' training
    flags are restored after), then ``torch._inductor.aoti_compile_and_package`` compiles it for the planner's
    device. ``step_count``: the package takes ``step_count [B, 1]`` as a keyword input (re-padding the history).
    ``inductor_configs``: passed to AOTInductor (the package's metadata goes in ``"aot_inductor.metadata"``).
    Returns the path. Load it anywhere with ``torch._inductor.aoti_load_package(path)`` (see the module docstring).
    """
    path = Path(path)
    if path.suffix != ".pt2":
        raise ValueError(f"The package path must end with .pt2, found {str(path)!r}.")
    if int(batch_size) < 1:
        raise ValueError(f"batch_size must be >= 1, found {batch_size}.")
    program = PlannerProgram(planner, step_count=step_count)
    args, kwargs = program.example_inputs(int(batch_size))
    modes = {module: module.training for module in program.modules()}
    program.eval()
    try:
        with torch.no_grad():
            exported = torch.export.export(program, args, kwargs)
    finally:
        for module, training in modes.items():
            module.training = training
    configs = dict(inductor_configs or {})
    configs.setdefault("aot_inductor.metadata", program.metadata(int(batch_size)))
    path.parent.mkdir(parents=True, exist_ok=True)
    from torch import _inductor  # loaded on first use only

    return Path(_inductor.aoti_compile_and_package(exported, package_path=str(path), inductor_configs=configs))
