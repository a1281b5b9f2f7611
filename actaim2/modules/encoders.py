"""Frozen multi-view image encoders for task embeddings.

- ``"vgg19"``: VGG-19's convolutional layers (no fully connected layers), global
  average pooled to 512 features per view. ImageNet weights are loaded from a
  local torchvision state dict (``vgg19-dcbb9e9d.pth``; see
  :mod:`actaim2.weights` for where it is looked for); without one the network
  is randomly initialised from a fixed seed and frozen, which is what runs on a
  machine that cannot download weights.
- ``"pixels"``: no weights at all: each view's RGB and depth area-downsampled to
  a small grid. Frozen by construction and exactly reproducible.

Any ``nn.Module`` mapping ``[N, 3, H, W]`` float images in [0, 1] (and
optionally depth ``[N, 1, H, W]``) to ``[N, D]`` features can be plugged into
:class:`MultiViewEncoder`.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F

from ..weights import find_vgg19_weights

_VGG19_CFG = [64, 64, "M", 128, 128, "M", 256, 256, 256, 256, "M", 512, 512, 512, 512, "M", 512, 512, 512, 512, "M"]
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class VGG19Features(nn.Module):
    """VGG-19 convolutional layers with torchvision's parameter names (``features.N.weight``), global
    average pooled to 512 features.

    Args:
        weights: a path to a torchvision VGG-19 state dict, ``"auto"`` (use one found
            locally, else random init), or None (random init).
        seed: seed of the random initialisation.
    """

    def __init__(self, weights: str | None = "auto", *, seed: int = 0):
        super().__init__()
        layers: list[nn.Module] = []
        c = 3
        for v in _VGG19_CFG:
            if v == "M":
                layers.append(nn.MaxPool2d(2, 2))
            else:
                layers += [nn.Conv2d(c, v, 3, padding=1), nn.ReLU(inplace=True)]
                c = v
        self.features = nn.Sequential(*layers)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))
        path = find_vgg19_weights() if weights == "auto" else weights
        if path:
            state = torch.load(path, map_location="cpu", weights_only=True)
            feats = {k: v for k, v in state.items() if k.startswith("features.")}
            expected = {k for k in self.state_dict() if k.startswith("features.")}
            if set(feats) != expected:
                missing = sorted(expected - set(feats))
                raise ValueError(f"{path}: not a VGG-19 state dict (missing {missing[:3]} ...)")
            self.load_state_dict(feats, strict=False)
            self.source = f"imagenet:{path}"
        else:
            g = torch.Generator().manual_seed(seed)
            for m in self.features:
                if isinstance(m, nn.Conv2d):
                    nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu", generator=g)
                    nn.init.zeros_(m.bias)
            self.source = f"random-init(seed={seed})"
        self.requires_grad_(False)
        self.eval()

    out_dim = 512

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None) -> torch.Tensor:
        return F.adaptive_avg_pool2d(self.features((rgb - self.mean) / self.std), 1).flatten(1)


class PixelEncoder(nn.Module):
    """Area-downsampled RGB and depth of a view, flattened (no weights).

    Args:
        size: grid side (default 16: 16 x 16 x (3 + 1) = 1024 features; depth in metres, colours in [0, 1]).
    """

    def __init__(self, size: int = 16):
        super().__init__()
        self.size = size
        self.source = f"pixels({size}x{size}, rgb+depth)"

    @property
    def out_dim(self) -> int:
        return 4 * self.size * self.size

    @property
    def grid(self) -> tuple[int, int, int]:
        """A view's features as an image: ``(channels, height, width)``, channels first (RGB, then depth)."""
        return 4, self.size, self.size

    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None) -> torch.Tensor:
        colour = F.adaptive_avg_pool2d(rgb, self.size)
        depth = F.adaptive_avg_pool2d(depth, self.size) if depth is not None else torch.zeros_like(colour[:, :1])
        return torch.cat([colour, depth], 1).flatten(1)


def pixel_grid(feature_dim: int) -> tuple[int, int, int]:
    """The ``(channels, height, width)`` of :class:`PixelEncoder` features of size ``feature_dim``
    (``4 * size * size``); a size no pixel encoder gives is a ValueError."""
    side = math.isqrt(feature_dim // 4) if feature_dim > 0 else 0
    if feature_dim <= 0 or 4 * side * side != feature_dim:
        raise ValueError(f"{feature_dim} features are not a PixelEncoder's grid (4 x size x size)")
    return 4, side, side


def make_image_encoder(name: str = "pixels", **kwargs) -> nn.Module:
    """``"pixels"``, ``"vgg19"`` (ImageNet weights when found locally, else random init) or ``"vgg19-random"``."""
    if name == "pixels":
        return PixelEncoder(**kwargs)
    if name == "vgg19":
        return VGG19Features("auto", **kwargs)
    if name == "vgg19-random":
        return VGG19Features(None, **kwargs)
    raise ValueError(f"unknown image encoder {name!r}; choose 'pixels', 'vgg19' or 'vgg19-random'")


def active_encoder_description() -> str:
    """What ``"vgg19"`` would use on this machine (for ``actaim2 doctor``)."""
    path = find_vgg19_weights()
    return f"vgg19 with ImageNet weights from {path}" if path else \
        "no local VGG-19 weights: 'vgg19' is random-init (seed 0); the default success filter uses 'pixels'"


class MultiViewEncoder(nn.Module):
    """Apply an image encoder to every view: rgb ``[B, V, H, W, 3]`` uint8 (+ depth) -> ``[B, V, D]``.

    Args:
        image_encoder: a module ``(rgb [N, 3, H, W] in [0, 1], depth [N, 1, H, W] or None) -> [N, D]``.
        chunk: views encoded per forward pass (bounds memory).
    """

    def __init__(self, image_encoder: nn.Module, *, chunk: int = 64):
        super().__init__()
        self.image_encoder = image_encoder
        self.chunk = chunk

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor, depth: torch.Tensor | None = None) -> torch.Tensor:
        lead = rgb.shape[:-3]
        x = rgb.reshape(-1, *rgb.shape[-3:]).permute(0, 3, 1, 2).float()
        x = x / 255.0 if not rgb.is_floating_point() else x
        d = None
        if depth is not None:
            d = depth.reshape(-1, *depth.shape[-3:]).permute(0, 3, 1, 2).float()
        outs = [self.image_encoder(x[i:i + self.chunk], None if d is None else d[i:i + self.chunk])
                for i in range(0, x.shape[0], self.chunk)]
        return torch.cat(outs).reshape(*lead, -1)
