"""The action predictor's loss, as a torchrl LossModule."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torch.nn import functional as F

from .. import keys
from ..modules.action_predictor import AP, ActionPredictor
from .common import KeyedLoss


def gaussian_heatmaps(pixels: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """Normalised Gaussian targets ``[B, V, S, S]`` centred at continuous pixel coordinates ``[B, V, 2]``."""
    c = torch.arange(size, device=pixels.device, dtype=torch.float32) + 0.5
    du = (c[None, None, None, :] - pixels[..., 0, None, None]) ** 2
    dv = (c[None, None, :, None] - pixels[..., 1, None, None]) ** 2
    h = torch.exp(-(du + dv) / (2 * sigma**2))
    return h / h.flatten(2).sum(-1)[..., None, None].clamp_min(1e-12)


class ActionPredictorLoss(KeyedLoss):
    """Cross-entropy of the heatmaps against Gaussian targets, of the rotation bins and of the gripper.

    Returns ``loss_heatmap``, ``loss_rotation`` and ``loss_gripper`` (batch means). The target key pose is
    read from the ``action`` key (``[B, 8]``: position, quaternion, gripper).

    Reads ``tensor_keys`` ``ortho_views``, ``task_embedding``, ``stage`` (the model's inputs) and ``action`` (the
    target); :meth:`set_keys` changes them.

    Args:
        model: the action predictor.

    Keyword Args:
        sigma: standard deviation of the Gaussian heatmap targets, pixels (default 1.5).

    Examples:
        >>> import torch
        >>> from actaim2.modules.action_predictor import ActionPredictor, ActionPredictorConfig, synthetic_keypose_data
        >>> cfg = ActionPredictorConfig(image_size=32, patch_size=8, embedding_dim=16, dim=32, view_layers=1,
        ...                             joint_layers=1)
        >>> loss = ActionPredictorLoss(ActionPredictor(cfg))
        >>> data = synthetic_keypose_data(2, config=cfg, scenes=1)
        >>> _ = data.rename_key_("action", ("expert", "keypose"))
        >>> loss.set_keys(action=("expert", "keypose"))
        >>> loss.in_keys
        ['ortho_views', 'task_embedding', 'stage', ('expert', 'keypose')]
        >>> out = loss(data)
        >>> list(out.keys()) == loss.out_keys == ["loss_heatmap", "loss_rotation", "loss_gripper"]
        True
    """

    @dataclass
    class _AcceptedKeys:
        """What the loss reads: views ``[B, V, 10, S, S]``, task embedding, stage ``[B]`` and target ``[B, 8]``."""

        ortho_views: NestedKey = keys.ORTHO_VIEWS
        task_embedding: NestedKey = keys.TASK_EMBEDDING
        stage: NestedKey = keys.STAGE
        action: NestedKey = keys.ACTION

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    model_keys = {"ortho_views": keys.ORTHO_VIEWS, "task_embedding": keys.TASK_EMBEDDING, "stage": keys.STAGE}

    def __init__(self, model: ActionPredictor, *, sigma: float = 1.5):
        super().__init__()
        self.model = model
        self.sigma = sigma
        self.out_keys = ["loss_heatmap", "loss_rotation", "loss_gripper"]
        self._set_in_keys()

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = self.model(self.model_input(tensordict))
        target = tensordict.get(self.tensor_keys.action)
        heat = td.get((AP, "heatmap_logits"))
        pix = self.model.views.point_to_pixel(target[:, None, :3])[:, 0]  # [B, V, 2]
        goal = gaussian_heatmaps(pix, heat.shape[-1], self.sigma)
        loss_heat = -(goal.flatten(2) * heat.flatten(2).log_softmax(-1)).sum(-1).mean()
        rot_t = self.model.rotation_to_bins(target[:, 3:7])
        rot = td.get((AP, "rotation_logits"))
        loss_rot = F.cross_entropy(rot.reshape(-1, rot.shape[-1]), rot_t.reshape(-1))
        loss_grip = F.cross_entropy(td.get((AP, "gripper_logits")), (target[:, 7] > 0.5).long())
        return TensorDict({"loss_heatmap": loss_heat, "loss_rotation": loss_rot, "loss_gripper": loss_grip}, [])
