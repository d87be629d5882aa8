"""InverseDynamicsLoss: the second term of the paper's eq. 4, ``||a - h(s, s')||^2`` on (s, a, s') pairs."""

from __future__ import annotations

from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_cplan._utils import check_finite, check_trailing_shape, get_entry
from torchrl_cplan.modules.inverse_dynamics import InverseDynamics


class InverseDynamicsLoss(LossModule):
    """Mean squared error between the dataset action and ``h(s, s')``, averaged over action dimensions.

    Args:
        inverse_dynamics: an :class:`InverseDynamics` model.
        reduction: ``"mean"``, ``"sum"`` or ``"none"`` (keeps the batch shape).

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

    def __init__(self, inverse_dynamics: InverseDynamics, *, reduction: str = "mean"):
        super().__init__()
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

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        obs = get_entry(tensordict, keys.observation)
        next_obs = get_entry(tensordict, keys.next_observation)
        action = get_entry(tensordict, keys.action)
        model = self.inverse_dynamics
        check_trailing_shape(f"{keys.observation!r}", obs, (model.obs_dim,))
        check_trailing_shape(f"{keys.next_observation!r}", next_obs, (model.obs_dim,))
        check_trailing_shape(f"{keys.action!r}", action, (model.action_dim,))
        if not (obs.shape[:-1] == next_obs.shape[:-1] == action.shape[:-1]):
            raise ValueError(
                f"Batch shapes differ: {keys.observation!r} {list(obs.shape)}, {keys.next_observation!r} "
                f"{list(next_obs.shape)}, {keys.action!r} {list(action.shape)}."
            )
        for name, value in ((keys.observation, obs), (keys.next_observation, next_obs), (keys.action, action)):
            check_finite(f"{name!r}", value)
        error = model(obs, next_obs) - action.to(obs.dtype)
        loss = error.pow(2).mean(-1)
        return TensorDict(
            {"loss_inverse_dynamics": self._reduce_loss(loss), "action_mae": error.detach().abs().mean()},
            batch_size=[],
        )
