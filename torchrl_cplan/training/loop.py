"""The gradient-step loop both training stages share, and the pieces of one update.

A stage supplies ``update() -> metrics`` (sample, loss, :func:`optimizer_step`, EMA / target updates) and what to
do at its logging and checkpoint cadence; :func:`gradient_steps` runs it with a progress bar, turns Ctrl-C or
SIGTERM into a clean stop between two steps (:class:`StopOnSignal`), reads the metrics off the device only when it
logs, and reports steps per second.

Examples:
    >>> net = torch.nn.Linear(2, 1)
    >>> optimizer, scheduler = make_optimizer(net.parameters(), lr=0.1, warmup_steps=0)
    >>> def update():
    ...     loss = net(torch.ones(4, 2)).pow(2).mean()
    ...     return {"train/loss": loss.detach(), "train/grad_norm": optimizer_step(loss, optimizer, scheduler)}
    >>> logged = []
    >>> step, interrupted = gradient_steps(update, step=0, total_steps=10, log_every=5,
    ...                                    on_log=lambda s, m: logged.append(s), progress=False)
    >>> step, interrupted, logged
    (10, False, [5, 10])
"""

from __future__ import annotations

import signal
import time
from typing import Callable, Iterable, Mapping

import torch

from torchrl_cplan.progress import progress_bar
from torchrl_cplan.provenance import cpu_features
from torchrl_cplan.training.state import warmup_schedule

__all__ = [
    "StopOnSignal",
    "Throughput",
    "autocast",
    "gradient_steps",
    "grad_norm_clip",
    "make_optimizer",
    "optimizer_step",
]


def make_optimizer(
    params: Iterable[torch.nn.Parameter],
    *,
    name: str = "adam",
    lr: float = 1e-4,
    weight_decay: float = 0.0,
    warmup_steps: int = 0,
    decay_steps: int | None = None,
    min_lr: float = 0.0,
) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """Adam (or AdamW) over the parameters that require grad, a linear warm-up and, with ``decay_steps``, a cosine
    decay to ``min_lr`` at that step: a schedule that ignores the run length (see :func:`warmup_schedule`)."""
    params = [p for p in params if p.requires_grad]
    if name == "adam":
        optimizer = torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)
    elif name == "adamw":
        optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    else:
        raise ValueError(f"optim.name must be 'adam' or 'adamw', found {name!r}.")
    return optimizer, warmup_schedule(optimizer, warmup_steps, decay_steps, min_lr)


def autocast(device: torch.device, enabled: bool):
    """bf16 autocast on CPU or CUDA when ``enabled`` (``train.amp``); a no-op otherwise."""
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=bool(enabled))


def native_bf16(device: torch.device | str) -> bool:
    """Whether ``device`` computes bf16 natively: AVX-512 BF16 or AMX on CPU, ``torch.cuda.is_bf16_supported()`` on
    CUDA. Elsewhere bf16 autocast is emulated (on a 2-core AVX-512 CPU without either, a teacher step ran at 0.55x
    float32's samples/s: docs/results.md, "Training throughput")."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if device.type == "cpu":
        features = cpu_features()
        return features["avx512_bf16"] or features["amx_tile"]
    return True


def grad_norm_clip(params: Iterable[torch.nn.Parameter], max_norm: float | None) -> torch.Tensor:
    """Clips the gradients' global norm to ``max_norm`` (``None`` or 0: no clipping); returns the norm before."""
    params = [p for p in params if p.grad is not None]
    if max_norm:
        return torch.nn.utils.clip_grad_norm_(params, max_norm)
    return torch.linalg.vector_norm(torch.stack([p.grad.detach().norm() for p in params]))


def optimizer_step(
    loss: torch.Tensor,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler | None = None,
    grad_clip: float | None = None,
) -> torch.Tensor:
    """``zero_grad``, ``backward``, gradient clipping, ``optimizer.step()`` and ``scheduler.step()``.

    Returns the gradient norm before clipping (a tensor: reading it is the caller's choice, and a device sync).
    """
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for group in optimizer.param_groups for p in group["params"]]
    grad_norm = grad_norm_clip(params, grad_clip)
    optimizer.step()
    if scheduler is not None:
        scheduler.step()
    return grad_norm


class StopOnSignal:
    """Turns the first Ctrl-C (SIGINT) or SIGTERM into a flag the loop checks between gradient steps.

    The loop then writes a checkpoint of a consistent state (never half a step) and stops; a second Ctrl-C
    interrupts at once. Checkpoints are written atomically, so the last one on disk is always whole.
    """

    def __init__(self):
        self.requested = False
        self._previous = {}

    def _handler(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handler)
            except ValueError:  # not the main thread
                pass
        return self

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        return False


class Throughput:
    """Steps per second since the previous call (the logging interval)."""

    def __init__(self, step: int):
        self.step, self.time = step, time.perf_counter()

    def __call__(self, step: int) -> float:
        now = time.perf_counter()
        rate = (step - self.step) / max(now - self.time, 1e-9)
        self.step, self.time = step, now
        return rate


def gradient_steps(
    update: Callable[[], Mapping[str, torch.Tensor | float]],
    *,
    step: int,
    total_steps: int,
    log_every: int,
    checkpoint_every: int | None = None,
    on_log: Callable[[int, dict[str, float]], None] | None = None,
    on_checkpoint: Callable[[int], None] | None = None,
    desc: str = "train",
    progress: bool = True,
    postfix: Iterable[str] = ("train/loss",),
) -> tuple[int, bool]:
    """Calls ``update()`` from ``step`` until ``total_steps`` or a stop signal; returns ``(step, interrupted)``.

    Every ``log_every`` steps (and at the last) the metrics ``update`` returned are read as floats, with
    ``time/steps_per_second``, and passed to ``on_log(step, metrics)``; the ``postfix`` ones go to the bar. Every
    ``checkpoint_every`` steps before the last, ``on_checkpoint(step)`` (the final checkpoint is the caller's,
    after the loop, interrupted or not).
    """
    throughput = Throughput(step)
    postfix = tuple(postfix)
    with (
        progress_bar(
            total=total_steps, initial=step, desc=desc, unit="step", disable=not progress, dynamic_ncols=True
        ) as bar,
        StopOnSignal() as stop,
    ):
        while step < total_steps and not stop.requested:
            metrics = update()
            step += 1
            bar.update(1)
            if step % log_every == 0 or step == total_steps:
                scalars = {name: float(value) for name, value in metrics.items()}
                scalars["time/steps_per_second"] = throughput(step)
                bar.set_postfix({name.split("/")[-1]: f"{scalars[name]:.4g}" for name in postfix if name in scalars})
                if on_log is not None:
                    on_log(step, scalars)
            if checkpoint_every and step % checkpoint_every == 0 and step < total_steps and on_checkpoint is not None:
                on_checkpoint(step)
    return step, stop.requested
