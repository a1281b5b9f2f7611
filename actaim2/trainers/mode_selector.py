"""Training, loading and evaluating the CGMVAE mode selector (:class:`~actaim2.modules.ModeSelector`)."""

from __future__ import annotations

import dataclasses
import os

import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, set_interaction_type

from .. import keys
from ..modules.mode_selector import ModeSelector, ModeSelectorConfig, scene_labels
from ..objectives import ModeSelectorLoss
from .loop import TrainConfig, check_resumed, fit, make_logger, replace_checkpoint_model

#: where validation data hold their ground-truth mode (never read by a model)
MODE_LABEL = (keys.VALIDATION, "mode")


@torch.no_grad()
def init_clusters(model: ModeSelector, data: TensorDictBase, *, seed: int = 0, max_samples: int = 5000) -> None:
    """Fit a K-component Gaussian mixture to the posterior means of x and start the prior there."""
    from sklearn.mixture import GaussianMixture  # heavy to import: loaded by training alone

    cfg = model.config
    sub = data[: min(max_samples, data.shape[0])]
    device = next(model.parameters()).device
    with set_interaction_type(InteractionType.DETERMINISTIC):
        td = sub.select(keys.OBS_FEATURES, keys.TASK_EMBEDDING).to(device).clone(False)
        out = model.q_x(model.embedding_norm(model.obs_norm(td)))
    x = out.get((keys.MODE_SELECTOR, "x_loc")).flatten(1).cpu().double().numpy()
    gmm = GaussianMixture(cfg.num_clusters, covariance_type="diag", random_state=seed, reg_covar=1e-4).fit(x)
    means = torch.as_tensor(gmm.means_, dtype=torch.float32).reshape(cfg.num_clusters, cfg.num_views, cfg.x_dim)
    stds = torch.as_tensor(gmm.covariances_, dtype=torch.float32).sqrt().reshape_as(means)
    model.prior.module.init_from_mixture(means.to(device), stds.to(device))


def train_mode_selector(data: TensorDictBase, *, config: ModeSelectorConfig | None = None, train=None,
                        checkpoint=None, log_dir=None, coverage_weight: float = 1.0):
    """Fit a :class:`~actaim2.modules.ModeSelector` on ``data`` (``obs_features``, ``task_embedding``).

    Training has two phases, as VaDE: a warm-up (30 % of the steps) trains the encoder and decoder
    with x pulled to N(0, I); a Gaussian mixture fitted to the posterior means of x then initialises
    the per-cluster priors, and the full ELBO (Gumbel-softmax clusters, the temperature annealed from
    1.0 to 0.5 at a rate of 2e-3 per step) trains the rest, with the coverage term that ties every
    cluster's generation, for each observation seen several times, to one of its embeddings.

    Args:
        data: TensorDict ``[N]``.
        config: model sizes (default: inferred from ``data``'s shapes).
        train: a :class:`~actaim2.trainers.TrainConfig` (``steps`` counts both phases).
        checkpoint: path to write and resume from. A resumed run takes the checkpoint's model config; one
            cut off under another ``config`` (a field the checkpoint holds with another value) or another
            ``coverage_weight`` is refused, naming them.
        log_dir: where the CSV logger writes (None: no logging).
        coverage_weight: weight of the loss's term that makes every cluster generate one of each scene's
            modes (:class:`~actaim2.objectives.ModeSelectorLoss`; 0 leaves the plain ELBO).

    Returns:
        ``(model, history)``.
    """
    train = train or TrainConfig()
    V, Do = data.get(keys.OBS_FEATURES).shape[-2:]
    De = data.get(keys.TASK_EMBEDDING).shape[-1]
    given = config
    if config is None:
        config = ModeSelectorConfig(num_views=V, obs_dim=Do, embedding_dim=De)
    if (config.num_views, config.obs_dim, config.embedding_dim) != (V, Do, De):
        raise ValueError(f"config expects views/obs/embedding sizes {(config.num_views, config.obs_dim, config.embedding_dim)}, "
                         f"the data has {(V, Do, De)}")
    resumed_step = 0
    if checkpoint is not None and os.path.exists(checkpoint):
        saved = torch.load(checkpoint, map_location="cpu", weights_only=False)
        if saved.get("config"):
            if given is not None:  # a field the checkpoint holds with another value is refused, named
                check_resumed(checkpoint, "model config", saved["config"], config.to_dict())
            config = ModeSelectorConfig.from_dict(saved["config"])
        resumed_step = int(saved.get("step", 0))
    # the initialisation and the model's own draws (latents, Gumbel-softmax) follow train.seed, as the minibatches do
    torch.manual_seed(train.seed)
    model = ModeSelector(config)
    model.set_statistics(data)
    loss = ModeSelectorLoss(model, temperature=1.0, min_temperature=0.5, anneal_rate=2e-3, coverage_weight=coverage_weight)
    logger = make_logger(log_dir, "mode_selector")
    subset = data.select(keys.OBS_FEATURES, keys.TASK_EMBEDDING, keys.SAMPLE_WEIGHT, strict=False)
    warm = int(round(0.3 * train.steps))
    # a run cut off and resumed under another coverage weight is refused (fit names the field)
    options = dict(coverage_weight=float(coverage_weight))
    history: list[dict] = []
    if warm > 0 and resumed_step < warm:
        loss.warmup = True
        history = fit(model, loss, subset, config=dataclasses.replace(train, steps=warm), checkpoint=checkpoint,
                      logger=logger, model_config=config.to_dict(), loss_config=options)
        loss.warmup = False
        init_clusters(model, subset, seed=train.seed)
        if checkpoint is not None:  # the full phase starts from the initialised mixture
            replace_checkpoint_model(checkpoint, model)
    # with a checkpoint the step counter carries on from the warm-up; without, it restarts at 0 (the loss keeps
    # its own temperature schedule: the warm-up does not advance it)
    if train.steps > warm:
        phase = train if checkpoint is not None else dataclasses.replace(train, steps=train.steps - warm)
        full = fit(model, loss, subset, config=phase, checkpoint=checkpoint, logger=logger,
                   model_config=config.to_dict(), loss_config=options)
        history = full if checkpoint is not None else history + full
    return model, history


def load_mode_selector(checkpoint, map_location="cpu") -> ModeSelector:
    """Rebuild a trained :class:`~actaim2.modules.ModeSelector` from a checkpoint written by :func:`train_mode_selector`."""
    state = torch.load(checkpoint, map_location=map_location, weights_only=False)
    model = ModeSelector(ModeSelectorConfig.from_dict(state["config"]))
    model.load_state_dict(state["model"])
    return model.eval()


@torch.no_grad()
def evaluate_mode_selector(model: ModeSelector, data: TensorDictBase) -> dict:
    """Reconstruction error, how close generation stays to the data, and (validation only) NMI / ARI of the
    assigned clusters against ground-truth modes.

    For every scene (observations that coincide, :func:`~actaim2.modules.scene_labels`) with two different embeddings or
    more, each cluster's generated embedding (at the prior's mean) is measured against the scene's real
    ones: its distance to the nearest, over the median distance between the real ones (in the
    standardised embedding space). ``generation_offset`` is the median of those ratios over scenes and
    clusters, ``generation_offset_max`` the largest. No label is read. (why: docs/experiments/mode-selector.md)
    """
    model.eval()
    with set_interaction_type(InteractionType.DETERMINISTIC):
        out = model.inference(data.select(keys.OBS_FEATURES, keys.TASK_EMBEDDING).clone(False))
    rec = out.get(keys.GENERATED_EMBEDDING)
    eps = data.get(keys.TASK_EMBEDDING)
    clusters = out.get((keys.MODE_SELECTOR, "cluster_logits")).argmax(-1)
    res = {
        "n": int(data.shape[0]),
        "reconstruction_mse": float(((rec - eps) ** 2).mean()),
        "relative_reconstruction_error": float((rec - eps).norm() / eps.norm().clamp_min(1e-12)),
        "clusters_used": int(clusters.unique().numel()),
    }
    norm = model.embedding_norm.module
    std_eps = norm(eps.float()).flatten(1)
    label = scene_labels(model.obs_norm.module(data.get(keys.OBS_FEATURES).float()), tolerance=0.01)
    ratios = []
    for i in torch.unique(label):
        real = torch.unique(std_eps[label == i], dim=0)
        if len(real) < 2:
            continue
        spread = torch.pdist(real).median().clamp_min(1e-12)
        first = data.get(keys.OBS_FEATURES)[i : i + 1].float()  # a scene's label is its first sample's index
        gen = norm(model.generate_all(first, sample=False)[0]).flatten(1)
        ratios.append(torch.cdist(gen, real).amin(1) / spread)
    if ratios:
        r = torch.cat(ratios)
        res["generation_offset"] = float(r.median())
        res["generation_offset_max"] = float(r.max())
    if data.get(MODE_LABEL, None) is not None:
        res.update(cluster_label_scores(data, clusters))
    return res


def cluster_label_scores(data: TensorDictBase, clusters: torch.Tensor) -> dict:
    """Validation only: ``nmi`` and ``ari`` of a mode selector's ``clusters`` ``[N]`` of ``data`` against its
    ground-truth modes under :data:`MODE_LABEL`. The CGMVAE's and the VQ-VAE's evaluations share it."""
    from sklearn.metrics import adjusted_rand_score, normalized_mutual_info_score  # heavy, as above

    modes = data.get(MODE_LABEL).reshape(-1).cpu().numpy()
    c = clusters.reshape(-1).cpu().numpy()
    return {"nmi": float(normalized_mutual_info_score(modes, c)), "ari": float(adjusted_rand_score(modes, c))}
