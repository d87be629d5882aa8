"""What an exact resume needs besides weights and optimisers: every random number generator, and the warm-up.

A trainer that restores the weights, the optimiser, the scheduler, the step and the states returned by
:func:`capture_rng_state` right before its next gradient step continues bit for bit (on CPU) as if never stopped.
"""

from __future__ import annotations

import math
import random
from typing import Mapping

import numpy as np
import torch

__all__ = ["capture_rng_state", "restore_rng_state", "warmup_schedule"]


def capture_rng_state(generators: Mapping[str, torch.Generator] | None = None) -> dict:
    """The states of the torch (CPU and CUDA), numpy and python generators, and of ``generators`` (by name).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> state = capture_rng_state({"replay_buffer": g})
        >>> a = torch.rand(2, generator=g); restore_rng_state(state, {"replay_buffer": g})
        >>> torch.equal(a, torch.rand(2, generator=g))
        True
    """
    state = {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
        "generators": {name: g.get_state() for name, g in (generators or {}).items()},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping, generators: Mapping[str, torch.Generator] | None = None) -> None:
    """Restores what :func:`capture_rng_state` captured; a named generator missing from ``state`` is an error."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
    for name, g in (generators or {}).items():
        if name not in state["generators"]:
            raise KeyError(
                f"The checkpoint holds no state for the generator {name!r} (found {sorted(state['generators'])})."
            )
        g.set_state(state["generators"][name])


def warmup_schedule(
    optimizer: torch.optim.Optimizer, warmup_steps: int, decay_steps: int | None = None, min_lr: float = 0.0
) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warm-up from ``lr / warmup_steps`` to ``lr`` over ``warmup_steps`` steps, then constant or, with
    ``decay_steps``, a cosine from ``lr`` at the end of the warm-up to ``min_lr`` at step ``decay_steps`` (and
    ``min_lr`` after it).

    The schedule is fixed by these arguments, not by the run's total length, so that a run cut in two and resumed
    (or extended in chunks) follows the same learning rates as an uninterrupted one.
    """
    warmup_steps = max(int(warmup_steps), 0)
    if decay_steps is not None and int(decay_steps) <= warmup_steps:
        raise ValueError(f"decay_steps ({decay_steps}) must exceed warmup_steps ({warmup_steps}).")
    base = [group["lr"] for group in optimizer.param_groups]
    floor = [min(float(min_lr) / lr, 1.0) if lr > 0 else 0.0 for lr in base]

    def factor(step: int, floor: float) -> float:
        if warmup_steps and step + 1 < warmup_steps:
            return (step + 1) / warmup_steps
        if decay_steps is None:
            return 1.0
        progress = min((step + 1 - warmup_steps) / (int(decay_steps) - warmup_steps), 1.0)  # step + 1 >= warmup
        return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))

    return torch.optim.lr_scheduler.LambdaLR(optimizer, [lambda step, f=f: factor(step, f) for f in floor])
