"""A VQ-VAE mode selector: the paper's comparison for the conditional GMVAE.

The encoder maps (z, O) to a latent, which snaps to the nearest of K codebook
vectors (straight-through gradients); the decoder maps (code, O) back to z. As the
CGMVAE, the model works on each view's direction and log size, standardised with the
training data (:class:`~actaim2.modules.mode_selector.DirectionStandardise`;
why: docs/experiments/mode-selector.md).
A cluster is a codebook entry: :meth:`VQVAEModeSelector.generate` decodes
code k with the observation. It has the :class:`~actaim2.modules.mode_selector.ModeSelector`'s
interface (``generate``, ``generate_all``, ``assign``), so a policy takes either.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn

from .. import keys
from .common import ConfigDict, ResidualMLP, SpatialDecoder, check_spatial_grid
from .mode_selector import MODE_LABEL, DirectionStandardise, cluster_label_scores

MS = keys.MODE_SELECTOR
#: the VQ-VAE's decoders
VQ_DECODERS = ("mlp", "spatial")


@dataclass
class VQVAEConfig(ConfigDict):
    num_views: int = 5
    obs_dim: int = 1024
    embedding_dim: int = 1024
    num_clusters: int = 8
    code_dim: int = 8
    hidden: int = 256
    commitment: float = 0.25
    #: "mlp" (the decoder maps the code and the projected observation, all views at once) or "spatial"
    #: (:class:`~actaim2.modules.common.SpatialDecoder` on each view's grid, the code in every view)
    decoder: str = "mlp"
    #: see ModeSelectorConfig.spatial_grid and spatial_channels
    spatial_grid: tuple[int, int, int] | None = None
    spatial_channels: int = 32

    def __post_init__(self):
        self.spatial_grid = check_spatial_grid(self.decoder, VQ_DECODERS, self.spatial_grid, self.obs_dim,
                                               self.embedding_dim)

    @property
    def token_dim(self) -> int:
        return self.embedding_dim + 1  # the direction and the log size


class VQVAEModeSelector(nn.Module):
    """VQ-VAE over task embeddings, conditioned on the observation features.

    Keys: reads ``obs_features`` ``[B, V, D_o]`` and ``task_embedding`` ``[B, V, D_e]``;
    writes ``generated_embedding`` (the reconstruction), ``cluster`` (the code used)
    and ``("mode_selector", "z_e" | "z_q" | "standardised_reconstruction")``.

    Examples:
        >>> m = VQVAEModeSelector(VQVAEConfig(num_views=2, obs_dim=8, embedding_dim=8, hidden=32))
        >>> td = TensorDict({"obs_features": torch.randn(4, 2, 8), "task_embedding": torch.randn(4, 2, 8)}, [4])
        >>> m(td)["generated_embedding"].shape, m.generate_all(torch.randn(3, 2, 8)).shape
        (torch.Size([4, 2, 8]), torch.Size([3, 8, 2, 8]))
    """

    def __init__(self, config: VQVAEConfig | None = None):
        super().__init__()
        self.config = c = config or VQVAEConfig()
        self.in_keys = [keys.OBS_FEATURES, keys.TASK_EMBEDDING]
        self.out_keys = [keys.GENERATED_EMBEDDING, keys.CLUSTER, (MS, "z_e"), (MS, "z_q"),
                         (MS, "standardised_reconstruction")]
        obs, emb = c.num_views * c.obs_dim, c.num_views * c.token_dim
        self.obs_proj = nn.Sequential(nn.LayerNorm(obs), nn.Linear(obs, c.hidden))
        self.encoder = ResidualMLP(emb + c.hidden, c.code_dim, hidden=c.hidden)
        self.codebook = nn.Embedding(c.num_clusters, c.code_dim)
        nn.init.normal_(self.codebook.weight, std=1.0)
        if c.decoder == "spatial":
            self.decoder = SpatialDecoder(c.spatial_grid, num_views=c.num_views, latent_dim=c.code_dim, hidden=c.hidden,
                                          channels=c.spatial_channels, extra=c.token_dim - c.embedding_dim)
        else:
            self.decoder = ResidualMLP(c.code_dim + c.hidden, emb, hidden=c.hidden)
        #: standardises the embeddings; its statistics are set from the training embeddings
        self.direction = DirectionStandardise((c.num_views, c.embedding_dim))

    def _obs(self, obs_features: torch.Tensor) -> torch.Tensor:
        return self.obs_proj(obs_features.flatten(1))

    def _decode(self, code: torch.Tensor, obs_features: torch.Tensor, o: torch.Tensor | None = None) -> torch.Tensor:
        """A standardised embedding ``[B, V, D_e + 1]`` from the code ``[B, code_dim]`` and the observation:
        the raw features (spatial), or their projection ``o`` (computed here when not given)."""
        c = self.config
        if c.decoder == "spatial":
            return self.decoder(code[:, None].expand(-1, c.num_views, -1), obs_features)
        o = self._obs(obs_features) if o is None else o
        return self.decoder(torch.cat([code, o], -1)).reshape(-1, c.num_views, c.token_dim)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"VQVAEModeSelector needs {missing}")
        obs_features = tensordict.get(keys.OBS_FEATURES)
        o = self._obs(obs_features)
        z_e = self.encoder(torch.cat([self.direction(tensordict.get(keys.TASK_EMBEDDING)).flatten(1), o], -1))
        idx = torch.cdist(z_e, self.codebook.weight).argmin(-1)
        z_q = self.codebook(idx)
        z_st = z_e + (z_q - z_e).detach()  # straight-through
        rec = self._decode(z_st, obs_features, o)
        tensordict.set(keys.GENERATED_EMBEDDING, self.direction.inverse(rec))
        tensordict.set((MS, "standardised_reconstruction"), rec)
        tensordict.set(keys.CLUSTER, idx)
        tensordict.set((MS, "z_e"), z_e)
        tensordict.set((MS, "z_q"), z_q)
        return tensordict

    @torch.no_grad()
    def assign(self, tensordict: TensorDictBase) -> torch.Tensor:
        return self(tensordict.select(*self.in_keys).clone(False)).get(keys.CLUSTER)

    def generate(self, obs_features: torch.Tensor, cluster, *, sample: bool = True, noise: float = 0.1) -> torch.Tensor:
        """Embeddings ``[B, V, D_e]`` decoded from code ``cluster`` (``sample``: jitter the code by ``noise``)."""
        B = obs_features.shape[0]
        cluster = torch.as_tensor(cluster, device=obs_features.device).long().expand(B)
        code = self.codebook(cluster)
        if sample:
            code = code + noise * torch.randn_like(code) * self.codebook.weight.std()
        return self.direction.inverse(self._decode(code, obs_features))

    def generate_all(self, obs_features: torch.Tensor, *, sample: bool = True) -> torch.Tensor:
        B, K = obs_features.shape[0], self.config.num_clusters
        rep = obs_features.repeat_interleave(K, 0)
        out = self.generate(rep, torch.arange(K, device=obs_features.device).repeat(B), sample=sample)
        return out.reshape(B, K, *out.shape[1:])


class VQVAELoss(nn.Module):
    """``loss_reconstruction`` (MSE on standardised embeddings), ``loss_codebook`` and ``loss_commitment``
    (van den Oord et al.)."""

    def __init__(self, model: VQVAEModeSelector):
        super().__init__()
        self.model = model

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        out = self.model(tensordict.select(*self.model.in_keys).clone(False))
        z_e, z_q = out.get((MS, "z_e")), out.get((MS, "z_q"))
        target = self.model.direction(tensordict.get(keys.TASK_EMBEDDING))
        rec = (out.get((MS, "standardised_reconstruction")) - target).pow(2).mean()
        return TensorDict({"loss_reconstruction": rec, "loss_codebook": (z_q - z_e.detach()).pow(2).mean(),
                           "loss_commitment": self.model.config.commitment * (z_e - z_q.detach()).pow(2).mean()}, [])


def train_vqvae_mode_selector(data: TensorDictBase, *, config: VQVAEConfig | None = None, train=None,
                              checkpoint=None, log_dir=None):
    """Fit a :class:`VQVAEModeSelector` on ``obs_features`` / ``task_embedding``; returns ``(model, history)``.

    The codebook starts from K-means of the encoder's latents after a short
    warm-up (10 % of the steps), which keeps every code in use. With ``checkpoint``, the
    step count runs on through both phases (a finished run's checkpoint holds ``train.steps``)
    and a run cut off in either resumes where it was.
    """
    import dataclasses

    from sklearn.cluster import KMeans

    from ..training import TrainConfig, checkpoint_step, fit, make_logger, replace_checkpoint_model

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
    :func:`~actaim2.modules.mode_selector.evaluate_mode_selector` scores the CGMVAE's: ``n``,
    ``clusters_used``, ``nmi`` and ``ari``."""
    if data.get(MODE_LABEL, None) is None:
        raise KeyError(f"evaluate_vqvae_mode_selector needs the validation labels {MODE_LABEL!r}")
    c = model.assign(data)
    return {"n": int(len(c)), "clusters_used": int(c.unique().numel()),
            **cluster_label_scores(data, c)}
