"""Samplers over a denoiser ``D(x, sigma, return_to_go=..., ...) -> x0`` for state sequences ``x: [*B, L, D]``.

* :func:`heun_sampler`: EDM's 2nd-order sampler (Karras et al. 2022, Algorithm 1/2), the Decision Diffuser baseline.
* :func:`consistency_sampler`: multistep consistency sampling (the paper's Algorithm 2, lines 5 to 10).

Both take the initial sample ``x`` at the first noise level (k-diffusion's convention), any list of noise levels,
an ``inpaint`` hook that writes the known states (the history) into ``x`` before every network call and after the
last step, and a ``torch.Generator`` for all the randomness they draw. Schedules are handled in float64.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch

from torchrl_cplan._utils import check_finite
from torchrl_cplan.modules.edm import karras_sigmas

Inpaint = Callable[[torch.Tensor], torch.Tensor]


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

    Returns:
        The sample ``x_0: [*B, L, D]``.

    Examples:
        >>> D = lambda x, sigma, **kw: x * 0.25 / (sigma[:, None, None] ** 2 + 0.25)  # exact for N(0, 0.25 I)
        >>> heun_sampler(D, 80 * torch.randn(2, 8, 3), karras_sigmas(18).flip(0)).shape
        torch.Size([2, 8, 3])
    """
    check_finite("x", x)
    levels = _as_levels(sigmas, "sigmas") + [0.0]
    inpaint = inpaint if inpaint is not None else (lambda y: y)

    def derivative(y: torch.Tensor, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
        y = inpaint(y)
        sigma_t = _full_sigma(sigma, y)
        return y, (y - guided_denoise(denoiser, y, sigma_t, return_to_go, guidance_scale)) / sigma

    num_steps = len(levels) - 1
    for t_cur, t_next in zip(levels[:-1], levels[1:]):
        # EDM Algorithm 2, lines 4-6: optional churn (raise the noise level from t_cur to t_hat).
        gamma = min(S_churn / num_steps, math.sqrt(2) - 1) if S_min <= t_cur <= S_max else 0.0
        t_hat = t_cur * (1 + gamma)
        if gamma > 0:
            x = x + math.sqrt(t_hat**2 - t_cur**2) * S_noise * _noise_like(x, generator, deterministic)
        # Euler step (line 7-8), then the 2nd-order correction unless the next level is 0 (lines 9-11).
        x, d = derivative(x, t_hat)
        x_next = x + (t_next - t_hat) * d
        if t_next > 0:
            x_next, d_next = derivative(x_next, t_next)
            x_next = x + (t_next - t_hat) * (d + d_next) / 2
        x = x_next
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

    Returns:
        The sample ``[*B, L, D]``.
    """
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
        x = x + math.sqrt(t**2 - eps**2) * _noise_like(x, generator, deterministic)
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
