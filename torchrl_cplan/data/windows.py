r"""Trajectory windows and ``(s, a, s')`` transitions as TorchRL replay buffers over the step storage.

**The window convention** (the planner refers to this docstring). A window drawn at step ``k`` of an episode with
``T`` steps (states ``s_0 .. s_T``, where ``s_T`` is Minari's ``T + 1``-th observation) has ``C + H`` rows,
``C = history_length`` and ``H = horizon``::

    row:    0        ...  C-1      C    C+1    ...  C+H-1
    state:  s_{k-C}  ...  s_{k-1}  s_k  s_{k+1} ... s_{k+H-1}
            '-------- history ---'  '----- plan x(tau), eq. 1 ------'

* Row ``C`` is the current state ``s_k``, ``0 <= k <= T - 1`` (every step with an action is a window centre).
* Rows before the episode start (``k - C + j < 0``) repeat the episode's **first** state ``s_0``, exactly as the
  planner's inference history does (TorchRL ``CatFrames(padding="same")`` repeats the first observed state).
* Rows past the end repeat the episode's **last** state ``s_T`` (terminal states absorb, as in Decision Diffuser;
  for a truncated episode ``s_T`` is simply the last state seen).
* ``mask[j]`` is True where row ``j`` is a real state ``s_0 .. s_T`` of the episode, False for padding.
* ``observation`` is normalised with the buffer's :class:`~torchrl_cplan.data.Normalizer`; padding rows are the
  normalised copies of ``s_0`` / ``s_T``, never zeros (zero means "mid-range" in normalised space).

**Return-to-go** (the condition): ``G_k = sum_{t=k}^{T-1} gamma^(t-k) r_t``, then min-max normalised over all steps
of the dataset, ``(G_k - G_min) / (G_max - G_min)`` in ``[0, 1]``, so the planner's target 1.0 is the best
return-to-go in the data. ``G_min``, ``G_max``, ``gamma`` and the truncation rule are the buffer's
``return_stats``. Truncated tails (``truncation`` option): ``"bootstrap"`` (default) adds
``gamma^(T-k) * rbar / (1 - gamma)`` (``rbar`` the episode's mean reward) to every episode whose last step is not
terminal (time limit, or data ending mid-episode), so that states near a time limit are not mistaken for states
near a fall; ``"ignore"`` adds nothing (the sum stops at the cut). Terminated episodes get no tail.

Sampling is index arithmetic: ``rows = clamp(k + arange(-C, H), first, last)`` gathers ``C + H`` step rows at once
(no Python loop per sample); rows past ``T - 1`` read ``("next", "observation")`` of the last step, which is ``s_T``.
Seeded sampling: pass ``generator=torch.Generator().manual_seed(...)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import ReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.envs.transforms import Transform

from torchrl_cplan.data._returns import TRUNCATION_MODES, discounted_return_to_go
from torchrl_cplan.data.normalizer import Normalizer

if TYPE_CHECKING:  # the dataset builds its buffers through this module: no import cycle at run time
    from torchrl_cplan.data.dataset import OfflineDataset

__all__ = [
    "StepSampler",
    "WindowSampler",
    "WindowTransform",
    "TransitionTransform",
    "make_window_buffer",
    "make_transition_buffer",
    "return_to_go",
]


class StepSampler(Sampler):
    """Samples step rows uniformly (with replacement) from ``num_steps``, using the buffer's generator."""

    def __init__(self, num_steps: int) -> None:
        self.num_steps = int(num_steps)

    def _draw(self, batch_size: int) -> torch.Tensor:
        return torch.randint(self.num_steps, (batch_size,), generator=self._rng)

    def sample(self, storage, batch_size: int):
        return self._draw(batch_size), {}

    def _empty(self) -> None:
        pass

    def dumps(self, path) -> None:
        pass

    def loads(self, path) -> None:
        pass

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state_dict: dict) -> None:
        pass


class WindowSampler(StepSampler):
    """Samples window centres ``k`` uniformly over steps and returns ``[B, C + H]`` step rows.

    Args:
        first (Tensor): ``[N]`` first step row of each step's episode.
        last (Tensor): ``[N]`` last step row of each step's episode.
        history_length (int): ``C``.
        horizon (int): ``H``.
        start_steps (int, optional): the episode steps ``0 .. start_steps - 1`` that ``start_share`` oversamples.
            Defaults to 0 (uniform over all steps).
        start_share (float, optional): the share ``round(B * start_share)`` of each batch whose centres are drawn
            uniformly among the first ``start_steps`` steps of every episode; the rest stay uniform over all steps.
            Defaults to 0.0.

    The index it returns is ``clamp(k + arange(-C, H), first[k], last[k])``, shape ``[B, C + H]``.
    """

    def __init__(
        self,
        first: torch.Tensor,
        last: torch.Tensor,
        history_length: int,
        horizon: int,
        start_steps: int = 0,
        start_share: float = 0.0,
    ) -> None:
        super().__init__(first.shape[0])
        self.first, self.last = first, last
        if history_length < 0 or horizon < 1:
            raise ValueError(f"Need history_length >= 0 and horizon >= 1; found {history_length}, {horizon}.")
        if not 0.0 <= start_share <= 1.0 or start_steps < 0 or (start_share > 0) != (start_steps > 0):
            raise ValueError(
                f"start_share must be in [0, 1] and start_steps >= 0, both zero or both positive; found "
                f"start_steps={start_steps}, start_share={start_share}."
            )
        self.offsets = torch.arange(-history_length, horizon)
        self.start_share = float(start_share)
        steps = torch.arange(self.num_steps) - first if start_steps else torch.zeros(0, dtype=torch.long)
        self.start_rows = torch.nonzero(steps < start_steps).squeeze(-1)  # [M] the rows of every episode's start

    def _draw(self, batch_size: int) -> torch.Tensor:
        num_start = round(batch_size * self.start_share)
        k = super()._draw(batch_size - num_start)
        if num_start == 0:
            return k
        pick = torch.randint(self.start_rows.numel(), (num_start,), generator=self._rng)
        return torch.cat([self.start_rows[pick], k])

    def window_rows(self, k: torch.Tensor) -> torch.Tensor:
        """Step rows ``[B, C + H]`` of the windows centred on the step rows ``k`` ``[B]``."""
        rows = k.unsqueeze(-1) + self.offsets
        return torch.maximum(torch.minimum(rows, self.last[k].unsqueeze(-1)), self.first[k].unsqueeze(-1))

    def sample(self, storage, batch_size: int):
        return self.window_rows(self._draw(batch_size)), {}


class WindowTransform(Transform):
    """Turns gathered ``[B, C + H]`` step rows into a window batch (see the module docstring).

    Args:
        normalizer (Normalizer): state normaliser.
        history_length (int): ``C``.
        current_keys (sequence of str, optional): step keys copied raw from the current row ``C`` (e.g.
            ``"desired_goal"``), shape ``[B, *]``.
        device (torch.device, optional): where the batch goes.

    Output keys: ``"observation"`` ``[B, C + H, D]`` float32, ``"mask"`` ``[B, C + H]`` bool, ``"return_to_go"``
    ``[B, 1]`` float32, and ``current_keys``.
    """

    def __init__(self, normalizer: Normalizer, history_length: int, current_keys: Sequence[str] = (), device=None):
        super().__init__()
        self.normalizer = normalizer
        self.history_length = history_length
        self.current_keys = tuple(current_keys)
        self.out_device = device

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        c = self.history_length
        step = tensordict.get("step_count")  # [B, L], clamped into the episode
        length = step.shape[-1]
        expected = step[:, c : c + 1] + torch.arange(-c, length - c)  # [B, L], unclamped step of each row
        past_end = expected > step  # rows clamped at the last step: read s_{t+1}
        obs = torch.where(
            past_end.unsqueeze(-1), tensordict.get(("next", "observation")), tensordict.get("observation")
        )
        mask = (expected == step) | (expected == step + 1)
        out = TensorDict(
            {
                "observation": self.normalizer.normalize(obs),
                "mask": mask,
                "return_to_go": tensordict.get("return_to_go")[:, c],
                **{key: tensordict.get(key)[:, c] for key in self.current_keys},
            },
            batch_size=step.shape[:1],
        )
        return out if self.out_device is None else out.to(self.out_device, non_blocking=True)


class TransitionTransform(Transform):
    """Turns sampled step rows into ``(s, a, s')``: normalised ``"observation"``, raw ``"action"``, normalised
    ``("next", "observation")``, all ``[B, *]``.
    """

    def __init__(self, normalizer: Normalizer, device=None):
        super().__init__()
        self.normalizer = normalizer
        self.out_device = device

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        b = tensordict.batch_size
        out = TensorDict(
            {
                "observation": self.normalizer.normalize(tensordict.get("observation")),
                "action": tensordict.get("action"),
                "next": TensorDict(
                    {"observation": self.normalizer.normalize(tensordict.get(("next", "observation")))}, b
                ),
            },
            batch_size=b,
        )
        return out if self.out_device is None else out.to(self.out_device, non_blocking=True)


def return_to_go(data: OfflineDataset, gamma: float = 0.99, truncation: str = "bootstrap"):
    """Normalised discounted return-to-go of every step and its statistics.

    Args:
        data (OfflineDataset): the dataset.
        gamma (float, optional): discount. Defaults to 0.99.
        truncation (str, optional): ``"bootstrap"`` or ``"ignore"`` (module docstring). Defaults to ``"bootstrap"``.

    Returns:
        ``(rtg, stats)``: ``rtg`` ``[N, 1]`` float32 in ``[0, 1]``; ``stats`` a dict with ``gamma``,
        ``truncation``, ``min`` and ``max`` (the raw returns-to-go that map to 0 and 1). The stats are also stored
        in ``data.stats["return_to_go"]``.

    Examples:
        >>> rtg, stats = return_to_go(data, gamma=0.99)  # doctest: +SKIP
        >>> float(rtg.max())  # doctest: +SKIP
        1.0
    """
    ep = data.episodes
    g = discounted_return_to_go(
        data.steps["next", "reward"], ep["start"], ep["length"], ep["terminated"], gamma, truncation
    )
    lo, hi = float(g.min()), float(g.max())
    rtg = ((g - lo) / max(hi - lo, 1e-12)).to(torch.float32).unsqueeze(-1)
    stats = {"gamma": gamma, "truncation": truncation, "min": lo, "max": hi}
    data.stats["return_to_go"] = stats
    return rtg, stats


def _bounds(data: OfflineDataset) -> tuple[torch.Tensor, torch.Tensor]:
    ep = data.episodes
    first = torch.repeat_interleave(ep["start"].clone(), ep["length"].clone())
    last = torch.repeat_interleave((ep["start"] + ep["length"] - 1).clone(), ep["length"].clone())
    return first, last


def _buffer(storage_td, sampler, transform, batch_size, generator) -> ReplayBuffer:
    return ReplayBuffer(
        storage=TensorStorage(storage_td),
        sampler=sampler,
        transform=transform,
        batch_size=batch_size,
        generator=generator,
    )


def make_window_buffer(
    data: OfflineDataset,
    history_length: int = 8,
    horizon: int = 32,
    batch_size: int = 512,
    gamma: float = 0.99,
    truncation: str = "bootstrap",
    normalizer: Normalizer | None = None,
    current_keys: Sequence[str] = (),
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
    start_steps: int = 0,
    start_share: float = 0.0,
) -> ReplayBuffer:
    """A TorchRL replay buffer of trajectory windows (convention in the module docstring).

    Args:
        data (OfflineDataset): the dataset (its memory-mapped step storage is shared, not copied).
        history_length (int, optional): ``C``. Defaults to 8.
        horizon (int, optional): ``H``. Defaults to 32.
        batch_size (int, optional): windows per ``sample()``. Defaults to 512.
        gamma (float, optional): return-to-go discount. Defaults to 0.99.
        truncation (str, optional): ``"bootstrap"`` or ``"ignore"``, the treatment of truncated tails.
        normalizer (Normalizer, optional): state normaliser; defaults to ``data.fit_normalizer("gaussian")``.
        current_keys (sequence of str, optional): extra step keys copied from the current row (e.g. goals).
        device (torch.device or str, optional): device of the sampled batches. Defaults to CPU.
        generator (torch.Generator, optional): makes sampling reproducible.
        start_steps (int, optional): with ``start_share``, oversample windows centred on the first ``start_steps``
            steps of each episode (:class:`WindowSampler`). Defaults to 0.
        start_share (float, optional): the share of each batch drawn there. Defaults to 0.0 (uniform).

    Returns:
        ReplayBuffer: ``sample()`` gives a TensorDict ``[B]`` with ``"observation"`` ``[B, C + H, D]``, ``"mask"``
        ``[B, C + H]`` and ``"return_to_go"`` ``[B, 1]``. The buffer carries ``normalizer``, ``return_stats``,
        ``history_length`` and ``horizon`` attributes.

    Examples:
        >>> rb = make_window_buffer(data, history_length=8, horizon=32, batch_size=512,
        ...                         generator=torch.Generator().manual_seed(0))  # doctest: +SKIP
        >>> batch = rb.sample()  # doctest: +SKIP
        >>> batch["observation"].shape, batch["mask"].shape, batch["return_to_go"].shape  # doctest: +SKIP
        (torch.Size([512, 40, 11]), torch.Size([512, 40]), torch.Size([512, 1]))
    """
    if truncation not in TRUNCATION_MODES:
        raise ValueError(f"truncation must be one of {TRUNCATION_MODES}; found {truncation!r}.")
    normalizer = data.fit_normalizer("gaussian") if normalizer is None else normalizer
    if normalizer.dim != data.obs_dim:
        raise ValueError(f"Normalizer has size {normalizer.dim}, dataset {data.dataset_id!r} states {data.obs_dim}.")
    rtg, stats = return_to_go(data, gamma, truncation)
    steps = data.steps
    td = TensorDict(
        {
            "observation": steps["observation"],
            "step_count": steps["step_count"],
            "return_to_go": rtg,
            "next": TensorDict({"observation": steps["next", "observation"]}, steps.batch_size),
            **{key: steps[key] for key in current_keys},
        },
        batch_size=steps.batch_size,
    )
    sampler = WindowSampler(*_bounds(data), history_length, horizon, start_steps, start_share)
    transform = WindowTransform(normalizer, history_length, current_keys, device)
    rb = _buffer(td, sampler, transform, batch_size, generator)
    rb.normalizer, rb.return_stats = normalizer, stats
    rb.history_length, rb.horizon = history_length, horizon
    return rb


def make_transition_buffer(
    data: OfflineDataset,
    batch_size: int = 512,
    normalizer: Normalizer | None = None,
    device: torch.device | str | None = None,
    generator: torch.Generator | None = None,
) -> ReplayBuffer:
    """A TorchRL replay buffer of ``(s, a, s')`` for the inverse dynamics loss, from the same step storage.

    Args:
        data (OfflineDataset): the dataset.
        batch_size (int, optional): transitions per ``sample()``. Defaults to 512.
        normalizer (Normalizer, optional): the same normaliser as the windows'; defaults to
            ``data.fit_normalizer("gaussian")``.
        device (torch.device or str, optional): device of the sampled batches.
        generator (torch.Generator, optional): makes sampling reproducible.

    Returns:
        ReplayBuffer: ``sample()`` gives a TensorDict ``[B]`` with ``"observation"`` ``[B, D]`` (normalised),
        ``"action"`` ``[B, A]`` (env units) and ``("next", "observation")`` ``[B, D]`` (normalised).

    Examples:
        >>> rb = make_transition_buffer(data, batch_size=256, normalizer=norm)  # doctest: +SKIP
        >>> rb.sample()["next", "observation"].shape  # doctest: +SKIP
        torch.Size([256, 11])
    """
    normalizer = data.fit_normalizer("gaussian") if normalizer is None else normalizer
    if normalizer.dim != data.obs_dim:
        raise ValueError(f"Normalizer has size {normalizer.dim}, dataset {data.dataset_id!r} states {data.obs_dim}.")
    steps = data.steps
    td = TensorDict(
        {
            "observation": steps["observation"],
            "action": steps["action"],
            "next": TensorDict({"observation": steps["next", "observation"]}, steps.batch_size),
        },
        batch_size=steps.batch_size,
    )
    sampler = StepSampler(len(data))
    rb = _buffer(td, sampler, TransitionTransform(normalizer, device), batch_size, generator)
    rb.normalizer = normalizer
    return rb
