"""The two planning samplers as configured callables: the Decision Diffuser baseline and the consistency sampler.

A planner holds one of them and calls ``sampler(denoiser, x_T_unit, return_to_go=..., guidance_scale=...,
inpaint=..., generator=...)`` where ``x_T_unit`` is standard normal noise; the sampler scales it by its first noise
level. Everything else about planning is shared (see :class:`~torchrl_cplan.modules.TrajectoryPlanner`).
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch

from torchrl_cplan.modules.edm import karras_sigmas
from torchrl_cplan.modules.samplers import consistency_sampler, consistency_times, heun_sampler


class HeunPlanSampler:
    """EDM's Heun sampler over ``num_steps`` Karras noise levels with classifier-free guidance (the DD baseline).

    Args:
        num_steps: N; ``N`` levels ``T = t_N > ... > t_1 = eps`` then Euler to 0: ``2N - 1`` guided evaluations
            (each one batched forward over the conditional and unconditional inputs).
        sigma_min, sigma_max, rho: the Karras grid (eq. 2).
        S_churn: EDM's stochastic churn (its Algorithm 2; 0, the default, is the deterministic ODE sampler), drawn
            from the planner's generator. Decision Diffuser itself samples stochastically (DDPM); the paper's
            baseline and ours default to the ODE.
        S_min, S_max, S_noise: the noise-level range where churn applies, and the scale of its noise.
    """

    kind = "dd"

    def __init__(
        self,
        num_steps: int = 20,
        sigma_min: float = 0.002,
        sigma_max: float = 80.0,
        rho: float = 7.0,
        *,
        S_churn: float = 0.0,
        S_min: float = 0.0,
        S_max: float = float("inf"),
        S_noise: float = 1.0,
    ):
        if int(num_steps) != num_steps or num_steps < 1:
            raise ValueError(f"num_steps must be a positive integer, found {num_steps}.")
        if not (S_churn >= 0 and S_noise >= 0 and 0 <= S_min <= S_max):
            raise ValueError(
                f"Need S_churn >= 0, S_noise >= 0 and 0 <= S_min <= S_max, found S_churn={S_churn}, "
                f"S_noise={S_noise}, S_min={S_min}, S_max={S_max}."
            )
        self.num_steps = int(num_steps)
        self.churn = {
            "S_churn": float(S_churn),
            "S_min": float(S_min),
            "S_max": float(S_max),
            "S_noise": float(S_noise),
        }
        if num_steps == 1:
            self.sigmas = [float(sigma_max)]
        else:
            self.sigmas = karras_sigmas(num_steps, sigma_min, sigma_max, rho).flip(0).tolist()

    @property
    def network_calls(self) -> int:
        """Denoiser forward passes per plan."""
        return 2 * self.num_steps - 1

    def __call__(self, denoiser: Callable, noise: torch.Tensor, **kwargs) -> torch.Tensor:
        return heun_sampler(denoiser, self.sigmas[0] * noise, self.sigmas, **self.churn, **kwargs)

    def __repr__(self) -> str:
        churn = f", S_churn={self.churn['S_churn']}" if self.churn["S_churn"] > 0 else ""
        return f"HeunPlanSampler(num_steps={self.num_steps}{churn})"


class ConsistencyPlanSampler:
    """Multistep consistency sampling (Algorithm 2) over ``times`` (default :func:`consistency_times`).

    Args:
        num_steps: N, the number of network evaluations.
        times: an explicit decreasing list of times starting at T (overrides ``num_steps``).
        num_scales, sigma_min, sigma_max, rho: the Karras grid the default times are taken from.
    """

    kind = "cp"

    def __init__(
        self,
        num_steps: int = 2,
        times: Sequence[float] | None = None,
        num_scales: int = 40,
        sigma_min: float = 0.002,
        sigma_max: float = 80.0,
        rho: float = 7.0,
    ):
        if times is None:  # a grid with at least num_steps + 1 points, so that any N has distinct times
            times = consistency_times(num_steps, max(num_scales, num_steps + 1), sigma_min, sigma_max, rho)
        self.times = [float(t) for t in times]
        if not self.times:
            raise ValueError("times must hold at least one time.")
        self.num_steps = len(self.times)
        self.sigma_min = float(sigma_min)

    @property
    def network_calls(self) -> int:
        """Consistency-function forward passes per plan."""
        return self.num_steps

    def __call__(self, model: Callable, noise: torch.Tensor, **kwargs) -> torch.Tensor:
        return consistency_sampler(model, self.times[0] * noise, self.times, sigma_min=self.sigma_min, **kwargs)

    def __repr__(self) -> str:
        return f"ConsistencyPlanSampler(times={[round(t, 4) for t in self.times]})"
