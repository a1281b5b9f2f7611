"""Losses as torchrl LossModules."""

from .action_predictor import ActionPredictorLoss
from .gmvae import ModeSelectorLoss

__all__ = ["ActionPredictorLoss", "ModeSelectorLoss"]
