"""Models: the image encoders, the mode selectors (CGMVAE, VQ-VAE baseline), the action predictor, the policy."""

from .action_predictor import (
    ActionPredictor,
    ActionPredictorConfig,
    load_action_predictor,
    train_action_predictor,
)
from .contact_graspnet import ContactGraspNet
from .encoders import (
    MultiViewEncoder,
    PixelEncoder,
    VGG19Features,
    active_encoder_description,
    make_image_encoder,
)
from .mode_selector import (
    ModeSelector,
    ModeSelectorConfig,
    evaluate_mode_selector,
    load_mode_selector,
    scene_labels,
    train_mode_selector,
)
from .policy import ActAIM2Policy
from .vqvae import (
    VQVAEConfig,
    VQVAEModeSelector,
    load_vqvae_mode_selector,
    train_vqvae_mode_selector,
)

__all__ = [
    "ActAIM2Policy",
    "ActionPredictor",
    "ActionPredictorConfig",
    "ContactGraspNet",
    "ModeSelector",
    "ModeSelectorConfig",
    "MultiViewEncoder",
    "PixelEncoder",
    "VGG19Features",
    "VQVAEConfig",
    "VQVAEModeSelector",
    "active_encoder_description",
    "evaluate_mode_selector",
    "load_action_predictor",
    "load_mode_selector",
    "load_vqvae_mode_selector",
    "make_image_encoder",
    "scene_labels",
    "train_action_predictor",
    "train_mode_selector",
    "train_vqvae_mode_selector",
]
