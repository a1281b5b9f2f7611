"""Measure the visual success filter against ground truth on procedural objects.

Evaluation trajectories mix uniformly random key poses with scripted interactions
built from the procedural objects' known handles (each moving a part by a random
fraction of its range), used on an object only where a trial run shows that they
work there. Nothing is tuned on this data, and the filter never sees which
trajectories were scripted. Ground truth labels a trajectory a success when some
joint moved by at least ``gt_threshold`` of its range. Both rules are scored: one
threshold calibrated without labels on other objects, and the part rule
(:func:`~actaim2.collectors.success.partwise_success`), which needs enough
trajectories per object for each part's largest change to be a move to a limit.
"""

from __future__ import annotations

import numpy as np
from tensordict import TensorDictBase
from tqdm import tqdm

from .. import keys
from ..envs.keypose_env import KeyPoseEnv
from ..envs.scripted import interaction_catalog, scripted_keyposes
from .policies import UniformKeyPosePolicy
from .success import (
    PART_RATIO,
    ChangeMask,
    TaskEmbedder,
    change_size,
    classification_report,
    partwise_success,
    prediction_report,
    supervised_threshold,
    unsupervised_threshold,
)


def _execute(env: KeyPoseEnv, keyposes) -> TensorDictBase:
    td = env.reset()
    td.set(keys.ACTION, keyposes.to_action()[None])
    return env.step(td)["next"]


def workable_interactions(env: KeyPoseEnv, catalog: list[dict], *, amount: float = 0.5,
                          min_change: float = 0.3) -> list[dict]:
    """The entries of an :func:`~actaim2.envs.scripted.interaction_catalog` that work on ``env``'s object.

    Each is tried once, moving its part to the limit (``amount`` 0.5 from the
    middle); it is kept when its own joint moved by ``min_change`` of its range in
    the asked direction. This reads ground truth: it only chooses evaluation data.
    """
    base = env.base_env
    asset, placement = base.assets[0], base.placements[0]
    names = [j.name for j in asset.joints]
    kept = []
    for spec in catalog:
        try:
            kp = scripted_keyposes(asset, placement, amount=amount, **spec)
        except ValueError:
            continue
        moved = float(_execute(env, kp).get(keys.GT_DELTA)[0, names.index(spec["joint_name"])])
        if moved * spec["direction"] >= min_change:
            kept.append(spec)
    return kept


def collect_scored(objects, per_object: int, *, embedder: TaskEmbedder, scripted_fraction: float = 0.75,
                   max_amount: float = 0.7, camera_size: int = 64, seed: int = 0, gt_threshold: float = 0.3,
                   progress: bool = True) -> dict:
    """Run ``per_object`` trajectories on each object; return per-trajectory scores and labels.

    The interactions that work on an object (:func:`workable_interactions`) make a share
    ``scripted_fraction`` of its trajectories, each moving its part by a uniform ``0.05 ..
    max_amount`` of its range from the middle (0.5 reaches the limit). The rest, and all of an
    object with no workable interaction, are uniformly random key poses (as is a move too small
    to script).

    Returns ``{"object", "kind", "score", "mask", "depth", "displacement", "label", "change"}``
    lists (``mask``, ``depth``, ``displacement``: :class:`~actaim2.collectors.success.ChangeMask`'s
    outputs; ``change``: the largest ``|Δq| / range``) and ``"interactions"``: per object, how many
    catalog entries there were and how many worked.
    """
    rng = np.random.default_rng(seed)
    masker = ChangeMask()
    out = {"object": [], "kind": [], "score": [], "mask": [], "depth": [], "displacement": [],
           "label": [], "change": [], "interactions": {}}
    bar = tqdm(total=len(objects) * per_object, desc="success-filter trajectories", disable=not progress)
    for obj in objects:
        env = KeyPoseEnv(obj, camera_width=camera_size, camera_height=camera_size)
        try:
            base = env.base_env
            asset, placement = base.assets[0], base.placements[0]
            catalog = interaction_catalog(asset, placement)
            workable = workable_interactions(env, catalog)
            out["interactions"][obj] = {"catalog": len(catalog), "workable": len(workable)}
            policy = UniformKeyPosePolicy(base.workspace_bounds(margin=0.02), seed=int(rng.integers(1 << 31)))
            for _ in range(per_object):
                kp = None
                if workable and rng.random() < scripted_fraction:
                    spec = workable[int(rng.integers(len(workable)))]
                    amount = float(rng.uniform(0.05, max_amount))
                    try:
                        kp = scripted_keyposes(asset, placement, amount=amount, **spec)
                    except ValueError:  # a handle near its axis moved by a small amount: under 1 mm, no move to script
                        pass
                if kp is not None:
                    nxt, kind = _execute(env, kp), "scripted"
                else:
                    td = env.reset()
                    policy(td)
                    nxt, kind = env.step(td)["next"], "random"
                scored = masker(embedder(nxt.select(keys.OBS_INIT, keys.OBS_FINAL).clone(False)))
                change = float(nxt.get(keys.GT_DELTA).abs().max())
                out["object"].append(obj)
                out["kind"].append(kind)
                out["score"].append(float(scored.get(keys.SUCCESS_SCORE)[0]))
                out["mask"].append(scored.get(keys.CHANGE_MASK)[0].reshape(-1).tolist())
                out["depth"].append(float(scored.get(keys.CHANGE_DEPTH)[0]))
                out["displacement"].append(float(scored.get(keys.CHANGE_DISPLACEMENT)[0]))
                out["change"].append(change)
                out["label"].append(change >= gt_threshold)
                bar.update(1)
        finally:
            env.close()
    bar.close()
    return out


def evaluate_success_filter(eval_objects, calib_objects, *, trajectories: int, calib_trajectories: int,
                            embedder: TaskEmbedder | None = None, camera_size: int = 64, seed: int = 0,
                            gt_threshold: float = 0.3, part_ratio: float = PART_RATIO, scripted_fraction: float = 0.75,
                            max_amount: float = 0.7, progress: bool = True) -> dict:
    """Calibrate the threshold without labels on ``calib_objects``, score it on ``eval_objects``.

    The top-level figures are the threshold's; ``part_rule`` holds the part rule's, at ``part_ratio``,
    on the same ``eval_objects`` trajectories (overall, per object and per kind).
    """
    embedder = embedder or TaskEmbedder()
    per_eval = max(1, -(-trajectories // len(eval_objects)))
    per_calib = max(1, -(-calib_trajectories // len(calib_objects)))
    calib = collect_scored(calib_objects, per_calib, embedder=embedder, camera_size=camera_size, seed=seed + 1,
                           gt_threshold=gt_threshold, scripted_fraction=scripted_fraction, max_amount=max_amount,
                           progress=progress)
    ev = collect_scored(eval_objects, per_eval, embedder=embedder, camera_size=camera_size, seed=seed,
                        gt_threshold=gt_threshold, scripted_fraction=scripted_fraction, max_amount=max_amount,
                        progress=progress)
    t = unsupervised_threshold(calib["score"], seed=seed)
    rep = classification_report(ev["score"], ev["label"], t)
    gt_t = supervised_threshold(ev["score"], ev["label"])
    rep.update({
        "encoder": getattr(embedder.encoder.image_encoder, "source", type(embedder.encoder.image_encoder).__name__),
        "calibration": "unsupervised two-component mixture on log scores, calibration objects only",
        "calibration_objects": list(calib_objects), "eval_objects": list(eval_objects),
        "calibration_n": len(calib["score"]), "gt_threshold": gt_threshold, "scripted_fraction": scripted_fraction,
        "max_amount": max_amount, "scripted_interactions": ev["interactions"],
        "oracle_threshold": gt_t, "oracle_balanced_accuracy": classification_report(ev["score"], ev["label"], gt_t)["balanced_accuracy"],
        "by_kind": {k: classification_report([s for s, kk in zip(ev["score"], ev["kind"], strict=True) if kk == k],
                                             [y for y, kk in zip(ev["label"], ev["kind"], strict=True) if kk == k], t)
                    for k in sorted(set(ev["kind"]))},
    })
    rep["part_rule"] = part_rule_report(ev, ratio=part_ratio)
    rep["_scores"] = {"eval": ev, "calibration": calib}
    return rep


def part_rule_report(scored: dict, *, ratio: float = PART_RATIO) -> dict:
    """The part rule's verdicts on :func:`collect_scored`'s trajectories, object by object, against their labels,
    as the collection judges them (:func:`~actaim2.collectors.success.change_size`, each direction of a part's
    move against its own largest change)."""
    obj, masks = np.asarray(scored["object"]), np.asarray(scored["mask"], dtype=bool)
    depth = np.asarray(scored["depth"])
    size = change_size(scored["score"], scored["displacement"])
    label, kind = np.asarray(scored["label"], dtype=bool), np.asarray(scored["kind"])
    passed = np.zeros(len(size), dtype=bool)
    for o in dict.fromkeys(scored["object"]):
        m = obj == o
        passed[m] = partwise_success(size[m], masks[m], ratio=ratio, depth_change=depth[m])[0]
    return {**prediction_report(passed, label), "ratio": ratio,
            "by_object": {o: prediction_report(passed[obj == o], label[obj == o]) for o in dict.fromkeys(scored["object"])},
            "by_kind": {k: prediction_report(passed[kind == k], label[kind == k]) for k in sorted(set(scored["kind"]))}}
