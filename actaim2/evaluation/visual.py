"""Closed-loop episodes scored by the visual success filter: what a user without labels can measure.

With ``visual=`` an :class:`EpisodeChange`,
:func:`~actaim2.evaluation.closed_loop.evaluate_methods` keeps what the collection's part
rule reads of each episode (robot-hidden O_init against O_final), and :func:`visual_metrics`
judges the episodes as the collection judges its trajectories
(:func:`~actaim2.collectors.success.partwise_success`), the object's collected trajectories
(``reference``) in the groups. :func:`~actaim2.pipeline.select_action_predictor` chooses among
trainings of the action predictor so.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from .. import keys
from ..collectors import success as rule
from ..collectors.iterative import change_record, gt_mode, unpack_mask
from ..collectors.success import ChangeMask, TaskEmbedder
from ..envs.keypose import NUM_STAGES


class EpisodeChange:
    """A finished episode's ``"next"`` tensordict -> the visual filter's measures of it (a dict), or None.

    The measures are :func:`~actaim2.collectors.iterative.change_record`'s, the ones the collection
    keeps in each record's info, computed by ``embedder`` (default: the pixel encoder's
    :class:`~actaim2.collectors.success.TaskEmbedder`) and ``change`` (default:
    :class:`~actaim2.collectors.success.ChangeMask`'s defaults, the collection's) from the robot-hidden
    ``obs_init`` and ``obs_final`` of the episode's last step. None when the episode did not finish
    (a key pose was refused, so there is no O_final): :func:`visual_metrics` counts it a failure.
    The embedder must be the one the reference trajectories were scored with.
    """

    def __init__(self, embedder: TaskEmbedder | None = None, change: ChangeMask | None = None):
        self.embedder = embedder or TaskEmbedder()
        self.change = change or ChangeMask()

    @torch.no_grad()
    def __call__(self, nxt: TensorDictBase) -> dict | None:
        if nxt.batch_size != torch.Size([1]):
            raise ValueError(f"EpisodeChange scores one episode at a time, got batch size {tuple(nxt.batch_size)}")
        stage = nxt.get(keys.STAGE, None)
        if stage is not None and int(stage.reshape(-1)[0]) < NUM_STAGES:
            return None
        td = TensorDict({keys.OBS_INIT: nxt.get(keys.OBS_INIT), keys.OBS_FINAL: nxt.get(keys.OBS_FINAL)}, [1])
        return change_record(self.change(self.embedder(td))[0])


def _modes(passed: np.ndarray, mode: np.ndarray) -> Counter:
    return Counter(int(m) for m in mode[passed])


def _entropy(counts: Counter, total_modes: int) -> float:
    if total_modes <= 1 or not counts:
        return 0.0
    p = np.array(list(counts.values()), dtype=np.float64)
    p = p / p.sum()
    return float(max(0.0, -(p * np.log(p)).sum() / math.log(total_modes)))


def visual_metrics(result: dict, *, reference: dict[str, list[dict]] | None = None, ratio: float | None = None,
                   gt_threshold: float | None = None) -> dict:
    """Each method's episodes judged by the visual filter, per object and over all (no labels read).

    Args:
        result: :func:`~actaim2.evaluation.closed_loop.evaluate_methods`'s, run with ``visual=``
            (each object's method metrics hold ``visual``, one :class:`EpisodeChange` record or None
            per episode).
        reference: ``{object: [record infos]}``, the object's collected trajectories
            (:meth:`~actaim2.collectors.dataset.TrajectoryDataset.infos`); their changes join the
            groups the episodes are judged in. None: the episodes alone.
        ratio: the part rule's (default :data:`~actaim2.collectors.success.PART_RATIO`; a dataset's
            ``state.json`` says which it used).
        gt_threshold: for the ``validation`` entries only (default: the result's).

    Returns:
        ``{"objects": {obj: {method: m}}, "overall": {method: means of m}, "ratio"}``, with ``m``:

        - ``ssr``: the share of the method's episodes the filter passes;
        - ``modes``: the visual modes (a moving part and a direction, a group of the rule) its
          passed episodes reach, of ``modes_total``, the visual modes any passed episode or
          reference trajectory of the object reached;
        - ``entropy``: the entropy of its passed episodes over those modes, over ``log(modes_total)``;
        - ``validation``: the verdicts against the ground truth (``agreement``, the share of
          episodes judged as the ground truth has them; read for validation only).
    """
    reference = reference or {}
    gt_threshold = result.get("gt_threshold", 0.3) if gt_threshold is None else gt_threshold
    out: dict = {"objects": {}, "overall": {}}
    ratio = rule.PART_RATIO if ratio is None else ratio
    for obj, methods in result["objects"].items():
        missing = [name for name, m in methods.items() if "visual" not in m]
        if missing:
            raise KeyError(f"visual_metrics: {obj}'s episodes of {missing} have no visual records "
                           "(run evaluate_methods with visual=EpisodeChange(...))")
        rows = [r for r in reference.get(obj, []) if r is not None]
        owner = [None] * len(rows)
        for name, m in methods.items():
            for r in m["visual"]:
                rows.append(r)
                owner.append(name)
        done = np.array([r is not None for r in rows], dtype=bool)
        live = [r for r in rows if r is not None]
        passed, mode = np.zeros(len(rows), dtype=bool), np.full(len(rows), -1, dtype=np.int64)
        if live:
            depth = [r["change_depth"] for r in live]
            size = rule.change_size([r["score"] for r in live], [r["change_displacement"] for r in live])
            masks = np.stack([unpack_mask(r["change"]) for r in live])
            ok, part = rule.partwise_success(size, masks, ratio=ratio, depth_change=depth)
            passed[done] = ok
            mode[done] = np.where(part >= 0, 2 * part + (np.asarray(depth) > 0), -1)
        total = len(_modes(passed, mode))
        out["objects"][obj] = {}
        for name, m in methods.items():
            mine = np.array([o == name for o in owner], dtype=bool)
            counts = _modes(passed & mine, mode)
            truth = np.array([bool(gt_mode(d, gt_threshold)) for d in m["deltas"]], dtype=bool)
            mine_passed = passed[mine]
            out["objects"][obj][name] = {
                "n": int(mine.sum()), "ssr": round(float(mine_passed.mean()), 4) if mine.any() else 0.0,
                "modes": len(counts), "modes_total": total, "entropy": round(_entropy(counts, total), 4),
                "unfinished": int((~done & mine).sum()),
                "validation": {"agreement": round(float((mine_passed == truth).mean()), 4) if len(truth) == len(mine_passed)
                               and len(truth) else None, "gt_ssr": round(float(truth.mean()), 4) if len(truth) else 0.0},
            }
    per_method = defaultdict(list)
    for res in out["objects"].values():
        for name, m in res.items():
            per_method[name].append(m)
    for name, ms in per_method.items():
        agree = [m["validation"]["agreement"] for m in ms if m["validation"]["agreement"] is not None]
        out["overall"][name] = {
            **{k: round(float(np.mean([m[k] for m in ms])), 4) for k in ("ssr", "modes", "modes_total", "entropy")},
            "n": sum(m["n"] for m in ms),
            "validation": {"agreement": round(float(np.mean(agree)), 4) if agree else None,
                           "gt_ssr": round(float(np.mean([m["validation"]["gt_ssr"] for m in ms])), 4)}}
    out["ratio"] = ratio
    return out

