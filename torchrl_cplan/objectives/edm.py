"""EDMLoss: the denoiser term of the paper's eq. 4, in TorchRL's LossModule conventions."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_cplan._utils import ValidateArgs, append_dims, check_finite
from torchrl_cplan.modules.edm import EDMPrecond
from torchrl_cplan.objectives._inputs import (
    check_next_state_weight,
    masked_mean,
    next_state_row_weights,
    read_windows,
    write_known,
)


class EDMLoss(ValidateArgs, LossModule):
    """Return-conditioned EDM denoising loss with classifier-free dropout (paper eq. 4, Karras et al. eq. 2).

    ``sigma ~ exp(N(P_mean, P_std^2))``, ``x = x0 + sigma n`` with the C history states and the current state
    written back into ``x`` (rows ``0..C``), the condition replaced by the null condition with probability
    ``p_uncond``, and ``lambda(sigma) ||D(x, c, sigma) - x0||^2`` averaged over the planned rows (``C+1..``) that
    the per-step mask marks valid. History rows and padded steps carry no loss.

    Args:
        denoiser: an :class:`EDMPrecond`.
        history_length: C, the number of history rows before the current state.
        p_uncond: p, the probability of dropping the condition.
        P_mean, P_std: the log-normal training noise distribution.
        goal_conditioned: also treat the last row as known (Diffuser's maze2d goal conditioning): it is written into
            the noisy input like the history and carries no loss, so that a planner may write a goal there.
        next_state_weight: the weight of the next-state row ``C + 1`` (the one the inverse dynamics reads) in the
            row mean; 1 (the default, the paper's) is the plain mean, the authors' code uses 10.
        reduction: ``"mean"``, ``"sum"`` or ``"none"`` (keeps the batch shape).
        validate_args: check that the inputs and the loss are finite (a device sync per call); ``None``: the
            class default (on, see :class:`~torchrl_cplan._utils.ValidateArgs`). Shapes are always checked.

    Input keys (see :class:`_AcceptedKeys`): ``observation [*B, C+H, obs_dim]`` (normalised states, row C the
    current state), ``return_to_go [*B, 1]`` in [0, 1], ``mask [*B, C+H]`` (bool, optional).

    Output: ``loss_edm`` and the metrics ``denoising_mse`` (unweighted) and ``sigma_mean``.

    Examples:
        >>> from torchrl_cplan.modules import TemporalUnet
        >>> loss = EDMLoss(EDMPrecond(TemporalUnet(obs_dim=3, dim=8, dim_mults=(1, 2))), history_length=2)
        >>> td = TensorDict({"observation": torch.randn(4, 10, 3), "return_to_go": torch.rand(4, 1)}, [4])
        >>> loss(td)["loss_edm"].shape
        torch.Size([])
    """

    _loss_mask_key = None

    @dataclass
    class _AcceptedKeys:
        """Keys of the input tensordict.

        Attributes:
            observation: normalised state windows ``[*B, C+H, obs_dim]``. Defaults to ``"observation"``.
            return_to_go: normalised return condition ``[*B, 1]``. Defaults to ``"return_to_go"``.
            mask: per-step validity ``[*B, C+H]`` (padding is False); optional. Defaults to ``"mask"``.
        """

        observation: NestedKey = "observation"
        return_to_go: NestedKey = "return_to_go"
        mask: NestedKey = "mask"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        denoiser: EDMPrecond,
        *,
        history_length: int,
        p_uncond: float = 0.25,
        P_mean: float = -1.2,
        P_std: float = 1.2,
        goal_conditioned: bool = False,
        next_state_weight: float = 1.0,
        reduction: str = "mean",
        validate_args: bool | None = None,
    ):
        super().__init__()
        self._init_validate_args(validate_args)
        self.next_state_weight = check_next_state_weight(next_state_weight)
        if not 0 <= p_uncond <= 1:
            raise ValueError(f"p_uncond must be in [0, 1], found {p_uncond}.")
        if history_length < 0:
            raise ValueError(f"history_length must be >= 0, found {history_length}.")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', found {reduction!r}.")
        self.denoiser = denoiser
        self.history_length = int(history_length)
        self.p_uncond = float(p_uncond)
        self.P_mean, self.P_std = float(P_mean), float(P_std)
        self.goal_conditioned = bool(goal_conditioned)
        self.reduction = reduction

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.observation, keys.return_to_go, keys.mask]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_edm", "denoising_mse", "sigma_mean"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x0, return_to_go, loss_mask = read_windows(self, tensordict, self.denoiser.obs_dim)
        batch_shape = x0.shape[:-2]
        # EDM's training noise distribution: ln(sigma) ~ N(P_mean, P_std^2).
        sigma = (torch.randn(batch_shape, device=x0.device) * self.P_std + self.P_mean).exp().to(x0.dtype)
        x = x0 + append_dims(sigma, x0.ndim) * torch.randn_like(x0)
        x = write_known(x, x0, self.history_length, self.goal_conditioned)
        # Classifier-free guidance: drop the condition with probability p (eq. 4's beta ~ Bern(p)).
        drop_mask = torch.rand(batch_shape, device=x0.device) < self.p_uncond
        denoised = self.denoiser(x, sigma, return_to_go=return_to_go, drop_mask=drop_mask)
        squared_error = (denoised - x0) ** 2
        weight = append_dims(self.denoiser.loss_weight(sigma), x0.ndim)
        rows = next_state_row_weights(x0.shape[-2], self.history_length, self.next_state_weight, x0.device)
        loss = masked_mean(weight * squared_error, loss_mask, rows)
        if self.validate_args:
            check_finite("loss_edm", loss.detach())
        return TensorDict(
            {
                "loss_edm": self._reduce_loss(loss),
                "denoising_mse": masked_mean(squared_error.detach(), loss_mask).mean(),
                "sigma_mean": sigma.mean().detach(),
            },
            batch_size=[],
        )
