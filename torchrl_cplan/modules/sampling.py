"""Sampling over a denoiser ``D(x, sigma, return_to_go=..., ...) -> x0`` for state sequences ``x: [*B, L, D]``.

The steps (shared by the samplers and the distillation loss):

* :func:`guided_denoise`: classifier-free guidance, one batched forward;
* :func:`to_d`: the probability-flow ODE's derivative ``(x - D(x; sigma)) / sigma`` (EDM eq. 3);
* :func:`heun_step`: one Heun (or Euler) step of that ODE between two noise levels.

The samplers, as functions:

* :func:`heun_sampler`: EDM's 2nd-order sampler (Karras et al. 2022, Algorithm 1/2), the Decision Diffuser baseline.
* :func:`consistency_sampler`: multistep consistency sampling (the paper's Algorithm 2, lines 5 to 10).

Both take the initial sample ``x`` at the first noise level (k-diffusion's convention), any list of noise levels,
an ``inpaint`` hook that writes the known states (the history) into ``x`` before every network call and after the
last step, and a ``torch.Generator`` for all the randomness they draw. Schedules are handled in float64.

And as the configured callables a planner holds (:class:`HeunPlanSampler`, :class:`ConsistencyPlanSampler`):
``sampler(denoiser, x_T_unit, return_to_go=..., guidance_scale=..., inpaint=..., generator=...)`` where
``x_T_unit`` is standard normal noise that the sampler scales by its first noise level.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

from torchrl_cplan._utils import append_dims, check_finite
from torchrl_cplan.modules.edm import karras_sigmas

Inpaint = Callable[[torch.Tensor], torch.Tensor]
Time = float | torch.Tensor  # a noise level: one for the batch, or one per sample ``[*B]``


def inpaint_history(x: torch.Tensor, history: torch.Tensor) -> torch.Tensor:
    """Writes ``history: [*B, K, D]`` into the first ``K`` rows of ``x: [*B, L, D]`` (without modifying ``x``)."""
    k = history.shape[-2]
    if history.shape[:-2] != x.shape[:-2] or history.shape[-1] != x.shape[-1] or k > x.shape[-2]:
        raise ValueError(
            f"history of shape {list(history.shape)} does not fit into x of shape {list(x.shape)} "
            f"(expected [*B, K <= L, D] with the same *B and D)."
        )
    return torch.cat([history.to(x.dtype), x[..., k:, :]], dim=-2)


def guided_denoise(
    denoiser: Callable,
    x: torch.Tensor,
    sigma: float | torch.Tensor,
    return_to_go: torch.Tensor | None = None,
    guidance_scale: float | torch.Tensor | None = None,
) -> torch.Tensor:
    """Classifier-free guidance in the paper's convention: ``(w + 1) D(x, c) - w D(x, null)``.

    The conditional and unconditional evaluations go through ONE batched forward pass. ``guidance_scale`` is a
    float or a ``[*B]`` tensor; ``None`` (or ``return_to_go=None``) evaluates the plain conditional (or
    unconditional) model once.
    """
    if return_to_go is None or guidance_scale is None:
        return denoiser(x, sigma, return_to_go=return_to_go)
    batch_shape = x.shape[:-2]
    sigma = torch.as_tensor(sigma, dtype=x.dtype, device=x.device)
    sigma = sigma.expand(batch_shape) if sigma.ndim == 0 else sigma
    keep = torch.zeros(batch_shape, dtype=torch.bool, device=x.device)
    both = denoiser(
        torch.cat([x, x]),
        torch.cat([sigma, sigma]),
        return_to_go=torch.cat([return_to_go, return_to_go]),
        drop_mask=torch.cat([keep, ~keep]),
    )
    cond, uncond = both.chunk(2)
    w = torch.as_tensor(guidance_scale, dtype=x.dtype, device=x.device)
    if w.ndim:
        w = w.reshape(*w.shape, *(1,) * (x.ndim - w.ndim))
    return cond + w * (cond - uncond)


def _broadcast(t: Time, x: torch.Tensor) -> Time:
    return append_dims(t, x.ndim) if torch.is_tensor(t) else t


def to_d(x: torch.Tensor, sigma: Time, denoised: torch.Tensor) -> torch.Tensor:
    """The probability-flow ODE's derivative ``dx / dsigma = (x - D(x; sigma)) / sigma`` (EDM eq. 3, sigma(t) = t)."""
    return (x - denoised) / _broadcast(sigma, x)


def heun_step(
    denoise: Callable[[torch.Tensor, Time], torch.Tensor],
    x: torch.Tensor,
    t_cur: Time,
    t_next: Time,
    *,
    second_order: bool = True,
    inpaint: Inpaint | None = None,
) -> torch.Tensor:
    """One step of the ODE from ``t_cur`` to ``t_next``: Euler, then Heun's correction (EDM Algorithm 1, 5-8).

    ``denoise(x, t) -> D(x; t)``; the times are floats or per-sample ``[*B]`` tensors. ``inpaint`` writes the known
    states into every denoiser input (the returned ``x_next`` is not inpainted). ``second_order=False`` is the
    Euler step (EDM's last step, to ``t_next = 0``). ``2`` (Heun) or ``1`` (Euler) calls of ``denoise``.
    """
    inpaint = inpaint if inpaint is not None else (lambda y: y)
    x = inpaint(x)
    d = to_d(x, t_cur, denoise(x, t_cur))
    dt = _broadcast(t_next - t_cur, x)
    x_next = x + dt * d
    if not second_order:
        return x_next
    x_next = inpaint(x_next)
    d_next = to_d(x_next, t_next, denoise(x_next, t_next))
    return x + dt * (d + d_next) / 2


def _full_sigma(sigma: float, x: torch.Tensor) -> torch.Tensor:
    """A per-sample noise level ``[*B]`` (a tensor, so that a compiled denoiser does not specialise on floats)."""
    return torch.full(x.shape[:-2], sigma, dtype=x.dtype, device=x.device)


def _as_levels(sigmas: Sequence[float] | torch.Tensor, name: str) -> list[float]:
    levels = [float(s) for s in (sigmas.detach().flatten().tolist() if torch.is_tensor(sigmas) else sigmas)]
    if not levels:
        raise ValueError(f"{name} must hold at least one noise level.")
    if any(not math.isfinite(s) or s <= 0 for s in levels):
        raise ValueError(f"{name} must be finite and strictly positive, found {levels}.")
    if any(a <= b for a, b in zip(levels[:-1], levels[1:])):
        raise ValueError(f"{name} must be strictly decreasing (from the largest noise level), found {levels}.")
    return levels


def _check_temperature(temperature: float) -> float:
    if not (math.isfinite(temperature) and temperature >= 0):
        raise ValueError(f"temperature must be finite and >= 0, found {temperature}.")
    return float(temperature)


def _noise_like(x: torch.Tensor, generator: torch.Generator | None, deterministic: bool) -> torch.Tensor:
    """Standard normal noise of ``x``'s shape from ``generator``, or zeros when ``deterministic``."""
    if deterministic:
        return torch.zeros_like(x)
    return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)


def heun_sampler(
    denoiser: Callable,
    x: torch.Tensor,
    sigmas: Sequence[float] | torch.Tensor,
    *,
    return_to_go: torch.Tensor | None = None,
    guidance_scale: float | torch.Tensor | None = None,
    inpaint: Inpaint | None = None,
    generator: torch.Generator | None = None,
    deterministic: bool = False,
    S_churn: float = 0.0,
    S_min: float = 0.0,
    S_max: float = float("inf"),
    S_noise: float = 1.0,
    validate_args: bool = True,
) -> torch.Tensor:
    """EDM's Heun sampler from ``sigmas[0]`` to 0 (Euler on the last step, to sigma = 0).

    With ``S_churn = 0`` (default) it is EDM's deterministic Algorithm 1; ``S_churn > 0`` adds EDM's stochastic
    churn (Algorithm 2), drawn from ``generator``. ``len(sigmas)`` steps take ``2 len(sigmas) - 1`` (guided)
    denoiser evaluations.

    Args:
        denoiser: ``D(x, sigma, return_to_go=..., drop_mask=...)``, e.g. an :class:`EDMPrecond`.
        x: ``[*B, L, D]``, the initial sample at noise level ``sigmas[0]`` (e.g. ``sigmas[0] * randn``).
        sigmas: decreasing positive noise levels ``t_N > ... > t_1``.
        return_to_go: ``[*B, 1]`` condition, or ``None`` for the unconditional model.
        guidance_scale: the CFG scale w (float or ``[*B]``), see :func:`guided_denoise`.
        inpaint: ``x -> x`` writing the known states, applied before every call and after the last step.
        generator: source of the churn noise.
        deterministic: churn adds zero noise (TorchRL's ``DETERMINISTIC`` interaction type).
        validate_args: check that ``x`` is finite (a device sync).

    Returns:
        The sample ``x_0: [*B, L, D]``.

    Examples:
        >>> D = lambda x, sigma, **kw: x * 0.25 / (sigma[:, None, None] ** 2 + 0.25)  # exact for N(0, 0.25 I)
        >>> heun_sampler(D, 80 * torch.randn(2, 8, 3), karras_sigmas(18).flip(0)).shape
        torch.Size([2, 8, 3])
    """
    if validate_args:
        check_finite("x", x)
    levels = _as_levels(sigmas, "sigmas") + [0.0]
    inpaint = inpaint if inpaint is not None else (lambda y: y)

    def denoise(y: torch.Tensor, sigma: float) -> torch.Tensor:
        return guided_denoise(denoiser, y, _full_sigma(sigma, y), return_to_go, guidance_scale)

    num_steps = len(levels) - 1
    for t_cur, t_next in zip(levels[:-1], levels[1:]):
        # EDM Algorithm 2, lines 4-6: optional churn (raise the noise level from t_cur to t_hat).
        gamma = min(S_churn / num_steps, math.sqrt(2) - 1) if S_min <= t_cur <= S_max else 0.0
        t_hat = t_cur * (1 + gamma)
        if gamma > 0:
            x = x + math.sqrt(t_hat**2 - t_cur**2) * S_noise * _noise_like(x, generator, deterministic)
        # Lines 7-11: Euler, then the 2nd-order correction unless the next level is 0.
        x = heun_step(denoise, x, t_hat, t_next, second_order=t_next > 0, inpaint=inpaint)
    return inpaint(x)


def consistency_sampler(
    model: Callable,
    x: torch.Tensor,
    times: Sequence[float] | torch.Tensor,
    *,
    return_to_go: torch.Tensor | None = None,
    guidance_scale: float | torch.Tensor | None = None,
    inpaint: Inpaint | None = None,
    generator: torch.Generator | None = None,
    deterministic: bool = False,
    sigma_min: float | None = None,
    temperature: float = 1.0,
    validate_args: bool = True,
) -> torch.Tensor:
    """Multistep consistency sampling (the paper's Algorithm 2, lines 5 to 10; Song et al. 2023, Algorithm 1).

    ``x <- f(x_T, T)``; then for each later time ``t_n``: ``x <- f(x + sqrt(t_n^2 - eps^2) z, t_n)``. ``len(times)``
    network evaluations in all.

    Args:
        model: the consistency function ``f(x, t, return_to_go=..., guidance_scale=...)``, e.g. a
            :class:`ConsistencyPrecond`; the guidance scale is its input (no CFG double pass).
        x: ``[*B, L, D]``, the initial sample at time ``times[0]`` (``T * randn``).
        times: decreasing positive times ``T = t_N > ... > t_1 > eps``.
        return_to_go: ``[*B, 1]`` condition.
        guidance_scale: w, a float or ``[*B]``.
        inpaint: ``x -> x`` writing the known states before every network call and after the last step.
        generator: source of the re-noising ``z``.
        deterministic: ``z = 0`` (TorchRL's ``DETERMINISTIC`` interaction type).
        sigma_min: eps; defaults to ``model.sigma_min``.
        temperature: scale of the re-noising ``z`` (see :class:`ConsistencyPlanSampler`; 1: Algorithm 2).
        validate_args: check that ``x`` is finite (a device sync).

    Returns:
        The sample ``[*B, L, D]``.
    """
    if validate_args:
        check_finite("x", x)
    levels = _as_levels(times, "times")
    eps = float(sigma_min if sigma_min is not None else getattr(model, "sigma_min", 0.002))
    if levels[-1] < eps:
        raise ValueError(f"times must stay >= sigma_min = {eps}, found {levels}.")
    inpaint = inpaint if inpaint is not None else (lambda y: y)
    kwargs = {"return_to_go": return_to_go}
    if guidance_scale is not None:
        kwargs["guidance_scale"] = guidance_scale
    x = model(inpaint(x), _full_sigma(levels[0], x), **kwargs)
    for t in levels[1:]:
        x = x + temperature * math.sqrt(t**2 - eps**2) * _noise_like(x, generator, deterministic)
        x = model(inpaint(x), _full_sigma(t, x), **kwargs)
    return inpaint(x)


def consistency_times(
    num_steps: int,
    num_scales: int = 40,
    sigma_min: float = 0.002,
    sigma_max: float = 80.0,
    rho: float = 7.0,
) -> list[float]:
    """Default times for ``num_steps``-step consistency sampling: evenly spaced indices on the Karras grid.

    Index ``round(k (num_scales - 1) / num_steps)`` of the descending grid, ``k = 0 .. num_steps - 1``; one step is
    ``[T]``. With 40 scales and 2 steps: ``[80, 2.25]``.
    """
    if num_steps < 1 or num_steps > num_scales - 1:
        raise ValueError(f"num_steps must be in [1, {num_scales - 1}], found {num_steps}.")
    grid = karras_sigmas(num_scales, sigma_min, sigma_max, rho).flip(0).tolist()
    idx = sorted({round(k * (num_scales - 1) / num_steps) for k in range(num_steps)})
    return [grid[i] for i in idx]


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
        temperature: tau, the scale of every noise the sampler draws: the initial ``x_T = tau T z`` and the churn
            (``S_noise tau``). 1 (default) samples the model's distribution; below 1 the plans concentrate towards
            its modes, 0 is the zero latent of the deterministic mode. Decision Diffuser's code samples at 0.5 (its
            DDPM draws ``0.5 randn`` for the first latent and every step).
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
        temperature: float = 1.0,
    ):
        if int(num_steps) != num_steps or num_steps < 1:
            raise ValueError(f"num_steps must be a positive integer, found {num_steps}.")
        if not (S_churn >= 0 and S_noise >= 0 and 0 <= S_min <= S_max):
            raise ValueError(
                f"Need S_churn >= 0, S_noise >= 0 and 0 <= S_min <= S_max, found S_churn={S_churn}, "
                f"S_noise={S_noise}, S_min={S_min}, S_max={S_max}."
            )
        self.num_steps = int(num_steps)
        self.temperature = _check_temperature(temperature)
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

    @property
    def sampled_churn(self) -> dict[str, float]:
        """The churn options :func:`heun_sampler` runs with: ``S_noise`` times the temperature."""
        return {**self.churn, "S_noise": self.churn["S_noise"] * self.temperature}

    def __call__(self, denoiser: Callable, noise: torch.Tensor, **kwargs) -> torch.Tensor:
        x = self.temperature * self.sigmas[0] * noise
        return heun_sampler(denoiser, x, self.sigmas, **self.sampled_churn, **kwargs)

    def __repr__(self) -> str:
        churn = f", S_churn={self.churn['S_churn']}" if self.churn["S_churn"] > 0 else ""
        tau = f", temperature={self.temperature}" if self.temperature != 1 else ""
        return f"HeunPlanSampler(num_steps={self.num_steps}{churn}{tau})"


class ConsistencyPlanSampler:
    """Multistep consistency sampling (Algorithm 2) over ``times`` (default :func:`consistency_times`).

    Args:
        num_steps: N, the number of network evaluations.
        times: an explicit decreasing list of times starting at T (overrides ``num_steps``).
        num_scales, sigma_min, sigma_max, rho: the Karras grid the default times are taken from.
        temperature: tau, the scale of every noise drawn: the initial ``x_T = tau T z`` and each re-noising
            ``tau sqrt(t_n^2 - eps^2) z`` (1, the default: Algorithm 2; 0: the deterministic mode's zero latent).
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
        temperature: float = 1.0,
    ):
        if times is None:  # a grid with at least num_steps + 1 points, so that any N has distinct times
            times = consistency_times(num_steps, max(num_scales, num_steps + 1), sigma_min, sigma_max, rho)
        self.times = [float(t) for t in times]
        if not self.times:
            raise ValueError("times must hold at least one time.")
        self.num_steps = len(self.times)
        self.sigma_min = float(sigma_min)
        self.temperature = _check_temperature(temperature)

    @property
    def network_calls(self) -> int:
        """Consistency-function forward passes per plan."""
        return self.num_steps

    def __call__(self, model: Callable, noise: torch.Tensor, **kwargs) -> torch.Tensor:
        tau = self.temperature
        x = tau * self.times[0] * noise
        return consistency_sampler(model, x, self.times, sigma_min=self.sigma_min, temperature=tau, **kwargs)

    def __repr__(self) -> str:
        tau = f", temperature={self.temperature}" if self.temperature != 1 else ""
        return f"ConsistencyPlanSampler(times={[round(t, 4) for t in self.times]}{tau})"


class ODEConsistencySampler:
    """Multistep consistency sampling in which chosen steps use the teacher's ODE as the consistency function.

    A diagnostic, not a fast planner: the consistency function a student approximates is the map from ``x_t`` to
    the end of the teacher's probability-flow ODE through it. Here ``f(x, t)`` is, for each step marked ``"ode"``,
    that ODE integrated by :func:`heun_sampler` (guided, history inpainted) over ``ode_steps`` Karras levels from
    ``t`` down to ``sigma_min``, and for each step marked ``"student"``, the planner's own network. All-``"ode"``
    scores what a perfect student would at these ``times``; a mix says which of the student's steps costs the score.

    Args:
        teacher: the guided denoiser ``D(x, sigma, return_to_go=..., drop_mask=...)`` (an :class:`EDMPrecond`).
        times: the consistency times ``T = t_N > ... > t_1``, as for :class:`ConsistencyPlanSampler`.
        functions: per time, ``"ode"`` or ``"student"`` (default: all ``"ode"``).
        ode_steps: Heun levels of each ODE solve (``2 ode_steps - 1`` guided teacher calls); 1 is one Euler step
            to 0, the guided denoiser ``D_w(x; t)`` itself (the teacher as a one-step "student").
        sigma_min, rho: the Karras grid of the solves; ``sigma_min`` is also the re-noising's eps.
        temperature: the scale of the initial latent and the re-noising, as in :class:`ConsistencyPlanSampler`.

    Examples:
        >>> D = lambda x, sigma, **kw: x * 0.25 / (sigma[:, None, None] ** 2 + 0.25)  # exact for N(0, 0.25 I)
        >>> ODEConsistencySampler(D, [80.0, 2.0], ode_steps=8)(None, torch.randn(2, 8, 3)).shape
        torch.Size([2, 8, 3])
    """

    kind = "cp"

    def __init__(
        self,
        teacher: Callable,
        times: Sequence[float],
        functions: Sequence[str] | None = None,
        *,
        ode_steps: int = 10,
        sigma_min: float = 0.002,
        rho: float = 7.0,
        temperature: float = 1.0,
    ):
        self.teacher = teacher
        self.temperature = _check_temperature(temperature)
        self.times = _as_levels(times, "times")
        self.functions = list(functions) if functions is not None else ["ode"] * len(self.times)
        if len(self.functions) != len(self.times) or not set(self.functions) <= {"ode", "student"}:
            raise ValueError(
                f"functions must give 'ode' or 'student' for each of the {len(self.times)} times, "
                f"found {self.functions}."
            )
        if int(ode_steps) != ode_steps or ode_steps < 1:
            raise ValueError(f"ode_steps must be a positive integer, found {ode_steps}.")
        if self.times[-1] <= sigma_min:
            raise ValueError(f"times must stay above sigma_min = {sigma_min}, found {self.times}.")
        self.num_steps, self.ode_steps = len(self.times), int(ode_steps)
        self.sigma_min, self.rho = float(sigma_min), float(rho)

    @property
    def network_calls(self) -> int:
        """Network forward passes per plan (a guided teacher call counts once: one batched forward)."""
        return sum(2 * self.ode_steps - 1 if f == "ode" else 1 for f in self.functions)

    def _ode(self, x: torch.Tensor, t: float, *, return_to_go=None, guidance_scale=None, inpaint=None) -> torch.Tensor:
        levels = [t] if self.ode_steps == 1 else karras_sigmas(self.ode_steps, self.sigma_min, t, self.rho).flip(0)
        return heun_sampler(
            self.teacher,
            x,
            levels,
            return_to_go=return_to_go,
            guidance_scale=guidance_scale,
            inpaint=inpaint,
            validate_args=False,
        )

    def __call__(
        self,
        model: Callable | None,
        noise: torch.Tensor,
        *,
        return_to_go: torch.Tensor | None = None,
        guidance_scale: float | torch.Tensor | None = None,
        inpaint: Inpaint | None = None,
        generator: torch.Generator | None = None,
        deterministic: bool = False,
        validate_args: bool = True,
    ) -> torch.Tensor:
        steps = iter(zip(self.times, self.functions))  # consistency_sampler calls f once per time, in order

        def f(x: torch.Tensor, t: torch.Tensor, **kwargs) -> torch.Tensor:
            level, function = next(steps)
            return model(x, t, **kwargs) if function == "student" else self._ode(x, level, inpaint=inpaint, **kwargs)

        return consistency_sampler(
            f,
            self.temperature * self.times[0] * noise,
            self.times,
            return_to_go=return_to_go,
            guidance_scale=guidance_scale,
            inpaint=inpaint,
            generator=generator,
            deterministic=deterministic,
            sigma_min=self.sigma_min,
            temperature=self.temperature,
            validate_args=validate_args,
        )

    def __repr__(self) -> str:
        return (
            f"ODEConsistencySampler(times={[round(t, 4) for t in self.times]}, functions={self.functions}, "
            f"ode_steps={self.ode_steps})"
        )
