"""Training, saving, loading and evaluating the models: the shared loop (:func:`fit`) and one module per model.

- :mod:`actaim2.trainers.loop`: :func:`fit` (CPU or CUDA, DDP under torchrun, resumable checkpoints),
  :class:`TrainConfig`, the checkpoint helpers.
- :mod:`actaim2.trainers.mode_selector`, :mod:`~actaim2.trainers.vqvae`, :mod:`~actaim2.trainers.action_predictor`:
  ``train_*`` (returns ``(model, history)``), ``load_*`` (a checkpoint ``train_*`` wrote, in eval mode) and
  ``evaluate_*`` (a dict of metrics) for each of :mod:`actaim2.modules`' networks.
"""

from .action_predictor import (
    evaluate_action_predictor,
    load_action_predictor,
    train_action_predictor,
)
from .loop import (
    ResumeRefused,
    TrainConfig,
    check_resumed,
    checkpoint_step,
    fit,
    make_logger,
    replace_checkpoint_model,
    save_checkpoint,
)
from .mode_selector import evaluate_mode_selector, load_mode_selector, train_mode_selector
from .vqvae import evaluate_vqvae_mode_selector, load_vqvae_mode_selector, train_vqvae_mode_selector

__all__ = [
    "ResumeRefused", "TrainConfig", "check_resumed", "checkpoint_step", "evaluate_action_predictor",
    "evaluate_mode_selector", "evaluate_vqvae_mode_selector", "fit", "load_action_predictor",
    "load_mode_selector", "load_vqvae_mode_selector", "make_logger", "replace_checkpoint_model",
    "save_checkpoint", "train_action_predictor", "train_mode_selector", "train_vqvae_mode_selector"
]
