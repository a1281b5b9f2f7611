"""Training, loading and evaluating the action predictor (:class:`~actaim2.modules.ActionPredictor`)."""

from __future__ import annotations

import os

import torch
from tensordict import TensorDictBase

from .. import keys
from ..envs.transforms import RandomViewShift
from ..modules.action_predictor import ActionPredictor, ActionPredictorConfig
from ..objectives import ActionPredictorLoss
from .loop import TrainConfig, fit, make_logger


def load_action_predictor(checkpoint: str | os.PathLike, map_location="cpu") -> ActionPredictor:
    """The predictor trained into ``checkpoint`` (:func:`train_action_predictor`'s), in eval mode."""
    state = torch.load(checkpoint, map_location=map_location, weights_only=False)
    model = ActionPredictor(ActionPredictorConfig.from_dict(state["config"]))
    model.load_state_dict(state["model"])
    return model.eval()


def train_action_predictor(data: TensorDictBase, *, config: ActionPredictorConfig, train=None, checkpoint=None,
                           log_dir=None, shift: int = 0):
    """Fit an :class:`ActionPredictor` on ``data`` (``ortho_views``, ``task_embedding``, ``stage``, ``action``).

    ``shift``: each minibatch's samples move, views and key pose together, by up to this many voxels
    along each axis (:class:`~actaim2.envs.transforms.RandomViewShift`, seeded from ``train.seed``;
    0, the default: as they are). A ``checkpoint`` that exists is resumed with its own model config;
    resuming it under another ``shift`` is refused, naming it (:class:`~actaim2.trainers.ResumeRefused`).
    The heatmaps' Gaussian targets have a sigma of 1.5 pixels (:class:`~actaim2.objectives.ActionPredictorLoss`).

    Returns ``(model, history)``.
    """
    if checkpoint is not None and os.path.exists(checkpoint):
        config = ActionPredictorConfig.from_dict(torch.load(checkpoint, map_location="cpu", weights_only=False)["config"])
    train = train or TrainConfig()
    torch.manual_seed(train.seed)  # the initialisation, as the minibatches, follows train.seed
    model = ActionPredictor(config)
    model.set_rotation_vocabulary(data)
    loss = ActionPredictorLoss(model)
    sel = data.select(keys.ORTHO_VIEWS, keys.TASK_EMBEDDING, keys.STAGE, keys.ACTION, keys.SAMPLE_WEIGHT, strict=False)
    augment = RandomViewShift(model.views, max_shift=shift, seed=train.seed) if shift else None
    history = fit(model, loss, sel, config=train, checkpoint=checkpoint,
                  logger=make_logger(log_dir, "action_predictor"), model_config=config.to_dict(), transform=augment,
                  loss_config={"shift": int(shift)})
    return model, history


@torch.no_grad()
def evaluate_action_predictor(model: ActionPredictor, data: TensorDictBase, *, batch_size: int = 64) -> dict:
    """Position error, rotation-bin and gripper accuracy of predicted key poses against ``"action"``."""
    model.eval()
    errs, rot_ok, grip_ok = [], [], []
    for i in range(0, data.shape[0], batch_size):
        b = data[i:i + batch_size]
        pred = model.predict_keypose(b)
        tgt = b.get(keys.ACTION)
        errs.append((pred[:, :3] - tgt[:, :3]).norm(dim=-1))
        pb, tb = model.rotation_to_bins(pred[:, 3:7]), model.rotation_to_bins(tgt[:, 3:7])
        d = (pb - tb).abs()
        d = torch.minimum(d, model.config.rotation_bins - d)  # angles wrap
        rot_ok.append((d <= 1).all(-1))
        grip_ok.append(pred[:, 7] == (tgt[:, 7] > 0.5).float())
    err = torch.cat(errs)
    return {"n": int(data.shape[0]), "position_error_mean_m": float(err.mean()), "position_error_max_m": float(err.max()),
            "within_1cm": float((err <= 0.01).float().mean()), "rotation_within_one_bin": float(torch.cat(rot_ok).float().mean()),
            "gripper_accuracy": float(torch.cat(grip_ok).float().mean())}
