"""Small building blocks shared by the networks."""

from __future__ import annotations

import math
from dataclasses import asdict, fields

import torch
from torch import nn
from torch.nn import functional as F


class ConfigDict:
    """``to_dict`` / ``from_dict`` (its inverse, for a checkpoint's config) of a dataclass config."""

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        """The config ``d`` describes; a ValueError names any field this version does not have (a checkpoint
        written by an older or newer actaim2) instead of a bare TypeError."""
        check_config_fields(cls, d)
        return cls(**d)


def check_config_fields(cls, d: dict) -> None:
    """ValueError naming the keys of ``d`` that are not fields of the dataclass ``cls``."""
    if unknown := sorted(set(d) - {f.name for f in fields(cls)}):
        raise ValueError(f"a {cls.__name__} with fields this actaim2 does not have ({', '.join(unknown)}): the "
                         "checkpoint was written by another version of actaim2; train it again")


def positive_scale(raw: torch.Tensor, *, minimum: float = 1e-3) -> torch.Tensor:
    """A strictly positive scale from an unconstrained network output."""
    return F.softplus(raw) + minimum


def direction_and_log_size(v: torch.Tensor, *, eps: float = 1e-6) -> tuple[torch.Tensor, torch.Tensor]:
    """``v`` ``[..., D]`` over its root mean square along the last dimension, and the log of that size
    ``[...]`` (sizes under ``eps`` count as ``eps``: a zero vector stays zero, its size ``log(eps)``)."""
    rms = v.pow(2).mean(-1, keepdim=True).sqrt().clamp_min(eps)
    return v / rms, rms.log().squeeze(-1)


@torch.no_grad()
def standardisation(values: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean, scale)`` that standardise ``values`` ``[N, ...]``: the per-element mean over the N samples,
    and one scale, their std averaged over the elements (1 for a single sample, which has no spread)."""
    spread = values.std(0).mean() if values.shape[0] > 1 else torch.ones((), dtype=values.dtype, device=values.device)
    return values.mean(0), spread.clamp_min(1e-8)


class ResidualBlock(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1 = nn.Linear(dim, dim)
        self.fc2 = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(F.gelu(self.fc1(self.norm(x))))


class ResidualMLP(nn.Module):
    """``in_dim -> hidden -> (depth residual blocks) -> out_dim``."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 128, depth: int = 2):
        super().__init__()
        self.inp = nn.Linear(in_dim, hidden)
        self.blocks = nn.Sequential(*[ResidualBlock(hidden) for _ in range(depth)])
        self.out = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.out(self.blocks(self.inp(x)))


def check_spatial_grid(decoder: str, decoders: tuple[str, ...], grid, obs_dim: int,
                       embedding_dim: int) -> tuple[int, int, int] | None:
    """A config's ``spatial_grid`` as a tuple (None stays None): ``(channels, height, width)`` whose product is
    both ``obs_dim`` and ``embedding_dim``. A ``decoder`` not among ``decoders``, or ``"spatial"`` without a
    grid, is a ValueError too."""
    if decoder not in decoders:
        raise ValueError(f"unknown decoder {decoder!r}; choose one of {decoders}")
    if grid is None:
        if decoder == "spatial":
            raise ValueError("decoder='spatial' needs spatial_grid, the (channels, height, width) of a view's features")
        return None
    grid = tuple(int(v) for v in grid)
    if len(grid) != 3 or not math.prod(grid) == obs_dim == embedding_dim:
        raise ValueError(f"spatial_grid {grid} must be (channels, height, width) whose product is "
                         f"both obs_dim ({obs_dim}) and embedding_dim ({embedding_dim})")
    return grid


class SpatialDecoder(nn.Module):
    """A decoder of per-view changes on each view's image grid: convolutions over the observation,
    modulated by a latent.

    For features that are an image grid (:class:`~actaim2.modules.encoders.PixelEncoder`: a view's
    downsampled RGB and depth), whose task embedding is the change of that grid: a trunk of 3 x 3
    convolutions reads the view's raw features and each pixel's coordinates, the latent scales and shifts
    the trunk's channels (FiLM), and two more convolutions write the change at every pixel. A learned
    per-view, per-pixel offset holds what is the same for every sample; ``extra`` more outputs per view
    (a log size) come from the latent and the trunk's pooled features
    (why: docs/experiments/mode-selector.md).

    Args:
        grid: ``(channels, height, width)`` of a view's features, channels first.
        num_views: views V.
        latent_dim: size of the latent of each view.
        hidden: width of the latent's networks.
        channels: width of the convolutions.
        extra: outputs per view after the grid's.

    Reads a latent ``[..., V, latent_dim]`` and the raw features ``[..., V, C * H * W]``; returns
    ``[..., V, C * H * W + extra]``.

    Examples:
        >>> dec = SpatialDecoder((4, 8, 8), num_views=2, latent_dim=3, extra=1)
        >>> dec(torch.randn(5, 2, 3), torch.rand(5, 2, 256)).shape
        torch.Size([5, 2, 257])
    """

    def __init__(self, grid: tuple[int, int, int], *, num_views: int, latent_dim: int, hidden: int = 128,
                 channels: int = 32, extra: int = 0):
        super().__init__()
        self.grid = C, H, W = tuple(int(v) for v in grid)
        ch = channels
        self.trunk = nn.Sequential(nn.Conv2d(C + 2, ch, 3, padding=1), nn.GroupNorm(1, ch), nn.GELU(),
                                   nn.Conv2d(ch, ch, 3, padding=1), nn.GELU(),
                                   nn.Conv2d(ch, ch, 3, padding=2, dilation=2), nn.GELU())
        self.view_embed = nn.Parameter(torch.zeros(num_views, latent_dim))
        self.film = nn.Sequential(nn.Linear(latent_dim, hidden), nn.GELU(), nn.Linear(hidden, 2 * ch))
        self.head = nn.Sequential(nn.Conv2d(ch, ch, 3, padding=1), nn.GELU(), nn.Conv2d(ch, C, 3, padding=1))
        self.offset = nn.Parameter(torch.zeros(num_views, C * H * W))
        # (named for the log size it gives the mode selector)
        self.size = nn.Sequential(nn.Linear(latent_dim + ch, hidden), nn.GELU(), nn.Linear(hidden, extra)) \
            if extra else None
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, H), torch.linspace(-1, 1, W), indexing="ij")
        self.register_buffer("coords", torch.stack([ys, xs]), persistent=False)

    def forward(self, latent: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        C, H, W = self.grid
        lead, V = latent.shape[:-2], latent.shape[-2]
        latent = latent + self.view_embed
        grid = obs.expand(*lead, *obs.shape[-2:]).reshape(-1, C, H, W)
        n = grid.shape[0]
        # the trunk reads the observation only: run it once per distinct view (a batch holds few scenes)
        views, index = torch.unique(grid.reshape(n, -1), dim=0, return_inverse=True)
        views = views.reshape(-1, C, H, W)
        h = self.trunk(torch.cat([views, self.coords.expand(len(views), 2, H, W)], 1))[index]
        gamma, beta = self.film(latent.reshape(n, -1)).chunk(2, -1)
        out = self.head(h * (1 + gamma[..., None, None]) + beta[..., None, None]).reshape(*lead, V, -1) + self.offset
        if self.size is not None:
            more = self.size(torch.cat([latent.reshape(n, -1), h.mean((-1, -2))], -1)).reshape(*lead, V, -1)
            out = torch.cat([out, more], -1)
        return out
