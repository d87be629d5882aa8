"""InverseDynamicsLoss: the second term of the paper's eq. 4, ``||a - h(s, s')||^2`` on (s, a, s') pairs."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_cplan._utils import ValidateArgs, check_finite, check_trailing_shape, get_entry
from torchrl_cplan.modules.inverse_dynamics import InverseDynamics


class InverseDynamicsLoss(ValidateArgs, LossModule):
    """Mean squared error between the dataset action and ``h(s, s')``, averaged over action dimensions.

    Args:
        inverse_dynamics: an :class:`InverseDynamics` model.
        reduction: ``"mean"``, ``"sum"`` or ``"none"`` (keeps the batch shape).
        validate_args: check that the inputs are finite (a device sync per call); ``None``: the class default
            (on, see :class:`~torchrl_cplan._utils.ValidateArgs`). Shapes are always checked.

    Input keys: ``observation [*B, obs_dim]``, ``("next", "observation") [*B, obs_dim]`` (normalised states) and
    ``action [*B, action_dim]``. Output: ``loss_inverse_dynamics`` and the metric ``action_mae``.

    Examples:
        >>> import torch
        >>> loss = InverseDynamicsLoss(InverseDynamics(obs_dim=4, action_dim=2))
        >>> td = TensorDict({"observation": torch.randn(8, 4), ("next", "observation"): torch.randn(8, 4),
        ...                  "action": torch.rand(8, 2) * 2 - 1}, [8])
        >>> loss(td)["loss_inverse_dynamics"].shape
        torch.Size([])
    """

    _loss_mask_key = None

    @dataclass
    class _AcceptedKeys:
        """Keys of the input tensordict.

        Attributes:
            observation: the state s. Defaults to ``"observation"``.
            next_observation: the next state s'. Defaults to ``("next", "observation")``.
            action: the action a taken between them. Defaults to ``"action"``.
        """

        observation: NestedKey = "observation"
        next_observation: NestedKey = ("next", "observation")
        action: NestedKey = "action"

    default_keys = _AcceptedKeys

    def __init__(
        self, inverse_dynamics: InverseDynamics, *, reduction: str = "mean", validate_args: bool | None = None
    ):
        super().__init__()
        self._init_validate_args(validate_args)
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', found {reduction!r}.")
        self.inverse_dynamics = inverse_dynamics
        self.reduction = reduction

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [keys.observation, keys.next_observation, keys.action]

    @property
    def out_keys(self) -> list[str]:
        return ["loss_inverse_dynamics", "action_mae"]

    def _read(self, tensordict: TensorDictBase):
        """``(s, s', a)`` read and checked: trailing sizes, equal batch shapes, finite values (``validate_args``)."""
        keys, model = self.tensor_keys, self.inverse_dynamics
        entries = {
            keys.observation: model.obs_dim,
            keys.next_observation: model.obs_dim,
            keys.action: model.action_dim,
        }
        values = [get_entry(tensordict, key) for key in entries]
        for (key, size), value in zip(entries.items(), values):
            check_trailing_shape(f"{key!r}", value, (size,))
            if self.validate_args:
                check_finite(f"{key!r}", value)
        if len({v.shape[:-1] for v in values}) > 1:
            raise ValueError(
                "Batch shapes differ: " + ", ".join(f"{k!r} {list(v.shape)}" for k, v in zip(entries, values)) + "."
            )
        return values

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, next_obs, action = self._read(tensordict)
        error = self.inverse_dynamics(obs, next_obs) - action.to(obs.dtype)
        loss = error.pow(2).mean(-1)
        return TensorDict(
            {"loss_inverse_dynamics": self._reduce_loss(loss), "action_mae": error.detach().abs().mean()},
            batch_size=[],
        )
