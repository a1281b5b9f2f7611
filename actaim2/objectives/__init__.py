"""Losses as torchrl LossModules."""

from .action_predictor import ActionPredictorLoss
from .gmvae import ModeSelectorLoss
from .vqvae import VQVAELoss

__all__ = ["ActionPredictorLoss", "ModeSelectorLoss", "VQVAELoss"]
