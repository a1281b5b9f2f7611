"""Training, loading and evaluating the VQ-VAE mode selector (:class:`~actaim2.modules.VQVAEModeSelector`)."""

from __future__ import annotations

import dataclasses
import os

import torch
from tensordict import TensorDictBase

from .. import keys
from ..modules.vqvae import MS, VQVAEConfig, VQVAEModeSelector
from ..objectives import VQVAELoss
from .loop import TrainConfig, checkpoint_step, fit, make_logger, replace_checkpoint_model
from .mode_selector import MODE_LABEL, cluster_label_scores


def train_vqvae_mode_selector(data: TensorDictBase, *, config: VQVAEConfig | None = None, train=None,
                              checkpoint=None, log_dir=None):
    """Fit a :class:`VQVAEModeSelector` on ``obs_features`` / ``task_embedding``; returns ``(model, history)``.

    The codebook starts from K-means of the encoder's latents after a short
    warm-up (10 % of the steps), which keeps every code in use. With ``checkpoint``, the
    step count runs on through both phases (a finished run's checkpoint holds ``train.steps``)
    and a run cut off in either resumes where it was.
    """
    from sklearn.cluster import KMeans  # heavy to import: loaded by training alone

    train = train or TrainConfig()
    V, Do = data.get(keys.OBS_FEATURES).shape[-2:]
    De = data.get(keys.TASK_EMBEDDING).shape[-1]
    config = config or VQVAEConfig(num_views=V, obs_dim=Do, embedding_dim=De)
    torch.manual_seed(train.seed)  # the codebook's initialisation decides much: make it reproducible
    model = VQVAEModeSelector(config)
    model.direction.set_statistics(data.get(keys.TASK_EMBEDDING).float())
    loss = VQVAELoss(model)
    subset = data.select(keys.OBS_FEATURES, keys.TASK_EMBEDDING, keys.SAMPLE_WEIGHT, strict=False)
    logger = make_logger(log_dir, "vqvae")
    warm = max(1, train.steps // 10)
    history: list[dict] = []
    if checkpoint_step(checkpoint) < warm:
        history = fit(model, loss, subset, config=dataclasses.replace(train, steps=warm), checkpoint=checkpoint,
                      logger=logger, model_config=config.to_dict())
        with torch.no_grad():
            z = model(subset.clone(False)).get((MS, "z_e")).cpu().numpy()
        K = min(config.num_clusters, len(z))
        centres = KMeans(K, n_init=4, random_state=train.seed).fit(z).cluster_centers_
        with torch.no_grad():
            model.codebook.weight[:K] = torch.as_tensor(centres, dtype=torch.float32)
        if checkpoint is not None:  # the second phase starts from the K-means codebook
            replace_checkpoint_model(checkpoint, model)
    # with a checkpoint the step counter carries on from the warm-up; without, the second phase counts from 0
    phase = train if checkpoint is not None else dataclasses.replace(train, steps=train.steps - warm)
    rest = fit(model, loss, subset, config=phase, checkpoint=checkpoint, logger=logger, model_config=config.to_dict())
    history = rest if checkpoint is not None else history + rest
    return model.eval(), history


def load_vqvae_mode_selector(checkpoint: str | os.PathLike, map_location="cpu") -> VQVAEModeSelector:
    state = torch.load(checkpoint, map_location=map_location, weights_only=False)
    model = VQVAEModeSelector(VQVAEConfig.from_dict(state["config"]))
    model.load_state_dict(state["model"])
    return model.eval()


def evaluate_vqvae_mode_selector(model: VQVAEModeSelector, data: TensorDictBase) -> dict:
    """The VQ-VAE's clusters against the ground-truth modes (validation only), as
    :func:`~actaim2.trainers.evaluate_mode_selector` scores the CGMVAE's: ``n``,
    ``clusters_used``, ``nmi`` and ``ari``."""
    if data.get(MODE_LABEL, None) is None:
        raise KeyError(f"evaluate_vqvae_mode_selector needs the validation labels {MODE_LABEL!r}")
    c = model.assign(data)
    return {"n": int(len(c)), "clusters_used": int(c.unique().numel()),
            **cluster_label_scores(data, c)}
