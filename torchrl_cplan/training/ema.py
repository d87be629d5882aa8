"""An exponential moving average of a module's weights: the weights the planners sample with.

On a CPU-trained hopper teacher (a 25-minute probe on this project's machines), sampling with the raw weights
instead of an EMA of them lost about 17 normalised points, so every trainer keeps one and writes it into the
checkpoint's sampling slots.
"""

from __future__ import annotations

import copy

import torch
from torch import nn

__all__ = ["ExponentialMovingAverage"]


class ExponentialMovingAverage(nn.Module):
    """``theta_ema <- d theta_ema + (1 - d) theta`` after every optimiser step, buffers copied as they are.

    The decay warms up as ``d_n = min(decay, (1 + n) / (10 + n))`` (n the number of updates so far), so that a
    short CPU run already samples from an average of its recent weights rather than from its initialisation.
    With ``rampup_ratio = r`` it follows EDM's ramp instead (Karras et al. 2022, ``ema_rampup_ratio``): a half-life
    of ``r (n + 1)`` updates, ``d_n = min(decay, 0.5 ** (1 / (r (n + 1))))``, so the average always spans the same
    share of the run (EDM: r = 0.05) until ``decay`` caps it. ``decay = 0`` makes the average the raw weights.

    Args:
        module: the trained module (its parameters are read, never written).
        decay: the largest decay. Defaults to 0.999.
        warmup: use a warm-up schedule (the one above, or EDM's with ``rampup_ratio``). Defaults to ``True``.
        rampup_ratio: EDM's half-life as a share of the updates so far; ``None`` (default) for ``(1 + n) / (10 + n)``.

    Attributes:
        module: a frozen copy holding the averaged weights (use it for sampling).
        num_updates: how many updates have been applied.

    Examples:
        >>> net = nn.Linear(3, 2)
        >>> ema = ExponentialMovingAverage(net, decay=0.99)
        >>> with torch.no_grad():
        ...     _ = net.weight.add_(1.0)
        >>> ema.update(net)
        >>> bool((ema.module.weight - net.weight).abs().max() > 0)
        True
    """

    def __init__(self, module: nn.Module, decay: float = 0.999, warmup: bool = True, rampup_ratio: float | None = None):
        super().__init__()
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), found {decay}.")
        self.decay = float(decay)
        self.warmup = bool(warmup)
        self.rampup_ratio = _check_ratio(rampup_ratio)
        self.module = copy.deepcopy(module).requires_grad_(False).eval()
        self.num_updates = 0

    def current_decay(self) -> float:
        """The decay the next update applies."""
        if not self.warmup:
            return self.decay
        if self.rampup_ratio is not None:
            return min(self.decay, 0.5 ** (1.0 / (self.rampup_ratio * (self.num_updates + 1))))
        return min(self.decay, (1 + self.num_updates) / (10 + self.num_updates))

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        """Moves the average towards ``module``'s current weights (same architecture as the copy)."""
        d = self.current_decay()
        ema_params = [p for p in self.module.parameters()]
        params = [p.detach() for p in module.parameters()]
        if len(ema_params) != len(params):
            raise ValueError(f"module has {len(params)} parameters, the average {len(ema_params)}.")
        torch._foreach_lerp_(ema_params, [p.to(e.dtype) for p, e in zip(params, ema_params)], 1.0 - d)
        for e, b in zip(self.module.buffers(), module.buffers()):
            e.copy_(b)
        self.num_updates += 1

    def get_extra_state(self) -> dict:
        return {
            "num_updates": self.num_updates,
            "decay": self.decay,
            "warmup": self.warmup,
            "rampup_ratio": self.rampup_ratio,
        }

    def set_extra_state(self, state: dict) -> None:
        self.num_updates = int(state["num_updates"])
        self.decay, self.warmup = float(state["decay"]), bool(state["warmup"])
        self.rampup_ratio = _check_ratio(state.get("rampup_ratio"))  # absent from checkpoints before it existed

    def forward(self, *args, **kwargs):
        """Calls the averaged module."""
        return self.module(*args, **kwargs)


def _check_ratio(ratio: float | None) -> float | None:
    if ratio is None:
        return None
    if not ratio > 0.0:
        raise ValueError(f"rampup_ratio must be > 0 (EDM: 0.05) or None, found {ratio}.")
    return float(ratio)
