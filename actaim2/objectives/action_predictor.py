"""The action predictor's loss, as a torchrl LossModule."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch.nn import functional as F
from torchrl.objectives import LossModule

from .. import keys
from ..modules.action_predictor import AP, ActionPredictor


def gaussian_heatmaps(pixels: torch.Tensor, size: int, sigma: float) -> torch.Tensor:
    """Normalised Gaussian targets ``[B, V, S, S]`` centred at continuous pixel coordinates ``[B, V, 2]``."""
    c = torch.arange(size, device=pixels.device, dtype=torch.float32) + 0.5
    du = (c[None, None, None, :] - pixels[..., 0, None, None]) ** 2
    dv = (c[None, None, :, None] - pixels[..., 1, None, None]) ** 2
    h = torch.exp(-(du + dv) / (2 * sigma**2))
    return h / h.flatten(2).sum(-1)[..., None, None].clamp_min(1e-12)


class ActionPredictorLoss(LossModule):
    """Cross-entropy of the heatmaps against Gaussian targets, of the rotation bins and of the gripper.

    Returns ``loss_heatmap``, ``loss_rotation`` and ``loss_gripper`` (batch means).
    The target key pose is read from ``"action"`` (``[B, 8]``: position, quaternion, gripper).

    Args:
        model: the action predictor.
        sigma: standard deviation of the Gaussian heatmap targets, pixels (default 1.5).
    """

    def __init__(self, model: ActionPredictor, *, sigma: float = 1.5):
        super().__init__()
        self.model = model
        self.sigma = sigma

    @property
    def in_keys(self):
        return [*self.model.net.in_keys, keys.ACTION]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"ActionPredictorLoss needs {missing} in the tensordict")
        td = self.model(tensordict.select(*self.model.net.in_keys).clone(False))
        target = tensordict.get(keys.ACTION)
        heat = td.get((AP, "heatmap_logits"))
        pix = self.model.views.point_to_pixel(target[:, None, :3])[:, 0]  # [B, V, 2]
        goal = gaussian_heatmaps(pix, heat.shape[-1], self.sigma)
        loss_heat = -(goal.flatten(2) * heat.flatten(2).log_softmax(-1)).sum(-1).mean()
        rot_t = self.model.rotation_to_bins(target[:, 3:7])
        rot = td.get((AP, "rotation_logits"))
        loss_rot = F.cross_entropy(rot.reshape(-1, rot.shape[-1]), rot_t.reshape(-1))
        loss_grip = F.cross_entropy(td.get((AP, "gripper_logits")), (target[:, 7] > 0.5).long())
        return TensorDict({"loss_heatmap": loss_heat, "loss_rotation": loss_rot, "loss_gripper": loss_grip}, [])
