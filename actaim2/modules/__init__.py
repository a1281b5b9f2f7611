"""Models: the image encoders, the mode selectors (CGMVAE, VQ-VAE baseline), the action predictor, the policy.

Training, loading and evaluating them: :mod:`actaim2.trainers`.
"""

from .action_predictor import ActionPredictor, ActionPredictorConfig
from .contact_graspnet import ContactGraspNet
from .encoders import (
    MultiViewEncoder,
    PixelEncoder,
    VGG19Features,
    active_encoder_description,
    make_image_encoder,
)
from .mode_selector import ModeSelector, ModeSelectorConfig, scene_labels
from .policy import ActAIM2Policy
from .vqvae import VQVAEConfig, VQVAEModeSelector

__all__ = [
    "ActAIM2Policy", "ActionPredictor", "ActionPredictorConfig", "ContactGraspNet", "ModeSelector",
    "ModeSelectorConfig", "MultiViewEncoder", "PixelEncoder", "VGG19Features", "VQVAEConfig",
    "VQVAEModeSelector", "active_encoder_description", "make_image_encoder", "scene_labels"
]
