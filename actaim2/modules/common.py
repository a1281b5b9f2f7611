"""Small building blocks shared by the networks."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F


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
