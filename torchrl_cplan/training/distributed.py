"""Data-parallel training under ``torchrun``: process group set-up (gloo on CPU, nccl on CUDA) and checks.

Each process samples its own batches (its replay-buffer generator is seeded with ``seed + rank``), computes its
loss, and :class:`torch.nn.parallel.DistributedDataParallel` averages the gradients, so the weights stay identical
on every rank. Rank 0 alone logs, shows progress bars and writes checkpoints.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

__all__ = ["DistributedContext", "check_replicas", "init_distributed", "parameters_fingerprint"]


@dataclass
class DistributedContext:
    """Where this process stands: ``rank``, ``world_size``, ``local_rank`` and its ``device``."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def barrier(self) -> None:
        if self.enabled:
            dist.barrier()

    def close(self) -> None:
        if self.enabled and dist.is_initialized():
            dist.destroy_process_group()


def init_distributed(device: str = "auto") -> DistributedContext:
    """Initialises the process group when run by ``torchrun`` (``WORLD_SIZE > 1``) and picks the device.

    Args:
        device: ``"auto"`` (CUDA if available, else CPU), ``"cpu"``, ``"cuda"`` or ``"cuda:<i>"``. Under torchrun a
            CUDA device becomes ``cuda:<LOCAL_RANK>``.

    Examples:
        >>> init_distributed("cpu").world_size
        1
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"device={device!r} but CUDA is not available; use device=cpu.")
        if world_size > 1:
            dev = torch.device("cuda", local_rank)
        torch.cuda.set_device(dev)
    if world_size > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistributedContext(rank, world_size, local_rank, dev)


@torch.no_grad()
def parameters_fingerprint(module: torch.nn.Module) -> torch.Tensor:
    """A float64 vector ``[2]`` (sum and sum of squares of all parameters), cheap to compare across ranks."""
    flat = torch.cat([p.detach().double().flatten() for p in module.parameters()])
    return torch.stack([flat.sum(), (flat * flat).sum()])


def check_replicas(module: torch.nn.Module, ctx: DistributedContext, path: str | os.PathLike | None = None) -> list:
    """Gathers every rank's :func:`parameters_fingerprint`, writes them to ``path`` (rank 0) and raises a
    ``RuntimeError`` if the replicas' weights differ (data parallelism must keep them identical)."""
    from torchrl_cplan.provenance import write_json

    local = parameters_fingerprint(module).to(ctx.device)
    if not ctx.enabled:
        return [local.tolist()]
    gathered = [torch.zeros_like(local) for _ in range(ctx.world_size)]
    dist.all_gather(gathered, local)
    rows = [g.tolist() for g in gathered]
    if ctx.is_main and path is not None:
        write_json(path, {"world_size": ctx.world_size, "fingerprints": rows})
    if any(r != rows[0] for r in rows):
        raise RuntimeError(f"The {ctx.world_size} replicas' weights differ: {rows}.")
    return rows
