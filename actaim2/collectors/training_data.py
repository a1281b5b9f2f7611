"""From a collected :class:`~actaim2.collectors.dataset.TrajectoryDataset` to the models' training sets.

- :func:`mode_selector_data`: one sample per successful trajectory (by the
  visual filter): ``obs_features`` E(O_init) and ``task_embedding`` z.
- :func:`action_predictor_data`: four samples per successful trajectory, one per
  key pose i: the orthographic views of the observation the policy sees before
  executing a_i (O_init, robot hidden, for the first; O_{i-1} at the previous key
  pose for the others), z, the stage and a_i as the target.

The observation the policy sees is rendered by :class:`~actaim2.envs.transforms.ObservationViews`, the
same module the closed-loop policy uses, so training and execution match.
Ground truth is copied under ``validation`` for evaluation only.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from tqdm import tqdm

from .. import keys
from ..envs.geometry import OrthoViews
from ..envs.keypose import NUM_STAGES
from ..envs.transforms import ObservationViews
from .dataset import TrajectoryDataset
from .iterative import gt_mode


def successful_records(ds: TrajectoryDataset, threshold: float | None = None) -> list[dict]:
    """Infos of the trajectories the visual filter kept (its calibrated verdicts by default, else ``score >= threshold``)."""
    if threshold is None and ds.state.get("threshold") is None and "passed" not in ds.state:
        raise ValueError(f"{ds.root} has no calibrated success filter yet (collect a round first, or pass threshold=)")
    if threshold is not None:
        return [r for r in ds.infos() if r["score"] >= threshold]
    passed = ds.success_test()
    return [r for r in ds.infos() if passed(r)]


def _primary_mode(delta, gt_threshold: float) -> int:
    """Validation label of a trajectory: 2 j (+) or 2 j + 1 (-) of its largest joint change, -1 if none."""
    if not gt_mode(delta, gt_threshold):
        return -1
    j = max(range(len(delta)), key=lambda i: abs(delta[i]))
    return 2 * j + (0 if delta[j] > 0 else 1)


def mode_selector_data(ds: TrajectoryDataset, *, threshold: float | None = None, gt_threshold: float = 0.3) -> TensorDict:
    """``obs_features`` and ``task_embedding`` ``[M, V, D]`` of the successes, plus validation labels."""
    recs = successful_records(ds, threshold)
    if not recs:
        raise ValueError(f"{ds.root}: no trajectory passed the success filter")
    td = ds.stack([r["id"] for r in recs], select=[keys.OBS_FEATURES, keys.TASK_EMBEDDING])
    objects = sorted({r["object"] for r in recs})
    td.set((keys.VALIDATION, "mode"), torch.tensor([_primary_mode(r["validation"]["delta"], gt_threshold)
                                                    for r in recs]))
    td.set((keys.VALIDATION, "object"), torch.tensor([objects.index(r["object"]) for r in recs]))
    return td


def action_predictor_data(ds: TrajectoryDataset, views: OrthoViews, *, threshold: float | None = None,
                          num_points: int = 8192, progress: bool = True) -> TensorDict:
    """Key-pose samples ``[4 M]``: ``ortho_views``, ``task_embedding`` (flattened), ``stage``, ``action`` ``[8]``,
    ``obs_features`` and the record's index under ``("validation", "record")``."""
    recs = successful_records(ds, threshold)
    if not recs:
        raise ValueError(f"{ds.root}: no trajectory passed the success filter")
    render_init = ObservationViews(views, prefix=keys.OBS_INIT, num_points=num_points)
    render_kp = ObservationViews(views, prefix=keys.OBS_KEYPOSES, num_points=num_points)
    out = []
    for n, r in enumerate(tqdm(recs, desc="key-pose samples", disable=not progress)):
        rec = ds.load(r["id"]).to_tensordict()
        v0 = render_init(rec.select(*render_init.in_keys).unsqueeze(0)).get(keys.ORTHO_VIEWS)  # [1, V, C, S, S]
        kp = TensorDict({k: rec.get(k) for k in render_kp.in_keys}, [NUM_STAGES])
        vk = render_kp(kp).get(keys.ORTHO_VIEWS)  # [4, V, C, S, S]
        seen = torch.cat([v0, vk[: NUM_STAGES - 1]])  # before a_0: O_init; before a_i: O_{i-1}
        z = rec.get(keys.TASK_EMBEDDING).reshape(-1)
        out.append(TensorDict({
            keys.ORTHO_VIEWS: seen,
            keys.TASK_EMBEDDING: z.expand(NUM_STAGES, -1).clone(),
            keys.OBS_FEATURES: rec.get(keys.OBS_FEATURES).expand(NUM_STAGES, *rec.get(keys.OBS_FEATURES).shape).clone(),
            keys.STAGE: torch.arange(NUM_STAGES),
            keys.ACTION: rec.get(keys.ACTION),
            (keys.VALIDATION, "record"): torch.full((NUM_STAGES,), n),
        }, [NUM_STAGES]))
    return torch.cat(out)
