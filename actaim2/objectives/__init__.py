"""Losses as torchrl LossModules."""

from .gmvae import ModeSelectorLoss

__all__ = ["ModeSelectorLoss"]
