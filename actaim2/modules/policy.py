"""The ActAIM2 policy: observation -> cluster -> task embedding -> one key pose per step.

:class:`ActAIM2Policy` is a torchrl policy for the stepwise
:class:`~actaim2.envs.KeyPoseEnv`. At the first step of an episode it encodes
the robot-hidden O_init with the frozen encoder, and the mode selector (a
:class:`~actaim2.modules.mode_selector.ModeSelector`, a
:class:`~actaim2.modules.vqvae.VQVAEModeSelector`, or None for the
unconditioned baseline) generates the task embedding for the requested
``cluster``. At every step the action predictor reads the orthographic views
of what the robot sees now (O_init before the first key pose, the current
cameras after) and writes that stage's key pose as the predictor decodes it
(its heatmaps' best point in the workspace cube; why: docs/experiments/decoding.md).
The embedding is written to the tensordict, so a torchrl rollout (which carries
root keys from step to step) keeps one embedding per episode.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys
from ..envs.transforms import ObservationViews
from .action_predictor import ActionPredictor
from .encoders import MultiViewEncoder


class ActAIM2Policy(TensorDictModuleBase):
    """Stepwise key-pose policy conditioned on a cluster (see the module docstring).

    Args:
        action_predictor: a trained :class:`~actaim2.modules.action_predictor.ActionPredictor`.
        encoder: the frozen :class:`~actaim2.modules.encoders.MultiViewEncoder` the dataset was embedded with.
        mode_selector: generates embeddings (``generate(obs_features, cluster, sample=)``), or None
            for an action predictor trained without mode conditioning (a zero embedding).
        sample: draw the mode selector's latent (several samples per cluster) instead of its mean.
        num_points: points of the fused cloud behind the views (default: the action predictor's
            ``config.view_points``, which its training views were rendered from).

    Keys: reads the camera keys, ``obs_init``, ``stage`` and ``cluster``; writes
    ``action`` ``[B, 8]``, ``obs_features`` and ``generated_embedding``.
    """

    def __init__(self, action_predictor: ActionPredictor, encoder: MultiViewEncoder, mode_selector=None, *,
                 sample: bool = True, num_points: int | None = None):
        super().__init__()
        self.action_predictor = action_predictor
        self.encoder = encoder
        self.mode_selector = mode_selector
        self.sample = sample
        views = action_predictor.config.ortho_views()
        num_points = action_predictor.config.view_points if num_points is None else int(num_points)
        self.views_now = ObservationViews(views, num_points=num_points)
        self.views_init = ObservationViews(views, prefix=keys.OBS_INIT, num_points=num_points)
        self.in_keys = [*self.views_now.in_keys, *self.views_init.in_keys, keys.STAGE, keys.CLUSTER]
        self.out_keys = [keys.ACTION, keys.OBS_FEATURES, keys.GENERATED_EMBEDDING]
        keys.assert_no_validation_keys(self.in_keys, owner="ActAIM2Policy")

    @torch.no_grad()
    def embedding(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The episode's task embedding ``[B, V, D]`` (generated once, then read back)."""
        emb = tensordict.get(keys.GENERATED_EMBEDDING, None)
        stage = tensordict.get(keys.STAGE)
        if emb is not None and bool((stage > 0).all()):
            return emb
        feats = self.encoder(tensordict.get((keys.OBS_INIT, keys.RGB)), tensordict.get((keys.OBS_INIT, keys.DEPTH)))
        tensordict.set(keys.OBS_FEATURES, feats)
        if self.mode_selector is None:
            new = torch.zeros(*feats.shape[:-1], self.action_predictor.config.embedding_dim // feats.shape[-2])
        else:
            cluster = tensordict.get(keys.CLUSTER, None)
            if cluster is None:
                raise KeyError("ActAIM2Policy needs a 'cluster' entry (the mode to execute)")
            new = self.mode_selector.generate(feats, cluster.reshape(-1), sample=self.sample).reshape(
                *feats.shape[:-1], -1)
        if emb is not None:  # episodes already under way keep theirs
            keep = (stage > 0).reshape(-1, *([1] * (new.dim() - 1)))
            new = torch.where(keep, emb, new)
        return new

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if k != keys.CLUSTER and tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"ActAIM2Policy needs {missing} (a stepwise KeyPoseEnv observation)")
        emb = self.embedding(tensordict)
        tensordict.set(keys.GENERATED_EMBEDDING, emb)
        stage = tensordict.get(keys.STAGE).reshape(-1)
        sub = tensordict.select(*self.views_now.in_keys, *self.views_init.in_keys).reshape(-1)
        first = stage == 0  # before the first key pose the robot sees O_init; after, its cameras now
        render = [r for r, use in ((self.views_init, bool(first.any())), (self.views_now, not bool(first.all())))
                  if use]
        views = [r(sub.clone(False)).get(keys.ORTHO_VIEWS) for r in render]
        views = views[0] if len(views) == 1 else torch.where(first.reshape(-1, 1, 1, 1, 1), *views)
        inp = TensorDict({keys.ORTHO_VIEWS: views, keys.TASK_EMBEDDING: emb.reshape(views.shape[0], -1),
                          keys.STAGE: stage.clamp(0, 3)}, [views.shape[0]])
        act = self.action_predictor.predict_keypose(inp)
        tensordict.set(keys.ACTION, act.reshape(*tensordict.batch_size, -1).to(tensordict.device or "cpu"))
        return tensordict
