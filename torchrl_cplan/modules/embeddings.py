"""Conditioning embeddings: noise level, normalised return (with the null condition) and guidance scale."""

from __future__ import annotations

import math

import torch
from torch import nn

from torchrl_cplan._utils import check_trailing_shape


class FourierFeatures(nn.Module):
    """Random Fourier features ``[cos(2 pi x B), sin(2 pi x B)]`` of a scalar, ``B ~ N(0, scale^2)`` fixed.

    Args:
        out_dim: the feature size (even).
        scale: standard deviation of the frequencies (EDM's NCSN++ uses 16 for ``c_noise``).

    Examples:
        >>> FourierFeatures(16)(torch.rand(5)).shape
        torch.Size([5, 16])
    """

    def __init__(self, out_dim: int, scale: float = 16.0):
        super().__init__()
        if out_dim % 2:
            raise ValueError(f"out_dim must be even, found {out_dim}.")
        self.register_buffer("freqs", torch.randn(out_dim // 2) * scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x: [*B]`` -> ``[*B, out_dim]``."""
        angle = 2 * math.pi * x.unsqueeze(-1).to(self.freqs.dtype) * self.freqs
        return torch.cat([angle.cos(), angle.sin()], dim=-1)


class NoiseEmbedding(nn.Sequential):
    """``c_noise: [*B]`` -> ``[*B, dim]`` through Fourier features and an MLP."""

    def __init__(self, dim: int, scale: float = 16.0):
        super().__init__(FourierFeatures(dim, scale), nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))


class GuidanceEmbedding(nn.Sequential):
    """The student's guidance-scale input ``w: [*B]`` -> ``[*B, dim]``, zero at initialisation.

    The last projection is zero-initialised, so that adding this embedding to a teacher's noise embedding
    leaves the teacher's function unchanged (paper section 4.2; Latent Consistency Models' w-conditioning).
    """

    def __init__(self, dim: int, scale: float = 1.0):
        super().__init__(FourierFeatures(dim, scale), nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim))
        nn.init.zeros_(self[-1].weight)
        nn.init.zeros_(self[-1].bias)


class ReturnEmbedding(nn.Module):
    """The return condition ``R in [0, 1]: [*B, 1]`` -> ``c: [*B, dim]``, zero (the null condition) where dropped.

    The paper (section 4.1): "In cases where R(tau) is the empty set, the components of c are set to zero".

    Examples:
        >>> emb = ReturnEmbedding(8)
        >>> c = emb(torch.rand(3, 1), torch.tensor([False, True, False]), batch_shape=(3,))
        >>> bool((c[1] == 0).all())
        True
    """

    def __init__(self, dim: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(1, dim), nn.Mish(), nn.Linear(dim, 4 * dim), nn.Mish(), nn.Linear(4 * dim, dim)
        )
        self.dim = dim

    def forward(self, return_to_go: torch.Tensor | None, drop_mask: torch.Tensor | None, batch_shape) -> torch.Tensor:
        """Returns ``[*batch_shape, dim]``; ``return_to_go=None`` gives the null condition for every sample."""
        if return_to_go is None:
            return self.mlp[-1].bias.new_zeros(*batch_shape, self.dim)
        check_trailing_shape("return_to_go", return_to_go, (1,))
        if return_to_go.shape[:-1] != tuple(batch_shape):
            raise ValueError(f"return_to_go must have shape {[*batch_shape, 1]}, found {list(return_to_go.shape)}.")
        c = self.mlp(return_to_go)
        if drop_mask is not None:
            if drop_mask.shape != tuple(batch_shape):
                raise ValueError(f"drop_mask must have shape {list(batch_shape)}, found {list(drop_mask.shape)}.")
            c = torch.where(drop_mask.unsqueeze(-1), torch.zeros_like(c), c)
        return c
