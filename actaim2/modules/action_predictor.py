"""The action predictor of ActAIM2: an RVT-style multi-view transformer conditioned on the task embedding.

Input: the V orthographic views of the observation (``[B, V, 10, S, S]``, see
:class:`~actaim2.envs.transforms.OrthographicViews`), the task embedding eps
and the key-pose stage (0-3). Each view is cut into patches; per-view
attention layers run on each view's tokens, then joint attention layers on
the tokens of all views. eps and the stage enter every token (added to the
tokens before every per-view layer and the first ``cond_layers`` joint
layers), read as a direction plus a log size (:func:`condition_input`). Outputs: a translation heatmap per view at full resolution
(upsampled from the patch tokens), rotation as 72 bins per XYZ Euler axis,
and gripper open / closed logits. :func:`decode` turns them into a key pose; trained by
:func:`~actaim2.trainers.train_action_predictor`, it picks the rotation among the training data's
(:meth:`ActionPredictor.set_rotation_vocabulary`) rather than axis by axis.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from .. import keys
from ..envs.geometry import VIEW_CHANNELS, VIEW_FRAMES, OrthoViews
from ..envs.keypose import (
    KEYPOSE_DIM,
    NUM_STAGES,
    euler_xyz_to_matrix,
    matrix_to_quat,
    quat_to_euler_xyz,
    random_unit_quaternions,
)
from .common import check_config_fields, direction_and_log_size
from .encoders import pixel_grid

AP = keys.ACTION_PREDICTOR


@dataclass
class ActionPredictorConfig:
    """Sizes of the multi-view transformer. ``paper()`` gives the paper's size.

    ``embedding_views``: the task embedding enters as its direction, each of its ``embedding_views``
    equal parts divided by its root mean square, plus the log of that size (:func:`condition_input`;
    why: docs/experiments/action-predictor.md).
    ``view_points``: the fused cloud behind the views; a larger ``image_size`` needs more to leave no holes.

    ``embedding_pool``: each of the ``embedding_views`` parts of the task embedding is read as the pixel
    encoder's grid (channels x side x side, :func:`~actaim2.modules.encoders.pixel_grid`) and area-averaged
    to ``embedding_pool`` x ``embedding_pool`` cells before it enters (:func:`pool_embedding`); 0, the
    default, takes it whole.

    ``workspace_center`` / ``workspace_half_size``: the views' cube (world, metres).
    """

    image_size: int = 64
    patch_size: int = 8
    views: tuple[str, ...] = tuple(VIEW_FRAMES)
    in_channels: int = len(VIEW_CHANNELS)
    embedding_dim: int = 5 * 64  # flattened task embedding (V_e * D_e)
    dim: int = 128
    heads: int = 4
    view_layers: int = 2
    joint_layers: int = 4
    cond_layers: int = 2
    rotation_bins: int = 72
    embedding_views: int = 1
    embedding_pool: int = 0
    workspace_center: list[float] = field(default_factory=lambda: [0.7, 0.0, 0.6])
    workspace_half_size: float = 0.5
    view_points: int = 8192  # points of the fused cloud rendered into the views (ObservationViews' num_points)

    @classmethod
    def paper(cls, **kw) -> ActionPredictorConfig:
        """The paper's size: 220 px views, 8 joint layers of which 4 are conditioned."""
        base = dict(image_size=220, patch_size=11, dim=512, heads=8, view_layers=4, joint_layers=8, cond_layers=4)
        base.update(kw)
        return cls(**base)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["views"] = list(self.views)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ActionPredictorConfig:
        """The inverse of :meth:`to_dict`, for a checkpoint's config."""
        check_config_fields(cls, d)
        return cls(**{**d, "views": tuple(d["views"])})

    def ortho_views(self) -> OrthoViews:
        return OrthoViews(torch.tensor(self.workspace_center), self.workspace_half_size, self.image_size, tuple(self.views))


def condition_input(embedding: torch.Tensor, views: int, *, eps: float = 1e-6) -> torch.Tensor:
    """``[B, E]`` -> ``[B, E + views]``: each of the ``views`` parts of the embedding over its root mean
    square, then the log of each part's root mean square (a zero embedding stays zero, its sizes at
    ``log(eps)``).

    Examples:
        >>> condition_input(torch.tensor([[3.0, 4.0, 0.0, 0.0]]), 2)
        tensor([[  0.8485,   1.1314,   0.0000,   0.0000,   1.2629, -13.8155]])
    """
    direction, log_size = direction_and_log_size(embedding.reshape(embedding.shape[0], views, -1), eps=eps)
    return torch.cat([direction.flatten(1), log_size], -1)


def embedding_grid(cfg: ActionPredictorConfig) -> tuple[int, int, int] | None:
    """The grid ``(channels, side, side)`` each embedding part is pooled from (None: ``embedding_pool`` is 0);
    a ValueError names a pool the embedding cannot take."""
    pool = cfg.embedding_pool
    if not isinstance(pool, int) or isinstance(pool, bool) or pool < 0:
        raise ValueError(f"embedding_pool must be 0 (off) or a positive number of cells per side, got {pool!r}")
    if not pool:
        return None
    if cfg.embedding_dim % cfg.embedding_views:
        raise ValueError(f"embedding_dim {cfg.embedding_dim} is not a multiple of embedding_views {cfg.embedding_views}")
    try:
        grid = pixel_grid(cfg.embedding_dim // cfg.embedding_views)
    except ValueError as e:
        raise ValueError(f"embedding_pool {pool} needs each embedding part to be a pixel encoder's grid: {e}") from None
    if grid[1] % pool:
        raise ValueError(f"embedding_pool {pool} does not divide the embedding's {grid[1]} x {grid[2]} grid")
    return grid


def pool_embedding(embedding: torch.Tensor, views: int, grid: tuple[int, int, int], pool: int) -> torch.Tensor:
    """``[B, views * C * H * W]`` -> ``[B, views * C * pool * pool]``: each part's ``(C, H, W)`` grid area-averaged.

    Examples:
        >>> pool_embedding(torch.arange(16.0).reshape(1, 16), 1, (1, 4, 4), 2)
        tensor([[ 2.5000,  4.5000, 10.5000, 12.5000]])
    """
    B = embedding.shape[0]
    cells = nn.functional.avg_pool2d(embedding.reshape(B * views, *grid), grid[1] // pool)
    return cells.reshape(B, -1)


def _layer(cfg: ActionPredictorConfig) -> nn.TransformerEncoderLayer:
    return nn.TransformerEncoderLayer(cfg.dim, cfg.heads, dim_feedforward=4 * cfg.dim, dropout=0.0,
                                      batch_first=True, norm_first=True)


class MultiViewTransformer(nn.Module):
    """The network: views, eps, stage -> heatmap logits ``[B, V, S, S]``, rotation ``[B, 3, bins]``, gripper ``[B, 2]``."""

    def __init__(self, cfg: ActionPredictorConfig):
        super().__init__()
        if cfg.image_size % cfg.patch_size:
            raise ValueError(f"image_size {cfg.image_size} is not a multiple of patch_size {cfg.patch_size}")
        self.cfg = cfg
        V, g = len(cfg.views), cfg.image_size // cfg.patch_size
        self.grid = g
        self.patch = nn.Conv2d(cfg.in_channels, cfg.dim, cfg.patch_size, stride=cfg.patch_size)
        self.pos = nn.Parameter(torch.randn(1, 1, g * g, cfg.dim) * 0.02)
        self.view_embed = nn.Parameter(torch.randn(1, V, 1, cfg.dim) * 0.02)
        if cfg.embedding_dim % cfg.embedding_views:
            raise ValueError(f"embedding_dim {cfg.embedding_dim} is not a multiple of embedding_views {cfg.embedding_views}")
        self.embedding_grid = embedding_grid(cfg)
        pooled = cfg.embedding_dim if self.embedding_grid is None else \
            cfg.embedding_views * self.embedding_grid[0] * cfg.embedding_pool ** 2
        self.cond = nn.Sequential(nn.Linear(pooled + cfg.embedding_views, cfg.dim), nn.GELU(), nn.Linear(cfg.dim, cfg.dim))
        self.stage = nn.Embedding(NUM_STAGES, cfg.dim)
        self.view_layers = nn.ModuleList([_layer(cfg) for _ in range(cfg.view_layers)])
        self.joint_layers = nn.ModuleList([_layer(cfg) for _ in range(cfg.joint_layers)])
        self.norm = nn.LayerNorm(cfg.dim)
        self.heat = nn.Linear(cfg.dim, cfg.patch_size * cfg.patch_size)
        self.glob = nn.Sequential(nn.Linear(2 * V * cfg.dim, cfg.dim), nn.GELU())
        self.rot = nn.Linear(cfg.dim, 3 * cfg.rotation_bins)
        self.grip = nn.Linear(cfg.dim, 2)

    def forward(self, views: torch.Tensor, embedding: torch.Tensor, stage: torch.Tensor):
        cfg, g = self.cfg, self.grid
        B, V = views.shape[:2]
        tok = self.patch(views.flatten(0, 1)).flatten(2).transpose(1, 2).reshape(B, V, g * g, cfg.dim)
        tok = tok + self.pos + self.view_embed
        e = embedding.flatten(1)
        if self.embedding_grid is not None:
            e = pool_embedding(e, cfg.embedding_views, self.embedding_grid, cfg.embedding_pool)
        e = condition_input(e, cfg.embedding_views)
        cond = (self.cond(e) + self.stage(stage.long().clamp(0, NUM_STAGES - 1)))[:, None, None]
        for layer in self.view_layers:
            tok = layer((tok + cond).flatten(0, 1)).reshape(B, V, g * g, cfg.dim)
        tok = tok.reshape(B, V * g * g, cfg.dim)
        for i, layer in enumerate(self.joint_layers):
            tok = layer(tok + cond[:, 0] if i < cfg.cond_layers else tok)
        tok = self.norm(tok).reshape(B, V, g * g, cfg.dim)
        P = cfg.patch_size
        heat = self.heat(tok).reshape(B, V, g, g, P, P).permute(0, 1, 2, 4, 3, 5).reshape(B, V, g * P, g * P)
        pooled = torch.cat([tok.mean(2), tok.amax(2)], -1).flatten(1)
        h = self.glob(pooled)
        return heat, self.rot(h).reshape(B, 3, cfg.rotation_bins), self.grip(h)


class ActionPredictor(nn.Module):
    """The action predictor as a TensorDictModule plus decoding to key poses.

    Keys: reads ``ortho_views``, ``task_embedding`` and ``stage``; writes
    ``("action_predictor", "heatmap_logits" | "rotation_logits" | "gripper_logits")``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cfg = ActionPredictorConfig(image_size=32, patch_size=8, embedding_dim=16, dim=32, view_layers=1, joint_layers=1)
        >>> ap = ActionPredictor(cfg)
        >>> td = TensorDict({"ortho_views": torch.rand(2, 5, 10, 32, 32), "task_embedding": torch.randn(2, 16),
        ...                  "stage": torch.tensor([0, 3])}, [2])
        >>> ap.predict_keypose(td).shape   # position, quaternion, gripper
        torch.Size([2, 8])
    """

    def __init__(self, config: ActionPredictorConfig | None = None):
        super().__init__()
        self.config = cfg = config or ActionPredictorConfig()
        self.net = TensorDictModule(MultiViewTransformer(cfg), in_keys=[keys.ORTHO_VIEWS, keys.TASK_EMBEDDING, keys.STAGE],
                                    out_keys=[(AP, "heatmap_logits"), (AP, "rotation_logits"), (AP, "gripper_logits")])
        keys.assert_no_validation_keys(self.net.in_keys, owner="ActionPredictor")
        self.views = cfg.ortho_views()
        bins = cfg.rotation_bins
        self.register_buffer("bin_centres", -math.pi + (torch.arange(bins) + 0.5) * (2 * math.pi / bins))
        # the rotation vocabulary (set_rotation_vocabulary): the training rotations of each stage; while it
        # is empty (an untrained predictor), rotations decode bin by bin
        self.register_buffer("rotation_vocabulary", torch.zeros(0, 4))
        self.register_buffer("rotation_vocabulary_stage", torch.zeros(0, dtype=torch.long))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # the vocabulary's size is the training data's: take the saved one's before loading it
        for name in ("rotation_vocabulary", "rotation_vocabulary_stage"):
            value = state_dict.get(prefix + name)
            if value is not None:
                setattr(self, name, torch.empty_like(value, device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @torch.no_grad()
    def set_rotation_vocabulary(self, data: TensorDictBase) -> int:
        """Decode rotations among the training rotations of ``data`` (``stage``, ``action``); returns how many.

        :meth:`decode_rotation` then takes, of the stage's training rotations (the first of each distinct
        bin triple), the one whose three bins score best together, rather than each Euler axis's best bin
        (which may mix two ways of holding the hand; why: docs/experiments/decoding.md).
        """
        missing = [k for k in (keys.STAGE, keys.ACTION) if data.get(k, None) is None]
        if missing:
            raise KeyError(f"ActionPredictor.set_rotation_vocabulary needs {missing} in the training data")
        stage = data.get(keys.STAGE).reshape(-1).long().cpu()
        q = data.get(keys.ACTION).reshape(-1, KEYPOSE_DIM)[:, 3:7].float().cpu()
        q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
        keep = _first_of_each(torch.cat([stage[:, None], self.rotation_to_bins(q)], -1))
        dev = self.bin_centres.device
        self.rotation_vocabulary, self.rotation_vocabulary_stage = q[keep].to(dev), stage[keep].to(dev)
        return int(len(keep))

    def decode_rotation(self, rotation_logits: torch.Tensor, stage: torch.Tensor) -> torch.Tensor:
        """``[B, 3, bins]`` logits -> ``[B, 4]`` quaternions: the best bin of each axis, or, with a rotation
        vocabulary (:meth:`set_rotation_vocabulary`), the stage's training rotation that scores best."""
        plain = self.bins_to_rotation(rotation_logits.argmax(-1))
        if not len(self.rotation_vocabulary):
            return plain
        logp = rotation_logits.float().log_softmax(-1)  # [B, 3, bins]
        vbins = self.rotation_to_bins(self.rotation_vocabulary)  # [M, 3]
        score = logp.gather(2, vbins.T[None].expand(logp.shape[0], -1, -1)).sum(1)  # [B, M]
        other = self.rotation_vocabulary_stage[None] != stage.reshape(-1, 1).long()
        score = score.masked_fill(other, float("-inf"))
        best = score.argmax(-1)
        has = torch.isfinite(score.gather(1, best[:, None])).reshape(-1)  # a stage the data never had: bins
        return torch.where(has[:, None], self.rotation_vocabulary[best].to(plain), plain)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.net.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"ActionPredictor needs {missing} in the tensordict")
        return self.net(tensordict)

    # --- targets and decoding -----------------------------------------------------------
    def rotation_to_bins(self, quaternion: torch.Tensor) -> torch.Tensor:
        """``[B, 4]`` -> ``[B, 3]`` bin index per XYZ Euler axis."""
        e = quat_to_euler_xyz(quaternion.double()).to(quaternion.device)
        width = 2 * math.pi / self.config.rotation_bins
        return ((e + math.pi) / width).floor().long().clamp(0, self.config.rotation_bins - 1)

    def bins_to_rotation(self, bins: torch.Tensor) -> torch.Tensor:
        """``[B, 3]`` bin indices -> ``[B, 4]`` quaternions (bin centres)."""
        e = self.bin_centres[bins]
        return matrix_to_quat(euler_xyz_to_matrix(e.double())).to(bins.device).float()

    @torch.no_grad()
    def decode(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Network outputs in ``tensordict`` -> flat key poses ``[B, 8]``: the position whose projections score
        best on the heatmaps (:meth:`~actaim2.envs.geometry.OrthoViews.heatmaps_to_point`), the rotation bins'
        best and the gripper's."""
        heat = tensordict.get((AP, "heatmap_logits"))
        B = heat.shape[0]
        prob = heat.flatten(2).softmax(-1).reshape_as(heat)
        point = self.views.heatmaps_to_point(prob.float())
        q = self.decode_rotation(tensordict.get((AP, "rotation_logits")), tensordict.get(keys.STAGE))
        grip = tensordict.get((AP, "gripper_logits")).argmax(-1).float()
        out = torch.cat([point, q.to(point), grip[:, None]], -1)
        assert out.shape == (B, KEYPOSE_DIM)
        return out

    @torch.no_grad()
    def predict_keypose(self, tensordict: TensorDictBase) -> torch.Tensor:
        """One key pose ``[B, 8]`` for the stage in ``tensordict`` (:meth:`decode` of the network's outputs)."""
        return self.decode(self(tensordict.select(*self.net.in_keys).clone(False)))

    @torch.no_grad()
    def predict_trajectory(self, views: torch.Tensor, embedding: torch.Tensor) -> torch.Tensor:
        """All four key poses ``[B, 4, 8]`` for one observation, in one batched forward pass."""
        B = views.shape[0]
        td = TensorDict({keys.ORTHO_VIEWS: views.repeat_interleave(NUM_STAGES, 0),
                         keys.TASK_EMBEDDING: embedding.repeat_interleave(NUM_STAGES, 0),
                         keys.STAGE: torch.arange(NUM_STAGES, device=views.device).repeat(B)}, [B * NUM_STAGES])
        return self.predict_keypose(td).reshape(B, NUM_STAGES, KEYPOSE_DIM)


def _first_of_each(rows: torch.Tensor) -> torch.Tensor:
    """Indices (ascending) of the first occurrence of each distinct row of ``rows`` ``[N, k]``."""
    uniq, inverse = torch.unique(rows, dim=0, return_inverse=True)
    first = torch.full((len(uniq),), len(rows), dtype=torch.long)
    return first.scatter_reduce(0, inverse, torch.arange(len(rows)), reduce="amin").sort().values


def synthetic_keypose_data(n: int, *, config: ActionPredictorConfig, scenes: int = 4, seed: int = 0) -> TensorDict:
    """Small scenes of boxes rendered into orthographic views, with targets that depend on eps.

    Each scene has two boxes; eps picks which box's top centre is the target, so
    one observation has two different targets for two different eps. Rotations
    and gripper states are drawn per (scene, eps, stage).
    """
    g = torch.Generator().manual_seed(seed)
    ov = config.ortho_views()
    c, h = ov.center, config.workspace_half_size
    views, targets_by_scene = [], []
    for _ in range(scenes):
        boxes = []
        pts, cols = [], []
        for _ in range(2):
            size = 0.06 + 0.1 * torch.rand(3, generator=g)
            centre = c + (torch.rand(3, generator=g) - 0.5) * (h * 1.2)
            p = (torch.rand(3000, 3, generator=g) - 0.5) * size + centre
            face = torch.randint(0, 3, (3000,), generator=g)
            p[torch.arange(3000), face] = centre[face] + size[face] / 2 * torch.sign(torch.rand(3000, generator=g) - 0.5)
            pts.append(p)
            cols.append(torch.rand(1, 3, generator=g).expand(3000, 3))
            boxes.append(centre + torch.tensor([0.0, 0.0, 1.0]) * size / 2)
        views.append(ov.render(torch.cat(pts)[None], torch.cat(cols)[None])[0])
        targets_by_scene.append(torch.stack(boxes))
    E = config.embedding_dim
    eps_codes = torch.randn(2, E, generator=g)
    quats = random_unit_quaternions(scenes * 2 * NUM_STAGES, generator=g).reshape(scenes, 2, NUM_STAGES, 4)
    grips = torch.randint(0, 2, (scenes, 2, NUM_STAGES), generator=g).float()
    idx_scene = torch.randint(0, scenes, (n,), generator=g)
    idx_eps = torch.randint(0, 2, (n,), generator=g)
    stage = torch.randint(0, NUM_STAGES, (n,), generator=g)
    tgt = torch.stack(targets_by_scene)[idx_scene, idx_eps]
    action = torch.cat([tgt, quats[idx_scene, idx_eps, stage], grips[idx_scene, idx_eps, stage, None]], -1)
    return TensorDict({keys.ORTHO_VIEWS: torch.stack(views)[idx_scene], keys.TASK_EMBEDDING: eps_codes[idx_eps],
                       keys.STAGE: stage, keys.ACTION: action, (keys.VALIDATION, "scene"): idx_scene,
                       (keys.VALIDATION, "code"): idx_eps}, [n])
