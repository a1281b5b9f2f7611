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

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from torch import nn

from .. import keys
from .common import ConfigDict, ResidualMLP, SpatialDecoder, check_spatial_grid
from .mode_selector import DirectionStandardise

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
        >>> from tensordict import TensorDict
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
