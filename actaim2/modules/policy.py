"""The ActAIM2 policy: observation -> cluster -> task embedding -> one key pose per step.

:class:`ActAIM2Policy` is a torchrl policy for the stepwise
:class:`~actaim2.envs.KeyPoseEnv`. At the first step of an episode it encodes
the robot-hidden O_init with the frozen encoder, and the mode selector (a
:class:`~actaim2.modules.mode_selector.ModeSelector`, a
:class:`~actaim2.modules.vqvae.VQVAEModeSelector`, or None for the
unconditioned baseline) generates the task embedding for the requested
``cluster``. At every step the action predictor reads the orthographic views
of what the robot sees now (O_init before the first key pose, the current
cameras after) and writes that stage's key pose. The embedding is written to
the tensordict, so a torchrl rollout (which carries root keys from step to
step) keeps one embedding per episode.

``move_gain`` stretches the last key pose's move from the grasp (the
manipulating pose minus the key pose before it) before it is executed; 1.0, the
default, executes the predictor's poses. On one demo's models 8 of ActAIM2's 12
failed episodes (of 144) moved a part by 0.1 to 0.3 of its range, short of
success, and a gain of 1.3 raised its ssr from 0.917 to 0.958; on a large run's
models, where 3 of its 9 failures had moved a part that far, it lowered it from
0.938 to 0.826: the faucet succeeded in 29 of 48 episodes instead of 45, its
19 failures turning it 0.24 to 0.29 of its range.

``surface_stages`` chooses the position of those stages among the points of
O_init's fused cloud (the same cloud the views are rendered from, robot hidden),
the one whose projections the predictor's heatmaps score best, instead of
anywhere in the workspace. In the collected data the reaching and grasping poses
(stages 1 and 2) lie on that cloud (median 0.007 m from its nearest point, 90 %
within 0.014 m), but a predictor may put them in the air on an instance it has
not seen: on a held-out faucet one training's grasps were 0.08 to 0.17 m from
any point. Each row picks among its own points; a row whose cloud has no point
in the workspace takes the free estimate.

``surface="handles"`` narrows those points to the handle-like segments of the same
cloud (:func:`handle_points`, the grasp sampler's :func:`~actaim2.collectors.samplers.handle_segments`:
no label, the observation's geometry only); a row where none is found keeps the whole
cloud. On a held-out door whose handle sits 9 cm higher than the training doors', one
training's predictor, given the door's own opening embedding, put the grasp at the
training doors' height, under the handle; among the handle's points it takes the handle.

``approach_distance`` places the initiation pose as the collection's samplers place
theirs (:func:`~actaim2.collectors.policies.approach_and_move`): that far behind the
reaching pose, along its approach axis, with its rotation. The reaching pose is the one
the predictor estimates from O_init for stage 1 with the episode's embedding, chosen
among the points of ``surface`` where stage 1 is one of the ``surface_stages``. None,
the default, executes the predictor's own initiation pose. Held out, the predictor's
initiation and reaching poses often push the part before any grasp: on one run's second
held-out six, 29 of ActAIM2's 34 successes were made by those two poses
(:func:`~actaim2.evaluation.closed_loop.moving_stages`), as 28 of the random sampler's
29 were; an initiation behind the reach comes at the part along the approach axis.

``move_along_approach`` executes the last key pose's move from the one before along the
approach axis of the last pose's rotation (the gripper's z-axis), its whole length, pulling
or pushing as the move's projection on that axis says; ``move_gain`` then stretches it.

The two together, with stages 1 and 2 on the handles, over three trainings of one run's predictor
(ssr / modes found / normalised entropy, means): on its first held-out six 0.474 / 1.05 / 0.093
against 0.440 / 1.44 / 0.258 as it is, on its second 0.208 / 0.83 / 0.078 against 0.222 / 0.50 / 0.
More modes on the second six, fewer on the first: both are off by default (the README's "Which key
pose moved the part, held out").
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys
from ..envs.keypose import NUM_STAGES, quat_to_matrix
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
        move_gain: the last key pose's move from the one before is stretched by this factor
            (1.0: the predictor's poses as they are); the stretched position stays inside the
            predictor's workspace cube.
        surface_stages: the stages (0-3) whose position is chosen among the points of O_init's
            fused cloud, the best by the predictor's heatmaps, instead of anywhere in the
            workspace (``()``, the default: anywhere). See the module docstring.
        surface: which of those points: ``"cloud"`` (default), all of them; ``"handles"``, those of the
            cloud's handle-like segments (:func:`handle_points`), all of them where there is none.
        approach_distance: the initiation pose goes this far (metres) behind the reaching pose estimated
            from O_init, along its approach axis, with its rotation (None, the default: the predictor's own
            initiation pose). See the module docstring.
        move_along_approach: the last key pose's move from the one before goes along the approach axis
            of the last pose's rotation, its whole length, its sign the move's projection on that axis
            (False, the default: the predictor's position).

    Keys: reads the camera keys, ``obs_init``, ``stage`` and ``cluster``; writes
    ``action`` ``[B, 8]``, ``obs_features``, ``generated_embedding`` and ``("policy",
    "previous_position")`` (the key pose's position, for the next step's ``move_gain``).
    """

    def __init__(self, action_predictor: ActionPredictor, encoder: MultiViewEncoder, mode_selector=None, *,
                 sample: bool = True, num_points: int | None = None, move_gain: float = 1.0,
                 surface_stages: Sequence[int] = (), surface: str = "cloud", approach_distance: float | None = None,
                 move_along_approach: bool = False):
        super().__init__()
        if not math.isfinite(move_gain) or move_gain <= 0:
            raise ValueError(f"move_gain must be a positive number, got {move_gain}")
        self.move_gain = float(move_gain)
        self.approach_distance = check_approach_distance(approach_distance)
        self.move_along_approach = bool(move_along_approach)
        self.surface_stages = check_surface_stages(surface_stages)
        self.surface = check_surface(surface, self.surface_stages)
        self.action_predictor = action_predictor
        self.encoder = encoder
        self.mode_selector = mode_selector
        self.sample = sample
        views = action_predictor.config.ortho_views()
        num_points = action_predictor.config.view_points if num_points is None else int(num_points)
        self.views_now = ObservationViews(views, num_points=num_points)
        self.views_init = ObservationViews(views, prefix=keys.OBS_INIT, num_points=num_points)
        self.in_keys = [*self.views_now.in_keys, *self.views_init.in_keys, keys.STAGE, keys.CLUSTER]
        self.out_keys = [keys.ACTION, keys.OBS_FEATURES, keys.GENERATED_EMBEDDING, keys.PREVIOUS_POSITION]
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
        cloud = {}

        def candidates(rows: torch.Tensor):  # O_init's points for the rows given, where their stage is on the surface
            if not bool(rows.any()):
                return None, None
            if not cloud:
                cloud["points"], _, cloud["mask"], _ = self.views_init.cloud(sub.clone(False))
            mask = cloud["mask"] & rows.to(cloud["mask"].device)[:, None]
            return cloud["points"], handle_points(cloud["points"], mask) if self.surface == "handles" else mask

        on_surface = torch.isin(stage.cpu(), torch.tensor(self.surface_stages, dtype=torch.long))
        cands, mask = candidates(on_surface)  # those stages' positions: points of the object as O_init saw it
        act = self.action_predictor.predict_keypose(inp, candidates=cands, candidate_mask=mask)
        if self.approach_distance is not None and bool(first.any()):
            act[:, :7] = torch.where(first.to(act.device)[:, None], self.behind_reach(inp, first, candidates), act[:, :7])
        prev = tensordict.get(keys.PREVIOUS_POSITION, None)
        last = (stage == NUM_STAGES - 1).to(act.device)
        if prev is not None and bool(last.any()) and (self.move_along_approach or self.move_gain != 1.0):
            start, pos = prev.reshape(-1, 3).to(act), act[:, :3]
            if self.move_along_approach:
                pos = self.along_approach(start, pos, act[:, 3:7])
            if self.move_gain != 1.0:
                pos = self.stretch(start, pos)
            act[:, :3] = torch.where(last[:, None], pos, act[:, :3])
        out = act.reshape(*tensordict.batch_size, -1).to(tensordict.device or "cpu")
        tensordict.set(keys.ACTION, out)
        tensordict.set(keys.PREVIOUS_POSITION, out[..., :3].clone())
        return tensordict

    def behind_reach(self, inp: TensorDictBase, first: torch.Tensor, candidates) -> torch.Tensor:
        """Initiation positions and rotations ``[B, 7]``: ``approach_distance`` behind the stage-1 pose estimated
        from ``inp``'s views (O_init's, in the ``first`` rows), with its rotation; ``candidates(rows)`` gives
        O_init's points for stage 1 where it is one of the ``surface_stages``."""
        reach_inp = inp.clone(False)
        reach_inp.set(keys.STAGE, torch.ones_like(inp.get(keys.STAGE)))
        cands, mask = candidates(first.cpu()) if 1 in self.surface_stages else (None, None)
        reach = self.action_predictor.predict_keypose(reach_inp, candidates=cands, candidate_mask=mask)
        q = reach[:, 3:7]
        return torch.cat([self.in_workspace(reach[:, :3] - self.approach_distance * quat_to_matrix(q)[..., :, 2]), q],
                         -1)

    def along_approach(self, start: torch.Tensor, end: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """``start`` moved ``|end - start|`` along the approach axis of ``q`` ``[B, 4]``, towards the side of
        ``end`` (``[B, 3]``), kept inside the predictor's workspace cube."""
        z = quat_to_matrix(q)[..., :, 2]
        move = end - start
        length = torch.sign((move * z).sum(-1, keepdim=True)) * move.norm(dim=-1, keepdim=True)
        return self.in_workspace(start + length * z)

    def stretch(self, start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
        """``start + move_gain * (end - start)`` ``[B, 3]``, kept inside the predictor's workspace cube."""
        return self.in_workspace(start + self.move_gain * (end - start))

    def in_workspace(self, positions: torch.Tensor) -> torch.Tensor:
        """``positions`` ``[B, 3]`` clamped into the predictor's workspace cube."""
        views = self.action_predictor.views
        center = views.center.to(positions)
        return positions.clamp(center - views.half_size, center + views.half_size)


def check_surface_stages(stages: Sequence[int]) -> tuple[int, ...]:
    """``stages`` as a sorted tuple of distinct stage indices; a ValueError names any that is not one of 0-3."""
    if isinstance(stages, (str, bytes)) or not isinstance(stages, Sequence | set | frozenset):
        raise ValueError(f"surface_stages must be a sequence of stage indices 0-{NUM_STAGES - 1}, got {stages!r}")
    bad = [s for s in stages if not isinstance(s, numbers.Integral) or isinstance(s, bool) or not 0 <= s < NUM_STAGES]
    if bad:
        raise ValueError(f"surface_stages must be stage indices 0-{NUM_STAGES - 1}, got {bad}")
    return tuple(sorted({int(s) for s in stages}))


def check_approach_distance(distance: float | None) -> float | None:
    """``distance`` as a float, or None; a ValueError for one that is not a positive finite number of metres."""
    if distance is None:
        return None
    if isinstance(distance, bool) or not isinstance(distance, numbers.Real) or not math.isfinite(distance) \
            or distance <= 0:
        raise ValueError(f"approach_distance must be a positive number of metres or None, got {distance!r}")
    return float(distance)


#: The point sets :class:`ActAIM2Policy` may choose its ``surface_stages``' positions among.
SURFACES = ("cloud", "handles")


def check_surface(surface: str, surface_stages: Sequence[int] | None = None) -> str:
    """``surface`` if it is one of :data:`SURFACES`, else a ValueError naming them. Given the
    ``surface_stages`` it goes with, ``"handles"`` with none is refused too (it would choose no stage's
    position)."""
    if surface not in SURFACES:
        raise ValueError(f"surface must be one of {SURFACES}, got {surface!r}")
    if surface != "cloud" and surface_stages is not None and not surface_stages:
        raise ValueError(f"surface={surface!r} chooses the positions of the surface_stages, and there are none: "
                         "name them (surface_stages=(1, 2), --surface-stages 1,2: the reaching and grasping poses)")
    return surface


def handle_points(points: torch.Tensor, mask: torch.Tensor, *, seed: int = 0) -> torch.Tensor:
    """``mask`` ``[B, P]`` narrowed, row by row, to the points of the handle-like segments of that row's cloud.

    Each row's points ``points[b][mask[b]]`` are segmented by
    :func:`~actaim2.collectors.samplers.handle_segments` (planes removed, DBSCAN, handle-like
    segments kept; RANSAC seeded by ``seed``, so one cloud always gives one answer), and only the
    points of its segments stay. A row with no point, or where no segment is found, keeps its mask.
    """
    from ..collectors.samplers import handle_segments

    if points.dim() != 3 or points.shape[-1] != 3 or mask.shape != points.shape[:2]:
        raise ValueError(f"handle_points: points must be [B, P, 3] and mask [B, P], got {tuple(points.shape)} and "
                         f"{tuple(mask.shape)}")
    out = mask.clone()
    for b in range(points.shape[0]):
        idx = torch.nonzero(mask[b]).reshape(-1)
        if not len(idx):
            continue
        segments = handle_segments(points[b, idx].double().cpu().numpy(), seed=seed)
        if not segments:
            continue
        keep = torch.as_tensor(np.concatenate([s.indices for s in segments]), dtype=torch.long, device=idx.device)
        row = torch.zeros_like(out[b])
        row[idx[keep]] = True
        out[b] = row
    return out
