"""Reading trajectory windows from a tensordict and the masked per-sample mean shared by the sequence losses."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_cplan._utils import check_finite, check_trailing_shape, get_entry
from torchrl_cplan.modules.sampling import inpaint_history


def read_windows(loss, tensordict: TensorDictBase, obs_dim: int | None):
    """Returns ``(x0 [*B, L, D], return_to_go [*B, 1], loss_mask [*B, L])`` with shapes checked (and the values
    finite, when ``loss.validate_args``).

    ``loss_mask`` is the per-step ``mask`` (all True when absent) with the known rows switched off: the history
    rows ``0..C`` and, for a goal-conditioned loss, the last row.
    """
    keys = loss.tensor_keys
    x0 = get_entry(tensordict, keys.observation)
    return_to_go = get_entry(tensordict, keys.return_to_go)
    check_trailing_shape(f"{keys.observation!r}", x0, (None, obs_dim))
    if x0.ndim < 3:
        raise ValueError(f"{keys.observation!r} must have shape [*B, L, obs_dim] with a batch, found {list(x0.shape)}.")
    batch_shape, length = x0.shape[:-2], x0.shape[-2]
    if return_to_go.shape != (*batch_shape, 1):
        raise ValueError(
            f"{keys.return_to_go!r} must have shape {[*batch_shape, 1]}, found {list(return_to_go.shape)}."
        )
    if length <= loss.history_length + 1:
        raise ValueError(
            f"{keys.observation!r} has {length} rows: it needs more than history_length + 1 = "
            f"{loss.history_length + 1} (C history rows, the current state and at least one planned state)."
        )
    if loss.validate_args:
        check_finite(f"{keys.observation!r}", x0)
        check_finite(f"{keys.return_to_go!r}", return_to_go)
    mask = tensordict.get(keys.mask, default=None)
    if mask is None:
        mask = torch.ones(x0.shape[:-1], dtype=torch.bool, device=x0.device)
    elif mask.shape != x0.shape[:-1]:
        raise ValueError(f"{keys.mask!r} must have shape {list(x0.shape[:-1])}, found {list(mask.shape)}.")
    planned = planned_rows(length, loss.history_length, loss.goal_conditioned, device=x0.device)
    return x0, return_to_go.to(x0.dtype), mask.bool() & planned


def planned_rows(length: int, history_length: int, goal_conditioned: bool, device=None) -> torch.Tensor:
    """``[L]`` bool: the rows a sequence loss is taken over, ``C+1..`` (and not the last row, with a goal)."""
    rows = torch.arange(length, device=device)
    planned = rows > history_length
    if goal_conditioned:
        planned = planned & (rows < length - 1)
    return planned


def write_known(x: torch.Tensor, x0: torch.Tensor, history_length: int, goal_conditioned: bool) -> torch.Tensor:
    """Writes the known rows of the clean window ``x0`` into ``x``: rows ``0..C`` and, with a goal, the last row."""
    x = inpaint_history(x, x0[..., : history_length + 1, :])
    if goal_conditioned:
        x = torch.cat([x[..., :-1, :], x0[..., -1:, :]], dim=-2)
    return x


def masked_mean(values: torch.Tensor, mask: torch.Tensor, row_weights: torch.Tensor | None = None) -> torch.Tensor:
    """Per-sample weighted mean of ``values: [*B, L, D]`` over the rows where ``mask: [*B, L]`` is True -> ``[*B]``.

    ``row_weights: [L]`` (optional) weighs each row; the mean is normalised by the weights' sum, so that uniform
    weights give the plain mean whatever their value.
    """
    weights = mask.to(values.dtype)
    if row_weights is not None:
        weights = weights * row_weights.to(values.dtype)
    weights = weights.unsqueeze(-1)
    total = (values * weights).sum(dim=(-2, -1))
    count = weights.sum(dim=(-2, -1)) * values.shape[-1]
    return total / count.clamp_min(1e-12)


def next_state_row_weights(
    length: int, history_length: int, next_state_weight: float, device: torch.device | None = None
) -> torch.Tensor | None:
    """Row weights ``[L]``: ``next_state_weight`` on row ``C + 1`` (the next state, the one the inverse dynamics
    reads) and 1 elsewhere; ``None`` when the weight is 1 (the plain mean)."""
    if next_state_weight == 1.0:
        return None
    weights = torch.ones(length, device=device)
    weights[history_length + 1] = next_state_weight
    return weights


def check_next_state_weight(next_state_weight: float) -> float:
    next_state_weight = float(next_state_weight)
    if not next_state_weight > 0:
        raise ValueError(f"next_state_weight must be > 0, found {next_state_weight}.")
    return next_state_weight
