"""From a collected :class:`~actaim2.collectors.dataset.TrajectoryDataset` to the models' training sets.

- :func:`mode_selector_data`: one sample per successful trajectory (by the
  visual filter): ``obs_features`` E(O_init) and ``task_embedding`` z.
- :func:`action_predictor_data`: four samples per successful trajectory, one per
  key pose i: the orthographic views of the observation the policy sees before
  executing a_i (O_init, robot hidden, for the first; O_{i-1} at the previous key
  pose for the others), z, the stage and a_i as the target.

Both add a ``sample_weight`` (:func:`visual_mode_weights`) that :func:`~actaim2.trainers.fit`
draws minibatches by; ``min_share`` leaves out the moves that fall short of their way's largest
(:func:`successful_records`). The views are rendered by
:class:`~actaim2.envs.transforms.ObservationViews`, as in the closed-loop policy. Ground truth
is copied under ``validation`` for evaluation only.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from .. import keys
from ..envs.geometry import OrthoViews
from ..envs.keypose import NUM_STAGES
from ..envs.transforms import ObservationViews
from .dataset import TrajectoryDataset
from .iterative import gt_mode
from .success import change_size, group_shares


def successful_records(ds: TrajectoryDataset, threshold: float | None = None, *,
                       min_share: float | None = None) -> list[dict]:
    """Infos of the trajectories the visual filter kept (its calibrated verdicts by default, else ``score >= threshold``).

    ``min_share``: keep only those whose change is at least this share of the largest change of
    their visual way (:func:`change_shares`); None keeps every one the filter kept.
    """
    if threshold is None and ds.state.get("threshold") is None and "passed" not in ds.state:
        raise ValueError(f"{ds.root} has no calibrated success filter yet (collect a round first, or pass threshold=)")
    if threshold is not None:
        recs = [r for r in ds.infos() if r["score"] >= threshold]
    else:
        passed = ds.success_test()
        recs = [r for r in ds.infos() if passed(r)]
    if check_min_share(min_share) is None or not recs:
        return recs
    share = change_shares(ds, recs)
    return [r for r, v in zip(recs, share, strict=True) if v >= float(min_share)]


def _training_records(ds: TrajectoryDataset, threshold: float | None, *, min_share: float | None) -> list[dict]:
    """:func:`successful_records`, refusing a dataset where none is left (the models' training sets need one)."""
    recs = successful_records(ds, threshold, min_share=min_share)
    if not recs:
        raise ValueError(f"{ds.root}: no trajectory passed the success filter")
    return recs


def check_min_share(min_share: float | None) -> float | None:
    """``min_share`` as :func:`successful_records` takes it (None, or 0 to 1), else ValueError."""
    if min_share is not None and not 0.0 <= float(min_share) <= 1.0:
        raise ValueError(f"min_share is a share of a way's largest change: 0 to 1, got {min_share}")
    return min_share


def _visual_way(ds: TrajectoryDataset, rec: dict, *, directional: bool = True) -> tuple:
    """(object, part, towards-the-cameras-or-not) of a record, as the visual filter saw it (no ground truth)."""
    part = ds.state.get("parts", {}).get(rec["id"], -1)
    return (rec["object"], part, float(rec.get("change_depth", 0.0)) > 0 if directional else None)


def change_shares(ds: TrajectoryDataset, recs: list[dict]) -> np.ndarray:
    """``[M]``: each record's change over the largest change among ``recs`` of its visual way.

    The change is what the dataset's part rule compared (:func:`~actaim2.collectors.success.change_size`),
    the way the record's part and direction (:func:`~actaim2.collectors.success.group_shares`); a dataset
    judged by a threshold has one part per object and its scores are compared. No ground truth is read.
    """
    size, parts, depth = _change_sizes(ds, recs)
    return group_shares(size, parts, depth)


def _change_sizes(ds: TrajectoryDataset, recs: list[dict]) -> tuple[np.ndarray, list[int], list[float] | None]:
    """The records' change sizes, their part indices (-1: none) and their directions (None under the
    threshold rule), as :func:`change_shares` compares them."""
    st = ds.state
    part_rule = st.get("success_rule") == "part"
    ways = [_visual_way(ds, r, directional=part_rule) for r in recs]
    if part_rule:
        size = change_size([r["score"] for r in recs], [r["change_displacement"] for r in recs])
    else:
        size = np.asarray([r["score"] for r in recs], dtype=np.float64)
    index = {w[:2]: k for k, w in enumerate(dict.fromkeys(w[:2] for w in ways))}
    parts = [index[w[:2]] if (w[1] >= 0 or not part_rule) else -1 for w in ways]
    depth = [1.0 if w[2] else -1.0 for w in ways] if part_rule else None
    return np.asarray(size, dtype=np.float64), parts, depth


def visual_mode_weights(ds: TrajectoryDataset, recs: list[dict], *, min_count: int = 2) -> torch.Tensor:
    """``[M]`` weights of records ``recs``: 1 / the number of them that moved their object the same way,
    or 1 / ``min_count`` if fewer did. Each way of an object then weighs 1 in all, so an object
    counts as many times as it has ways to move. No ground truth is read.

    A way is the filter's own (object, part, towards-the-cameras-or-not): the part is the record's
    group in the part rule (``ds.state["parts"]``, see :func:`~actaim2.collectors.success.partwise_success`;
    one group per object when the dataset was judged by a threshold) and the direction the sign of its
    ``change_depth``. Default ``min_count`` chosen in docs/experiments/training-data.md.

    Raises:
        ValueError: ``min_count`` below 1.
    """
    if min_count < 1:
        raise ValueError(f"visual_mode_weights: min_count must be at least 1, got {min_count}")
    group = [_visual_way(ds, r) for r in recs]
    count = Counter(group)
    return torch.tensor([1.0 / max(count[g], min_count) for g in group], dtype=torch.float32)


def _primary_mode(delta, gt_threshold: float) -> int:
    """Validation label of a trajectory: 2 j (+) or 2 j + 1 (-) of its largest joint change, -1 if none."""
    if not gt_mode(delta, gt_threshold):
        return -1
    j = max(range(len(delta)), key=lambda i: abs(delta[i]))
    return 2 * j + (0 if delta[j] > 0 else 1)


def mode_selector_data(ds: TrajectoryDataset, *, threshold: float | None = None, gt_threshold: float = 0.3,
                       min_share: float | None = None) -> TensorDict:
    """``obs_features`` and ``task_embedding`` ``[M, V, D]`` of the successes (:func:`successful_records`,
    ``min_share``: only each visual way's largest changes), their ``sample_weight``
    (:func:`visual_mode_weights`), and validation labels: the ground-truth mode and, under
    ``("validation", "object")``, the object's index among the sorted names of the successes' objects."""
    recs = _training_records(ds, threshold, min_share=min_share)
    td = ds.stack([r["id"] for r in recs], select=[keys.OBS_FEATURES, keys.TASK_EMBEDDING])
    td.set(keys.SAMPLE_WEIGHT, visual_mode_weights(ds, recs))
    objects = sorted({r["object"] for r in recs})
    td.set((keys.VALIDATION, "mode"), torch.tensor([_primary_mode(r["validation"]["delta"], gt_threshold)
                                                    for r in recs]))
    td.set((keys.VALIDATION, "object"), torch.tensor([objects.index(r["object"]) for r in recs]))
    return td


def action_predictor_data(ds: TrajectoryDataset, views: OrthoViews, *, threshold: float | None = None,
                          num_points: int = 8192, progress: bool = True,
                          min_share: float | None = None) -> TensorDict:
    """Key-pose samples ``[4 M]``: ``ortho_views``, ``task_embedding`` (flattened), ``stage``, ``action`` ``[8]``,
    ``obs_features``, the record's ``sample_weight`` (:func:`visual_mode_weights`) on each of its key poses and
    the record's index under ``("validation", "record")`` (``min_share``: only each visual way's largest
    changes, see :func:`successful_records`)."""
    recs = _training_records(ds, threshold, min_share=min_share)
    weights = visual_mode_weights(ds, recs)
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
            keys.SAMPLE_WEIGHT: weights[n].expand(NUM_STAGES).clone(),
        }, [NUM_STAGES]))
    return torch.cat(out)
