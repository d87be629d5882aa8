"""The temporal U-Net of Janner et al. (2022), as used by Decision Diffuser: ``x: [*B, L, obs_dim]`` -> same shape."""

from __future__ import annotations

import copy

import torch
from torch import nn
from torch.nn import functional as F

from torchrl_cplan._utils import check_trailing_shape
from torchrl_cplan.modules.embeddings import GuidanceEmbedding, NoiseEmbedding, ReturnEmbedding


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish over ``[B, channels, L]``."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int = 8):
        super().__init__(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )


class ResidualTemporalBlock(nn.Module):
    """Two conv blocks with the conditioning embedding added in between, and a residual connection."""

    def __init__(self, in_channels: int, out_channels: int, embed_dim: int, kernel_size: int = 5):
        super().__init__()
        self.block0 = Conv1dBlock(in_channels, out_channels, kernel_size)
        self.block1 = Conv1dBlock(out_channels, out_channels, kernel_size)
        self.embed = nn.Sequential(nn.Mish(), nn.Linear(embed_dim, out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: torch.Tensor, emb: torch.Tensor) -> torch.Tensor:
        """``x: [B, C_in, L]``, ``emb: [B, E]`` -> ``[B, C_out, L]``."""
        h = self.block0(x) + self.embed(emb).unsqueeze(-1)
        return self.block1(h) + self.residual(x)


class TemporalUnet(nn.Module):
    """Temporal U-Net over state sequences, conditioned on noise level, return and (optionally) guidance scale.

    The conditioning embedding is ``[noise_emb(c_noise) + guidance_emb(w), return_emb(R)]`` (Decision Diffuser
    concatenates the return embedding to the time embedding; the guidance scale is added to the time embedding
    through a zero-initialised projection). Any sequence length works: ``L`` is padded (by repeating the last
    state) up to a multiple of ``2 ** (len(dim_mults) - 1)`` inside and cropped back.

    Args:
        obs_dim: state size.
        dim: base channel count (multiple of 8, for GroupNorm(8)).
        dim_mults: channel multipliers per resolution (Decision Diffuser: (1, 4, 8); Diffuser: (1, 2, 4, 8)).
        kernel_size: temporal kernel size.
        return_conditioned: whether a return embedding is part of the condition.
        guidance_conditioned: whether the guidance scale w is an input (the consistency student).

    Examples:
        >>> net = TemporalUnet(obs_dim=11, dim=32, dim_mults=(1, 2, 4))
        >>> net(torch.randn(2, 40, 11), torch.zeros(2), return_to_go=torch.ones(2, 1)).shape
        torch.Size([2, 40, 11])
    """

    def __init__(
        self,
        obs_dim: int,
        dim: int = 32,
        dim_mults: tuple[int, ...] = (1, 2, 4),
        kernel_size: int = 5,
        return_conditioned: bool = True,
        guidance_conditioned: bool = False,
    ):
        super().__init__()
        dim_mults = tuple(int(m) for m in dim_mults)
        if obs_dim < 1 or dim < 8 or dim % 8 or not dim_mults:
            raise ValueError(
                f"Need obs_dim >= 1, dim a positive multiple of 8 and non-empty dim_mults, "
                f"found obs_dim={obs_dim}, dim={dim}, dim_mults={dim_mults}."
            )
        self.obs_dim = int(obs_dim)
        self.dim = int(dim)
        self.dim_mults = dim_mults
        self.kernel_size = int(kernel_size)
        self.return_conditioned = bool(return_conditioned)
        self.guidance_conditioned = False

        embed_dim = 2 * dim if return_conditioned else dim
        self.noise_embedding = NoiseEmbedding(dim)
        self.return_embedding = ReturnEmbedding(dim) if return_conditioned else None
        self.guidance_embedding = None

        dims = [obs_dim, *(dim * m for m in dim_mults)]
        in_out = list(zip(dims[:-1], dims[1:]))
        self.downs = nn.ModuleList()
        for i, (d_in, d_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.downs.append(
                nn.ModuleList(
                    [
                        ResidualTemporalBlock(d_in, d_out, embed_dim, kernel_size),
                        ResidualTemporalBlock(d_out, d_out, embed_dim, kernel_size),
                        nn.Identity() if last else nn.Conv1d(d_out, d_out, 3, stride=2, padding=1),
                    ]
                )
            )
        mid = dims[-1]
        self.mid = nn.ModuleList(
            [
                ResidualTemporalBlock(mid, mid, embed_dim, kernel_size),
                ResidualTemporalBlock(mid, mid, embed_dim, kernel_size),
            ]
        )
        self.ups = nn.ModuleList()
        for d_in, d_out in reversed(in_out[1:]):
            self.ups.append(
                nn.ModuleList(
                    [
                        ResidualTemporalBlock(2 * d_out, d_in, embed_dim, kernel_size),
                        ResidualTemporalBlock(d_in, d_in, embed_dim, kernel_size),
                        nn.ConvTranspose1d(d_in, d_in, 4, stride=2, padding=1),
                    ]
                )
            )
        self.final = nn.Sequential(Conv1dBlock(dim, dim, kernel_size), nn.Conv1d(dim, obs_dim, 1))
        if guidance_conditioned:
            self._add_guidance_embedding()

    @property
    def length_multiple(self) -> int:
        """Sequence lengths are padded internally to a multiple of this."""
        return 2 ** (len(self.dim_mults) - 1)

    def _add_guidance_embedding(self) -> None:
        device = self.noise_embedding[1].weight.device
        self.guidance_embedding = GuidanceEmbedding(self.dim).to(device)
        self.guidance_conditioned = True

    def with_guidance(self) -> "TemporalUnet":
        """A copy of this network that also takes the guidance scale w, equal to this one at initialisation."""
        if self.guidance_conditioned:
            return copy.deepcopy(self)
        student = copy.deepcopy(self)
        student._add_guidance_embedding()
        return student

    def embed(
        self,
        c_noise: torch.Tensor,
        return_to_go: torch.Tensor | None,
        drop_mask: torch.Tensor | None,
        guidance_scale: torch.Tensor | None,
    ) -> torch.Tensor:
        """The conditioning embedding ``[B, E]`` from ``c_noise: [B]``, ``return_to_go: [B, 1]``, masks, ``w: [B]``."""
        emb = self.noise_embedding(c_noise)
        if guidance_scale is not None:
            if self.guidance_embedding is None:
                raise ValueError(
                    "guidance_scale was given but this network has no guidance embedding "
                    "(build it with guidance_conditioned=True or with_guidance())."
                )
            emb = emb + self.guidance_embedding(guidance_scale)
        elif self.guidance_embedding is not None:
            raise ValueError("This network takes the guidance scale as input: pass guidance_scale.")
        if self.return_embedding is not None:
            emb = torch.cat([emb, self.return_embedding(return_to_go, drop_mask, c_noise.shape)], dim=-1)
        return emb

    def forward(
        self,
        x: torch.Tensor,
        c_noise: torch.Tensor,
        return_to_go: torch.Tensor | None = None,
        drop_mask: torch.Tensor | None = None,
        guidance_scale: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """``x: [*B, L, obs_dim]``, ``c_noise: [*B]``, ``return_to_go: [*B, 1]``, ``drop_mask: [*B]`` (bool),
        ``guidance_scale: [*B]`` -> ``[*B, L, obs_dim]``."""
        check_trailing_shape("x", x, (None, self.obs_dim))
        batch_shape, length = x.shape[:-2], x.shape[-2]
        if c_noise.shape != batch_shape:
            raise ValueError(f"c_noise must have shape {list(batch_shape)}, found {list(c_noise.shape)}.")

        for name, value, shape in (
            ("return_to_go", return_to_go, (*batch_shape, 1)),
            ("drop_mask", drop_mask, tuple(batch_shape)),
            ("guidance_scale", guidance_scale, tuple(batch_shape)),
        ):
            if value is not None and tuple(value.shape) != shape:
                raise ValueError(f"{name} must have shape {list(shape)}, found {list(value.shape)}.")
        emb = self.embed(
            c_noise.reshape(-1),
            None if return_to_go is None else return_to_go.reshape(-1, 1),
            None if drop_mask is None else drop_mask.reshape(-1),
            None if guidance_scale is None else guidance_scale.reshape(-1),
        )
        h = x.reshape(-1, length, self.obs_dim).transpose(1, 2)  # [B, obs_dim, L]
        pad = (-length) % self.length_multiple
        if pad:
            h = F.pad(h, (0, pad), mode="replicate")
        skips = []
        for block0, block1, down in self.downs:
            h = block1(block0(h, emb), emb)
            skips.append(h)
            h = down(h)
        for block in self.mid:
            h = block(h, emb)
        for block0, block1, up in self.ups:
            h = torch.cat([h, skips.pop()], dim=1)
            h = up(block1(block0(h, emb), emb))
        h = self.final(h)[..., :length]
        return h.transpose(1, 2).reshape(x.shape)
