"""The VQ-VAE mode selector's loss, as a torchrl LossModule."""

from __future__ import annotations

from tensordict import TensorDict, TensorDictBase

from .. import keys
from ..modules.vqvae import VQVAEModeSelector
from .common import KeyedLoss, SelectorKeys

MS = keys.MODE_SELECTOR


class VQVAELoss(KeyedLoss):
    """``loss_reconstruction`` (MSE on standardised embeddings), ``loss_codebook`` and ``loss_commitment``
    (van den Oord et al.; the commitment weighted by the model's ``config.commitment``) of a
    :class:`~actaim2.modules.vqvae.VQVAEModeSelector`.

    Reads ``tensor_keys.obs_features`` and ``tensor_keys.task_embedding`` (:meth:`set_keys` changes them).

    Args:
        model: the VQ-VAE mode selector.

    Examples:
        >>> import torch
        >>> from actaim2.modules.vqvae import VQVAEConfig, VQVAEModeSelector
        >>> loss = VQVAELoss(VQVAEModeSelector(VQVAEConfig(num_views=2, obs_dim=8, embedding_dim=8, hidden=32)))
        >>> loss.set_keys(task_embedding=("custom", "z"))
        >>> loss.in_keys
        ['obs_features', ('custom', 'z')]
        >>> td = TensorDict({"obs_features": torch.randn(4, 2, 8), ("custom", "z"): torch.randn(4, 2, 8)}, [4])
        >>> list(loss(td).keys()) == loss.out_keys == ["loss_reconstruction", "loss_codebook", "loss_commitment"]
        True
    """

    _AcceptedKeys = default_keys = SelectorKeys
    tensor_keys: SelectorKeys
    model_keys = {"obs_features": keys.OBS_FEATURES, "task_embedding": keys.TASK_EMBEDDING}

    def __init__(self, model: VQVAEModeSelector):
        super().__init__()
        self.model = model
        self.out_keys = ["loss_reconstruction", "loss_codebook", "loss_commitment"]
        self._set_in_keys()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        inputs = self.model_input(tensordict)
        embedding = inputs.get(keys.TASK_EMBEDDING)
        out = self.model(inputs)
        z_e, z_q = out.get((MS, "z_e")), out.get((MS, "z_q"))
        target = self.model.direction(embedding)
        rec = (out.get((MS, "standardised_reconstruction")) - target).pow(2).mean()
        return TensorDict({"loss_reconstruction": rec, "loss_codebook": (z_q - z_e.detach()).pow(2).mean(),
                           "loss_commitment": self.model.config.commitment * (z_e - z_q.detach()).pow(2).mean()}, [])
