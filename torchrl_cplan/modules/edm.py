"""EDM preconditioning (Karras et al. 2022) and the consistency parametrisation (Song et al. 2023, paper eq. 5).

Both wrap a raw network ``F(x_in, c_noise, return_to_go=..., drop_mask=..., guidance_scale=...)`` such as
:class:`~torchrl_cplan.modules.TemporalUnet` and turn it into a denoiser ``D(x, sigma, ...) -> x0`` over state
sequences ``x: [*B, L, obs_dim]``.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

from torchrl_cplan._utils import append_dims, broadcast_sigma, check_trailing_shape


def karras_sigmas(
    num_scales: int,
    sigma_min: float = 0.002,
    sigma_max: float = 80.0,
    rho: float = 7.0,
    *,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """The Karras noise grid of the paper's eq. 2, in ascending order (``t_1 = sigma_min``, ``t_N = sigma_max``).

    ``t_i = (sigma_min^(1/rho) + (i - 1) / (N - 1) (sigma_max^(1/rho) - sigma_min^(1/rho)))^rho``, computed in
    float64 (as EDM does its schedule maths).

    Args:
        num_scales: N, the number of points (>= 2).
        sigma_min: eps, the smallest noise level.
        sigma_max: T, the largest noise level.
        rho: the schedule's curvature.

    Returns:
        Tensor of shape ``[num_scales]``.

    Examples:
        >>> t = karras_sigmas(40)
        >>> float(t[0]), float(t[-1])
        (0.002, 80.0)
    """
    if int(num_scales) != num_scales or num_scales < 2:
        raise ValueError(f"num_scales must be an integer >= 2, found {num_scales}.")
    if not 0 < sigma_min < sigma_max:
        raise ValueError(f"Need 0 < sigma_min < sigma_max, found sigma_min={sigma_min}, sigma_max={sigma_max}.")
    if rho <= 0:
        raise ValueError(f"rho must be positive, found {rho}.")
    i = torch.arange(num_scales, dtype=torch.float64, device=device)
    lo, hi = sigma_min ** (1 / rho), sigma_max ** (1 / rho)
    sigmas = (lo + i / (num_scales - 1) * (hi - lo)) ** rho
    # Pin the endpoints exactly: the boundary condition f(x, eps) = x relies on t_1 == eps.
    sigmas[0], sigmas[-1] = sigma_min, sigma_max
    return sigmas.to(dtype)


class _Preconditioned(nn.Module):
    """A raw network ``F`` and the noise range and data scale that its input and output scalings use."""

    def __init__(self, model: nn.Module, sigma_data: float = 0.5, sigma_min: float = 0.002, sigma_max: float = 80.0):
        super().__init__()
        if sigma_data <= 0 or not 0 < sigma_min < sigma_max:
            raise ValueError(
                f"Need sigma_data > 0 and 0 < sigma_min < sigma_max, found {sigma_data}, {sigma_min}, {sigma_max}."
            )
        self.model = model
        self.sigma_data = float(sigma_data)
        self.sigma_min = float(sigma_min)
        self.sigma_max = float(sigma_max)

    @property
    def obs_dim(self) -> int | None:
        return getattr(self.model, "obs_dim", None)


class EDMPrecond(_Preconditioned):
    """EDM's preconditioned denoiser ``D(x, sigma) = c_skip x + c_out F(c_in x, c_noise)`` (Karras et al., Table 1).

    ``c_skip = sd^2 / (s^2 + sd^2)``, ``c_out = s sd / sqrt(s^2 + sd^2)``, ``c_in = 1 / sqrt(s^2 + sd^2)``,
    ``c_noise = ln(s) / 4`` with ``sd = sigma_data``.

    Args:
        model: the raw network ``F``; called as ``model(c_in * x, c_noise, return_to_go=..., drop_mask=...)``.
        sigma_data: the data standard deviation assumed by the scalings.
        sigma_min, sigma_max: the noise range the sampler uses (kept here so that a checkpoint carries them).

    Examples:
        >>> from torchrl_cplan.modules import TemporalUnet
        >>> D = EDMPrecond(TemporalUnet(obs_dim=3, dim=8, dim_mults=(1, 2)))
        >>> D(torch.randn(4, 40, 3), torch.full((4,), 1.0), return_to_go=torch.rand(4, 1)).shape
        torch.Size([4, 40, 3])
    """

    def get_scalings(self, sigma: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns ``(c_skip, c_out, c_in, c_noise)`` for noise levels ``sigma`` of any shape."""
        sd = self.sigma_data
        c_skip = sd**2 / (sigma**2 + sd**2)
        c_out = sigma * sd / (sigma**2 + sd**2).sqrt()
        c_in = 1 / (sigma**2 + sd**2).sqrt()
        c_noise = sigma.log() / 4
        return c_skip, c_out, c_in, c_noise

    def loss_weight(self, sigma: torch.Tensor) -> torch.Tensor:
        """EDM's loss weight ``lambda(sigma) = (sigma^2 + sd^2) / (sigma sd)^2``."""
        sd = self.sigma_data
        return (sigma**2 + sd**2) / (sigma * sd) ** 2

    def forward(
        self,
        x: torch.Tensor,
        sigma: torch.Tensor | float,
        return_to_go: torch.Tensor | None = None,
        drop_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Denoises ``x: [*B, L, obs_dim]`` at noise level ``sigma`` (scalar or ``[*B]``); returns ``[*B, L, obs_dim]``.

        ``return_to_go: [*B, 1]`` is the condition; ``drop_mask: [*B]`` (bool) replaces it by the null condition
        where True (classifier-free guidance); ``return_to_go=None`` is the unconditional model.
        """
        check_trailing_shape("x", x, (None, self.obs_dim))
        sigma = broadcast_sigma(sigma, x)
        c_skip, c_out, c_in, c_noise = self.get_scalings(sigma)
        F_x = self.model(append_dims(c_in, x.ndim) * x, c_noise, return_to_go=return_to_go, drop_mask=drop_mask)
        return append_dims(c_skip, x.ndim) * x + append_dims(c_out, x.ndim) * F_x


class ConsistencyPrecond(_Preconditioned):
    """The consistency function of the paper's eq. 5: ``f(x, w, c, t) = c_skip(t) x + c_out(t) F(x, w, c, t)``.

    ``c_skip(t) = sd^2 / ((t - eps)^2 + sd^2)`` and ``c_out(t) = sd (t - eps) / sqrt(sd^2 + t^2)`` (Song et al. 2023,
    appendix C), so that ``f(x, eps) = x`` holds exactly. The network input uses EDM's ``c_in`` and ``c_noise``,
    so a student whose ``F`` is a copy of an EDM teacher's network starts (up to the eps shift) as the teacher.

    Args:
        model: the raw network ``F``, conditioned on the guidance scale (``guidance_scale=`` keyword).
        sigma_data: the data standard deviation.
        sigma_min: eps, the boundary time.
        sigma_max: T, the largest time.
        guidance_range: ``(w_min, w_max)``, the guidance scales the student was distilled for (``None``: unknown);
            a planner warns or refuses outside it (``TrajectoryPlanner(guidance_check=...)``).

    Examples:
        >>> from torchrl_cplan.modules import TemporalUnet
        >>> f = ConsistencyPrecond(TemporalUnet(obs_dim=3, dim=8, dim_mults=(1, 2), guidance_conditioned=True))
        >>> x = torch.randn(2, 40, 3)
        >>> torch.equal(f(x, 0.002, return_to_go=torch.ones(2, 1), guidance_scale=torch.ones(2)), x)
        True
    """

    def __init__(
        self,
        model: nn.Module,
        sigma_data: float = 0.5,
        sigma_min: float = 0.002,
        sigma_max: float = 80.0,
        guidance_range: tuple[float, float] | None = None,
    ):
        super().__init__(model, sigma_data, sigma_min, sigma_max)
        if guidance_range is not None:
            lo, hi = (float(w) for w in guidance_range)
            if not lo <= hi:
                raise ValueError(f"guidance_range must be (w_min, w_max) with w_min <= w_max, found {guidance_range}.")
            guidance_range = (lo, hi)
        self.guidance_range = guidance_range

    @classmethod
    def from_teacher(cls, teacher: EDMPrecond) -> "ConsistencyPrecond":
        """A student whose network is a copy of ``teacher``'s, with a zero-initialised guidance-scale embedding."""
        model = teacher.model
        if hasattr(model, "with_guidance"):
            model = model.with_guidance()
        else:
            model = copy.deepcopy(model)
        return cls(model, sigma_data=teacher.sigma_data, sigma_min=teacher.sigma_min, sigma_max=teacher.sigma_max)

    def get_scalings(self, t: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Returns ``(c_skip, c_out, c_in, c_noise)`` at times ``t`` of any shape."""
        sd, eps = self.sigma_data, self.sigma_min
        c_skip = sd**2 / ((t - eps) ** 2 + sd**2)
        c_out = sd * (t - eps) / (sd**2 + t**2).sqrt()
        c_in = 1 / (t**2 + sd**2).sqrt()
        c_noise = t.log() / 4
        return c_skip, c_out, c_in, c_noise

    def forward(
        self,
        x: torch.Tensor,
        sigma: torch.Tensor | float,
        return_to_go: torch.Tensor | None = None,
        guidance_scale: torch.Tensor | float | None = None,
        drop_mask: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Maps ``x: [*B, L, obs_dim]`` at time ``sigma`` (scalar or ``[*B]``) to ``f(x): [*B, L, obs_dim]``.

        ``guidance_scale`` (scalar or ``[*B]``) is the student's w input; ``None`` means the network's w-embedding
        is not used (a network without one).
        """
        check_trailing_shape("x", x, (None, self.obs_dim))
        t = broadcast_sigma(sigma, x)
        if guidance_scale is not None:
            guidance_scale = torch.as_tensor(guidance_scale, dtype=x.dtype, device=x.device)
            if guidance_scale.ndim == 0:
                guidance_scale = guidance_scale.expand(x.shape[:-2])
            elif guidance_scale.shape != x.shape[:-2]:
                raise ValueError(
                    f"guidance_scale must be a scalar or have the batch shape {list(x.shape[:-2])}, "
                    f"found {list(guidance_scale.shape)}."
                )
        c_skip, c_out, c_in, c_noise = self.get_scalings(t)
        kwargs = {} if guidance_scale is None else {"guidance_scale": guidance_scale}
        F_x = self.model(
            append_dims(c_in, x.ndim) * x, c_noise, return_to_go=return_to_go, drop_mask=drop_mask, **kwargs
        )
        return append_dims(c_skip, x.ndim) * x + append_dims(c_out, x.ndim) * F_x
