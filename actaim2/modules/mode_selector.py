"""The mode selector of ActAIM2: a conditional Gaussian-mixture VAE (the paper's section 7.3.1).

Generative model, for an observation ``O`` (per-view features ``f`` from a
frozen image encoder, ``[V, D_o]``) and a task embedding ``eps`` (``[V, D_e]``)::

    c ~ Multi(pi)                      cluster (K = 8 by default, pi uniform)
    y ~ N(0, I)                        global latent [D_y]
    x | y, c, O ~ N(mu_c(y, O), sigma_c(y, O)^2)      per-view latent [V, D_x]
    eps | x, O ~ N(g(x, O), sigma_eps^2)               g: multi-view transformer decoder

The networks see standardised inputs (:meth:`ModeSelector.set_statistics`): ``f`` minus its training
mean over its mean std, and ``eps`` as each view's direction and the log of its size, each standardised
(:class:`DirectionStandardise`), as the action predictor reads it; the decoder outputs the embedding in
that form, so that ``sigma_eps`` is in units of the embeddings' spread (why: docs/experiments/mode-selector.md).

Inference: ``q(x | eps, O)`` and ``q(y | eps, O)`` are residual MLPs (Gaussian);
``q(c | x, y, O)`` follows from Bayes' rule, ``q(c) ∝ pi_c N(x; mu_c, sigma_c)``.
During training the cluster enters the prior through a Gumbel-softmax sample
of ``q(c | x, y, O)`` whose temperature is annealed.

Every network is a :class:`~tensordict.nn.TensorDictModule` with explicit keys
(from :mod:`actaim2.keys`); stochastic nodes are
:class:`~tensordict.nn.ProbabilisticTensorDictModule` s; the pieces chain in
:class:`~tensordict.nn.ProbabilisticTensorDictSequential`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    InteractionType,
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    set_interaction_type,
)
from torch import nn
from torch.distributions import Independent, Normal

from .. import keys
from .common import (
    ConfigDict,
    ResidualMLP,
    SpatialDecoder,
    check_spatial_grid,
    direction_and_log_size,
    positive_scale,
    standardisation,
)


@dataclass
class ModeSelectorConfig(ConfigDict):
    """Sizes of the conditional GMVAE.

    Attributes:
        num_views: views V of the observation features and the embedding.
        obs_dim: per-view observation feature size D_o.
        embedding_dim: per-view task-embedding size D_e.
        num_clusters: K.
        x_dim, y_dim: latent sizes.
        hidden: width of the residual MLPs and the transformer.
        mlp_depth: residual blocks per MLP.
        decoder_layers, decoder_heads: the multi-view transformer decoder.
        embedding_scale: sigma_eps of the Gaussian likelihood of eps as the networks see it, standardised
            (in units of the training embeddings' std, see :meth:`ModeSelector.set_statistics`).
        max_prior_scale: upper bound of the per-cluster prior scales.
        decoder: ``"transformer"`` (:class:`MultiViewDecoder`) or ``"spatial"``
            (:class:`~actaim2.modules.common.SpatialDecoder`:
            convolutions over each view's image grid, for features that are one, such as
            :class:`~actaim2.modules.encoders.PixelEncoder`'s).
        spatial_grid: ``(channels, height, width)`` of a view's features and embedding, channels first
            (``"spatial"`` only; their product must be ``obs_dim`` and ``embedding_dim``).
        spatial_channels: width of the spatial decoder's convolutions.
    """

    num_views: int = 5
    obs_dim: int = 64
    embedding_dim: int = 64
    num_clusters: int = 8
    x_dim: int = 16
    y_dim: int = 16
    hidden: int = 128
    mlp_depth: int = 2
    decoder_layers: int = 4
    decoder_heads: int = 4
    embedding_scale: float = 0.1
    max_prior_scale: float = 0.5
    decoder: str = "transformer"
    spatial_grid: tuple[int, int, int] | None = None
    spatial_channels: int = 32

    def __post_init__(self):
        self.spatial_grid = check_spatial_grid(self.decoder, DECODERS, self.spatial_grid, self.obs_dim,
                                               self.embedding_dim)

    @property
    def token_dim(self) -> int:
        """Per-view size of the embedding the networks see: ``embedding_dim`` + 1 (the log size)."""
        return self.embedding_dim + 1


#: the decoders p(eps | x, O) a :class:`ModeSelectorConfig` can name
DECODERS = ("transformer", "spatial")


# --- networks ----------------------------------------------------------------------------------

class PosteriorY(nn.Module):
    """q(y | eps, O): a residual MLP on the flattened embedding and observation features."""

    def __init__(self, cfg: ModeSelectorConfig):
        super().__init__()
        self.net = ResidualMLP(cfg.num_views * (cfg.token_dim + cfg.obs_dim), 2 * cfg.y_dim, cfg.hidden,
                               cfg.mlp_depth)

    def forward(self, eps: torch.Tensor, obs: torch.Tensor):
        h = self.net(torch.cat([eps, obs], -1).flatten(-2))
        loc, raw = h.chunk(2, -1)
        return loc, positive_scale(raw)


class PosteriorX(nn.Module):
    """q(x | eps, O): a residual MLP per view (shared weights) on ``[eps_v, f_v]``."""

    def __init__(self, cfg: ModeSelectorConfig):
        super().__init__()
        self.view_embed = nn.Parameter(torch.zeros(cfg.num_views, cfg.token_dim + cfg.obs_dim))
        self.net = ResidualMLP(cfg.token_dim + cfg.obs_dim, 2 * cfg.x_dim, cfg.hidden, cfg.mlp_depth)

    def forward(self, eps: torch.Tensor, obs: torch.Tensor):
        h = self.net(torch.cat([eps, obs], -1) + self.view_embed)
        loc, raw = h.chunk(2, -1)
        return loc, positive_scale(raw)


class ClusterPrior(nn.Module):
    """p(x | y, c, O) for every cluster: per-cluster mean and scale networks (residual MLPs) on ``[y, f_v]``.

    Returns ``loc`` and ``scale`` of shape ``[..., K, V, D_x]``.
    """

    def __init__(self, cfg: ModeSelectorConfig):
        super().__init__()
        self.cfg = cfg
        in_dim = cfg.y_dim + cfg.obs_dim
        self.view_embed = nn.Parameter(torch.zeros(cfg.num_views, in_dim))
        self.mean = ResidualMLP(in_dim, cfg.num_clusters * cfg.x_dim, cfg.hidden, cfg.mlp_depth)
        self.scale = ResidualMLP(in_dim, cfg.num_clusters * cfg.x_dim, cfg.hidden, cfg.mlp_depth)
        self.min_scale, self.max_scale = 0.05, cfg.max_prior_scale
        self.scale_bias = nn.Parameter(torch.zeros(cfg.num_clusters, cfg.num_views, cfg.x_dim))
        # small distinct offsets: at initialisation the samples spread over the clusters
        self.cluster_offset = nn.Parameter(0.1 * torch.randn(cfg.num_clusters, cfg.num_views, cfg.x_dim))

    @torch.no_grad()
    def init_from_mixture(self, means: torch.Tensor, stds: torch.Tensor) -> None:
        """Start every cluster's prior at a fitted mixture component (``[K, V, D_x]`` means and stds).

        The networks' last layers are zeroed so that ``mu_c(y, O)`` starts at the
        component mean and ``sigma_c`` at its std, then learn their dependence on y and O.
        """
        self.cluster_offset.copy_(means)
        for net in (self.mean, self.scale):
            last = net.out[-1]
            last.weight.zero_()
            last.bias.zero_()
        frac = ((stds - self.min_scale) / (self.max_scale - self.min_scale)).clamp(0.02, 0.98)
        self.scale_bias = nn.Parameter(torch.logit(frac))

    def forward(self, y: torch.Tensor, obs: torch.Tensor):
        K, D = self.cfg.num_clusters, self.cfg.x_dim
        h = torch.cat([y.unsqueeze(-2).expand(*obs.shape[:-1], y.shape[-1]), obs], -1) + self.view_embed
        loc = self.mean(h).unflatten(-1, (K, D)).movedim(-2, -3) + self.cluster_offset  # [..., K, V, D]
        # bounded scales: a cluster cannot widen to cover every mode (the usual GMVAE collapse)
        scale = self.min_scale + (self.max_scale - self.min_scale) * torch.sigmoid(
            self.scale(h).unflatten(-1, (K, D)).movedim(-2, -3) + self.scale_bias)
        return loc, scale


def gaussian_log_prob(x: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return (-0.5 * ((x - loc) / scale) ** 2 - scale.log() - 0.5 * math.log(2 * math.pi))


class ClusterPosterior(nn.Module):
    """q(c | x, y, O) by Bayes' rule: ``log pi_c + log N(x; mu_c, sigma_c)``, normalised (eq. 22-23)."""

    def __init__(self, cfg: ModeSelectorConfig):
        super().__init__()
        self.register_buffer("log_pi", torch.full((cfg.num_clusters,), -math.log(cfg.num_clusters)))

    def forward(self, x: torch.Tensor, prior_loc: torch.Tensor, prior_scale: torch.Tensor):
        ll = gaussian_log_prob(x.unsqueeze(-3), prior_loc, prior_scale).sum((-1, -2))  # [..., K]
        logits = ll + self.log_pi
        return logits - logits.logsumexp(-1, keepdim=True)


class MultiViewDecoder(nn.Module):
    """p(eps | x, O): a transformer over one token per camera view (4 layers by default)."""

    def __init__(self, cfg: ModeSelectorConfig):
        super().__init__()
        self.inp = nn.Linear(cfg.x_dim + cfg.obs_dim, cfg.hidden)
        self.view_embed = nn.Parameter(torch.zeros(cfg.num_views, cfg.hidden))
        layer = nn.TransformerEncoderLayer(cfg.hidden, cfg.decoder_heads, dim_feedforward=2 * cfg.hidden,
                                           dropout=0.0, batch_first=True, norm_first=True)
        self.transformer = nn.TransformerEncoder(layer, cfg.decoder_layers, enable_nested_tensor=False)
        self.out = nn.Sequential(nn.LayerNorm(cfg.hidden), nn.Linear(cfg.hidden, cfg.token_dim))

    def forward(self, x: torch.Tensor, obs: torch.Tensor):
        lead = x.shape[:-2]
        tokens = self.inp(torch.cat([x, obs.expand(*lead, *obs.shape[-2:])], -1)) + self.view_embed
        h = self.transformer(tokens.reshape(-1, *tokens.shape[-2:]))
        return self.out(h).reshape(*lead, *h.shape[-2:-1], -1)


class Standardise(nn.Module):
    """``(v - mean) / scale``, both buffers set from data by :meth:`set_statistics`
    (:func:`~actaim2.modules.common.standardisation`; identity until then)."""

    def __init__(self, shape: tuple[int, ...]):
        super().__init__()
        self.register_buffer("mean", torch.zeros(shape))
        self.register_buffer("scale", torch.ones(()))

    @torch.no_grad()
    def set_statistics(self, values: torch.Tensor) -> None:
        if values.shape[1:] != self.mean.shape:
            raise ValueError(f"statistics of shape {tuple(self.mean.shape)} from values {tuple(values.shape)}")
        mean, scale = standardisation(values)
        self.mean.copy_(mean)
        self.scale.copy_(scale)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return (v - self.mean) / self.scale


class Unstandardise(nn.Module):
    """The inverse of a :class:`DirectionStandardise` (shares its buffers)."""

    def __init__(self, standardise: DirectionStandardise):
        super().__init__()
        self.standardise = standardise

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        return self.standardise.inverse(v)


class DirectionStandardise(nn.Module):
    """``[..., V, D]`` -> ``[..., V, D + 1]``: each view's direction (the view over its root mean square)
    and the log of that size, each standardised with statistics set from data by :meth:`set_statistics`.
    (why: docs/experiments/mode-selector.md)

    Examples:
        >>> norm = DirectionStandardise((1, 2))
        >>> v = norm(torch.tensor([[[3.0, 4.0]]]))
        >>> v.shape, torch.allclose(norm.inverse(v), torch.tensor([[[3.0, 4.0]]]))
        (torch.Size([1, 1, 3]), True)
    """

    def __init__(self, shape: tuple[int, ...], *, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.direction = Standardise(shape)
        self.log_size = Standardise(shape[:-1])

    @torch.no_grad()
    def set_statistics(self, values: torch.Tensor) -> None:
        direction, log_size = direction_and_log_size(values, eps=self.eps)
        self.direction.set_statistics(direction)  # (a ValueError names values of another shape)
        self.log_size.set_statistics(log_size)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        direction, log_size = direction_and_log_size(v, eps=self.eps)
        return torch.cat([self.direction(direction), self.log_size(log_size).unsqueeze(-1)], -1)

    def inverse(self, v: torch.Tensor) -> torch.Tensor:
        d, s = self.direction, self.log_size
        direction, _ = direction_and_log_size(v[..., :-1] * d.scale + d.mean, eps=self.eps)
        return direction * (v[..., -1] * s.scale + s.mean).exp().unsqueeze(-1)


class _SelectCluster(nn.Module):
    """Pick cluster ``c`` of the per-cluster prior parameters."""

    def forward(self, loc: torch.Tensor, scale: torch.Tensor, cluster: torch.Tensor):
        idx = cluster.long().reshape(*cluster.shape, 1, 1, 1).expand(*cluster.shape, 1, *loc.shape[-2:])
        return loc.gather(-3, idx).squeeze(-3), scale.gather(-3, idx).squeeze(-3)


def _normal(loc, scale):
    return Independent(Normal(loc, scale), 1)


def _prob(in_loc, in_scale, out_key) -> ProbabilisticTensorDictModule:
    return ProbabilisticTensorDictModule(in_keys={"loc": in_loc, "scale": in_scale}, out_keys=[out_key],
                                         distribution_class=_normal, default_interaction_type=InteractionType.RANDOM)


# --- the model -----------------------------------------------------------------------------------

class ModeSelector(nn.Module):
    """The conditional GMVAE, assembled from TensorDictModules.

    Keys: reads :data:`~actaim2.keys.OBS_FEATURES` ``[B, V, D_o]`` and (for
    training) :data:`~actaim2.keys.TASK_EMBEDDING` ``[B, V, D_e]``; writes the
    latents and cluster posterior under ``"mode_selector"`` and the decoded
    embedding under :data:`~actaim2.keys.GENERATED_EMBEDDING`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ms = ModeSelector(ModeSelectorConfig(num_views=2, obs_dim=8, embedding_dim=8, hidden=32))
        >>> td = TensorDict({"obs_features": torch.randn(4, 2, 8), "task_embedding": torch.randn(4, 2, 8)}, [4])
        >>> out = ms.inference(td)
        >>> out["mode_selector", "cluster_logits"].shape
        torch.Size([4, 8])
        >>> ms.generate_all(torch.randn(4, 2, 8)).shape   # an embedding for every cluster
        torch.Size([4, 8, 2, 8])
    """

    def __init__(self, config: ModeSelectorConfig | None = None):
        super().__init__()
        self.config = cfg = config or ModeSelectorConfig()
        MS = keys.MODE_SELECTOR
        obs, eps = (MS, "obs_standardised"), (MS, "embedding_standardised")
        self.obs_norm = TensorDictModule(Standardise((cfg.num_views, cfg.obs_dim)), in_keys=[keys.OBS_FEATURES],
                                         out_keys=[obs])
        norm = DirectionStandardise((cfg.num_views, cfg.embedding_dim))
        self.embedding_norm = TensorDictModule(norm, in_keys=[keys.TASK_EMBEDDING], out_keys=[eps])
        self.q_y = TensorDictModule(PosteriorY(cfg), in_keys=[eps, obs], out_keys=[(MS, "y_loc"), (MS, "y_scale")])
        self.q_x = TensorDictModule(PosteriorX(cfg), in_keys=[eps, obs], out_keys=[(MS, "x_loc"), (MS, "x_scale")])
        self.prior = TensorDictModule(ClusterPrior(cfg), in_keys=[(MS, "y"), obs],
                                      out_keys=[(MS, "prior_loc"), (MS, "prior_scale")])
        self.q_c = TensorDictModule(ClusterPosterior(cfg), in_keys=[(MS, "x"), (MS, "prior_loc"), (MS, "prior_scale")],
                                    out_keys=[(MS, "cluster_logits")])
        if cfg.decoder == "spatial":  # reads the raw grid: its convolutions look for local patterns
            grid = SpatialDecoder(cfg.spatial_grid, num_views=cfg.num_views, latent_dim=cfg.x_dim, hidden=cfg.hidden,
                                  channels=cfg.spatial_channels, extra=cfg.token_dim - cfg.embedding_dim)
            self.decoder = TensorDictModule(grid, in_keys=[(MS, "x"), keys.OBS_FEATURES],
                                            out_keys=[(MS, "generated_standardised")])
        else:
            self.decoder = TensorDictModule(MultiViewDecoder(cfg), in_keys=[(MS, "x"), obs],
                                            out_keys=[(MS, "generated_standardised")])
        self.embedding_denorm = TensorDictModule(Unstandardise(norm),
                                                 in_keys=[(MS, "generated_standardised")],
                                                 out_keys=[keys.GENERATED_EMBEDDING])
        self.select = TensorDictModule(_SelectCluster(), in_keys=[(MS, "prior_loc"), (MS, "prior_scale"), keys.CLUSTER],
                                       out_keys=[(MS, "x_prior_loc"), (MS, "x_prior_scale")])
        #: training / clustering path: eps, O -> y, x, q(c | x, y, O), reconstruction
        self.inference = ProbabilisticTensorDictSequential(
            self.obs_norm, self.embedding_norm,
            self.q_y, _prob((MS, "y_loc"), (MS, "y_scale"), (MS, "y")),
            self.q_x, _prob((MS, "x_loc"), (MS, "x_scale"), (MS, "x")),
            self.prior, self.q_c, self.decoder, self.embedding_denorm, return_composite=True)
        #: generation path: O, cluster c (and y, default N(0, I)) -> x -> eps
        self.generation = ProbabilisticTensorDictSequential(
            self.obs_norm, self.prior, self.select, _prob((MS, "x_prior_loc"), (MS, "x_prior_scale"), (MS, "x")),
            self.decoder, self.embedding_denorm, return_composite=True)
        keys.assert_no_validation_keys(self.inference.in_keys + self.generation.in_keys, owner="ModeSelector")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.inference(tensordict)

    def set_statistics(self, data: TensorDictBase) -> None:
        """Standardise the networks' inputs and outputs with ``data``'s ``obs_features`` and
        ``task_embedding`` (``[N, V, D]``): their per-element means, and their std averaged over elements."""
        for k in (keys.OBS_FEATURES, keys.TASK_EMBEDDING):
            if data.get(k, None) is None:
                raise KeyError(f"ModeSelector.set_statistics needs {k!r} in the tensordict")
        self.obs_norm.module.set_statistics(data.get(keys.OBS_FEATURES).float())
        self.embedding_norm.module.set_statistics(data.get(keys.TASK_EMBEDDING).float())

    # --- inference API ------------------------------------------------------------------
    @torch.no_grad()
    def assign(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Cluster of each (O, eps) pair: argmax of q(c | x, y, O) at the posterior means, ``[B]``."""
        with set_interaction_type(InteractionType.DETERMINISTIC):
            out = self.inference(tensordict.select(keys.OBS_FEATURES, keys.TASK_EMBEDDING).clone(False))
        return out.get((keys.MODE_SELECTOR, "cluster_logits")).argmax(-1)

    def generate(self, obs_features: torch.Tensor, cluster: torch.Tensor | int, *, y: torch.Tensor | None = None,
                 sample: bool = True) -> torch.Tensor:
        """Task embeddings ``[B, V, D_e]`` for observations ``[B, V, D_o]`` and clusters ``[B]`` (or one int).

        ``y`` defaults to a draw from N(0, I) (``sample=True``) or its mean 0.
        """
        B = obs_features.shape[0]
        cluster = torch.as_tensor(cluster, device=obs_features.device).long().expand(B)
        if y is None:
            y = torch.randn(B, self.config.y_dim, device=obs_features.device) if sample else \
                torch.zeros(B, self.config.y_dim, device=obs_features.device)
        td = TensorDict({keys.OBS_FEATURES: obs_features, keys.CLUSTER: cluster, (keys.MODE_SELECTOR, "y"): y},
                        batch_size=[B], device=obs_features.device)
        kind = InteractionType.RANDOM if sample else InteractionType.DETERMINISTIC
        with set_interaction_type(kind):
            return self.generation(td).get(keys.GENERATED_EMBEDDING)

    def generate_all(self, obs_features: torch.Tensor, *, sample: bool = True) -> torch.Tensor:
        """An embedding for every cluster at once: ``[B, K, V, D_e]``."""
        B, K = obs_features.shape[0], self.config.num_clusters
        rep = obs_features.unsqueeze(1).expand(B, K, *obs_features.shape[1:]).reshape(B * K, *obs_features.shape[1:])
        clusters = torch.arange(K, device=obs_features.device).repeat(B)
        y = torch.randn(B, self.config.y_dim, device=obs_features.device).repeat_interleave(K, 0) if sample else \
            torch.zeros(B * K, self.config.y_dim, device=obs_features.device)
        out = self.generate(rep, clusters, y=y, sample=sample)
        return out.reshape(B, K, *out.shape[1:])


# --- synthetic data and scenes (training, evaluation: actaim2.trainers.mode_selector) ----------

def synthetic_modes(n: int, *, num_modes: int = 3, num_views: int = 5, obs_dim: int = 16, embedding_dim: int = 16,
                    noise: float = 0.05, seed: int = 0) -> TensorDict:
    """A conditional mixture with known modes: ``eps = A_m f + b_m + noise``, the mean depending on O.

    Returns a TensorDict ``[n]`` with :data:`~actaim2.keys.OBS_FEATURES`,
    :data:`~actaim2.keys.TASK_EMBEDDING` and the ground-truth mode under
    ``("validation", "mode")``.
    """
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(num_modes, obs_dim, embedding_dim, generator=g) / obs_dim**0.5
    b = torch.randn(num_modes, 1, embedding_dim, generator=g)
    b = 1.5 * b / b.norm(dim=-1, keepdim=True)
    obs = torch.randn(n, num_views, obs_dim, generator=g)
    mode = torch.randint(0, num_modes, (n,), generator=g)
    eps = torch.einsum("nvd,nde->nve", obs, A[mode]) + b[mode] + noise * torch.randn(n, num_views, embedding_dim, generator=g)
    return TensorDict({keys.OBS_FEATURES: obs, keys.TASK_EMBEDDING: eps, (keys.VALIDATION, "mode"): mode}, [n])


def scene_labels(obs: torch.Tensor, *, tolerance: float = 0.01) -> torch.Tensor:
    """Scene label ``[B]`` of observations ``[B, ...]``: the connected components of the pairs closer than
    ``tolerance`` times the observations' mean norm, each labelled by its first member. An object at its
    reset is rendered alike every time, up to noise, so its trajectories share a scene.

    Examples:
        >>> a, b = torch.ones(8), -torch.ones(8)
        >>> scene_labels(torch.stack([a, b, a + 1e-4, 3 * b])).tolist()
        [0, 1, 0, 3]
    """
    flat = obs.detach().flatten(1).float()
    near = torch.cdist(flat, flat) <= tolerance * flat.norm(dim=-1).mean().clamp_min(1e-12)
    label = torch.arange(len(flat), device=flat.device)
    for _ in range(len(flat)):  # propagate the smallest label along the links
        new = torch.where(near, label[None, :], len(flat)).amin(-1)
        if torch.equal(new, label):
            break
        label = new
    return label
