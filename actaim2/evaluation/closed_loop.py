"""Closed-loop evaluation in simulation: execute each method on each object and score the modes it reaches.

Every method runs the same number of episodes on the same objects in the same stepwise :class:`~actaim2.envs.KeyPoseEnv`
(one key pose per step, O_i after each). Policies conditioned on a cluster (ActAIM2, the VQ-VAE variant) run ``samples``
episodes per cluster; the others run as many episodes in all.

Scores (ground truth, read after the episode for scoring only):

- ``ssr``: sample success rate, the share of episodes that moved some joint by at least ``gt_threshold`` of its range,
  with ``ssr_ci``, its 95 % Wilson interval;
- ``modes_found`` of ``modes_total`` (two per joint): distinct (joint, direction) pairs reached by successful episodes;
- ``normalized_entropy``: entropy of the successful episodes' modes (the largest joint change of each) over
  ``log(modes_total)``;
- ``discovery``: the modes expected in ``b`` of the episodes, ``b`` = 1 to all (:func:`discovery_curve`).
"""

from __future__ import annotations

import math
import zlib
from collections import defaultdict
from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import step_mdp
from tqdm import tqdm

from .. import keys
from ..collectors.iterative import gt_mode
from ..envs.keypose import NUM_STAGES


def run_episode(env, *, policy=None, trajectory: torch.Tensor | None = None, cluster: int | None = None,
                frames: list | None = None, on_finish: Callable | None = None) -> list[float]:
    """One stepwise episode; returns the joints' changes (share of range, validation only).

    Either ``trajectory``, a callable mapping the reset observation to key poses ``[1, 4, 8]`` (a sampler), or
    ``policy``, a stepwise policy writing one key pose per step (e.g. :class:`~actaim2.modules.policy.ActAIM2Policy`).
    ``frames`` collects the first camera's RGB after reset and each key pose; ``on_finish`` gets the last step's
    ``"next"`` tensordict (O_init and O_final, robot hidden; e.g. :class:`~actaim2.evaluation.visual.EpisodeChange`)."""
    td = env.reset()
    if cluster is not None:
        td.set(keys.CLUSTER, torch.tensor([int(cluster)]))
    plan = trajectory(td.clone()) if trajectory is not None else None
    if frames is not None:
        frames.append(td.get(keys.RGB)[0, 0].cpu().numpy())
    out = None
    for i in range(NUM_STAGES):
        if plan is not None:
            td.set(keys.ACTION, plan[:, i])
        else:
            policy(td)
        out = env.step(td)
        if frames is not None:
            frames.append(out.get(("next", keys.RGB))[0, 0].cpu().numpy())
        td = step_mdp(out)
    nxt = out.get("next")
    if on_finish is not None:
        on_finish(nxt)
    return _joint_changes(nxt)


def _joint_changes(nxt: TensorDictBase) -> list[float]:
    """The object's joints' changes since reset (share of each range) in a step's ``"next"`` tensordict."""
    mask = nxt.get(keys.GT_DOF_MASK).reshape(-1).bool()
    return [float(d) for d in nxt.get(keys.GT_DELTA).reshape(-1)[mask]]


def wilson_interval(successes: int, n: int, *, z: float = 1.96) -> list[float]:
    """The Wilson score interval of a success rate, ``[low, high]`` (95 % for ``z`` 1.96).

    Examples:
        >>> wilson_interval(8, 10)
        [0.4902, 0.9433]
        >>> wilson_interval(0, 4)
        [0.0, 0.4899]
    """
    if n <= 0:
        raise ValueError(f"wilson_interval needs at least one episode, got n={n}")
    if not 0 <= successes <= n:
        raise ValueError(f"wilson_interval: {successes} successes out of {n} episodes")
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(max(0.0, centre - half), 4), round(min(1.0, centre + half), 4)]


def discovery_curve(deltas, *, gt_threshold: float = 0.3) -> np.ndarray:
    """``[n]``: the modes found by ``b`` of ``n`` episodes, ``b`` = 1 ... n, expected over every choice of them.

    The rarefaction curve of ``modes_found``, exact rather than resampled: a mode that ``c`` of the episodes reach (a
    joint moved by ``gt_threshold`` of its range, in one direction) is among ``b`` episodes drawn without replacement
    with probability ``1 - C(n - c, b) / C(n, b)``, summed over the modes (the last value is ``modes_found``).

    Examples:
        >>> discovery_curve([[0.5], [0.5], [-0.5], [0.0]]).round(3).tolist()  # 0+ twice, 0- once
        [0.75, 1.333, 1.75, 2.0]
    """
    d = np.asarray(deltas, dtype=np.float64)
    if d.ndim != 2 or len(d) == 0:
        raise ValueError(f"discovery_curve needs deltas [episodes, joints], got shape {d.shape}")
    moved = np.abs(d) >= gt_threshold
    reach = np.concatenate([(moved & (d > 0)).sum(0), (moved & (d < 0)).sum(0)])  # [2 J] episodes per mode
    return _expected_found(reach, len(d), len(d))


def _expected_found(reach: np.ndarray, n: int, upto: int) -> np.ndarray:
    """``[..., upto]``: modes expected among ``b`` = 1 ... ``upto`` of ``n`` episodes, ``reach`` ``[..., modes]`` of
    them reaching each mode. ``b`` episodes all miss a mode that ``c`` reach with probability
    ``prod_{i < b} (n - c - i) / (n - i)``."""
    i = np.arange(upto)
    miss = np.cumprod(np.clip(n - reach[..., None] - i, 0, None) / (n - i), axis=-1)  # [..., modes, upto]
    return (1.0 - miss).sum(-2)


def mode_metrics(deltas: list[list[float]], *, gt_threshold: float = 0.3) -> dict:
    """``ssr`` (with ``successes`` and ``ssr_ci``), ``modes_found``, ``modes_total``, ``normalized_entropy`` and
    ``discovery`` (:func:`discovery_curve`) of a list of episodes' joint changes."""
    if not deltas:
        raise ValueError("mode_metrics needs at least one episode")
    succ = [d for d in deltas if gt_mode(d, gt_threshold)]
    found = {a for d in succ for a in gt_mode(d, gt_threshold).split(",")}
    ent = float(resampled_metrics(deltas, np.arange(len(deltas))[None], gt_threshold=gt_threshold)
                ["normalized_entropy"][0])
    curve = [round(float(v), 4) for v in discovery_curve(deltas, gt_threshold=gt_threshold)]
    return {"n": len(deltas), "ssr": round(len(succ) / len(deltas), 4), "successes": len(succ),
            "ssr_ci": wilson_interval(len(succ), len(deltas)), "modes_found": len(found),
            "modes_total": 2 * len(deltas[0]), "normalized_entropy": round(ent, 4), "modes": sorted(found),
            "discovery": curve}


_MEANS = ("ssr", "modes_found", "modes_total", "normalized_entropy")


def _summary(rows: list[dict]) -> dict:
    """Means over objects of the per-object metrics (``discovery``: up to the fewest episodes any object had); ``n``,
    ``successes`` and ``ssr_ci`` of the pooled episodes."""
    out = {k: round(float(np.mean([r[k] for r in rows])), 4) for k in _MEANS}
    n, won = sum(r["n"] for r in rows), sum(r["successes"] for r in rows)
    out.update(n=n, successes=won, ssr_ci=wilson_interval(won, n))
    b = min(len(r["discovery"]) for r in rows)
    out["discovery"] = [round(float(v), 4) for v in np.mean([r["discovery"][:b] for r in rows], axis=0)]
    return out


#: The metrics :func:`compare_methods` compares (higher is better for each).
COMPARED = ("ssr", "modes_found", "normalized_entropy")

#: How far from 0 an interval's bound must lie for :func:`compare_methods` to call a gap ahead or behind.
_TIE = 1e-9


def resampled_metrics(deltas, index: np.ndarray, *, gt_threshold: float = 0.3,
                      budget: int | None = None) -> dict[str, np.ndarray]:
    """:func:`mode_metrics`'s ``ssr``, ``modes_found`` and ``normalized_entropy`` of many resamples at once.

    ``deltas`` ``[n, J]`` are one method's episodes on one object; ``index`` ``[B, m]`` picks the episodes of each of
    ``B`` resamples. Returns ``{metric: [B]}``; the identity ``index`` (``np.arange(n)[None]``) gives
    :func:`mode_metrics`'s values. With ``budget`` (at most ``m``), also ``modes_at_budget``: each resample's
    :func:`discovery_curve` at ``budget`` episodes."""
    d = np.asarray(deltas, dtype=np.float64)
    if d.ndim != 2 or len(d) == 0:
        raise ValueError(f"resampled_metrics needs deltas [episodes, joints], got shape {d.shape}")
    D = d[np.asarray(index)]  # [B, m, J]
    J = D.shape[-1]
    if budget is not None and not 1 <= budget <= D.shape[1]:
        raise ValueError(f"resampled_metrics: budget {budget} is not between 1 and the {D.shape[1]} episodes drawn")
    if J == 0:  # an object with no joint: nothing can move
        return {k: np.zeros(D.shape[0]) for k in COMPARED + (() if budget is None else ("modes_at_budget",))}
    moved = np.abs(D) >= gt_threshold
    success = moved.any(-1)  # [B, m]
    found = (moved & (D > 0)).any(1).sum(-1) + (moved & (D < 0)).any(1).sum(-1)
    extra = {}
    if budget is not None:  # discovery_curve's formula on each resample's counts
        reach = np.concatenate([(moved & (D > 0)).sum(1), (moved & (D < 0)).sum(1)], -1)  # [B, 2 J]
        extra["modes_at_budget"] = _expected_found(reach, D.shape[1], budget)[:, -1]
    j = np.abs(D).argmax(-1)  # each episode's primary mode: its largest change, with its sign
    primary = 2 * j + (np.take_along_axis(D, j[..., None], -1)[..., 0] <= 0)
    counts = np.zeros((D.shape[0], 2 * J))
    np.add.at(counts, (np.repeat(np.arange(D.shape[0]), D.shape[1]), primary.reshape(-1)), success.reshape(-1))
    p = counts / np.maximum(counts.sum(-1, keepdims=True), 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        plogp = np.where(p > 0, p * np.log(p), 0.0)
    ent = np.maximum(0.0, -plogp.sum(-1) / math.log(2 * J)) + 0.0  # + 0.0: a lone mode's -0.0 reads 0.0
    return {"ssr": success.mean(-1), "modes_found": found.astype(np.float64), "normalized_entropy": ent, **extra}


def _budget(result: dict, budget: int | None, lengths: list[int], caller: str) -> int | None:
    """The budget a comparison or a table counts: ``budget`` (None: the result's ``num_clusters``), or None where there
    is none, where some object had fewer episodes, or where none had more (there modes_found says it all)."""
    budget = result.get("num_clusters") if budget is None else budget
    if budget is None:
        return None
    if budget < 1:
        raise ValueError(f"{caller}: budget must be at least one episode, got {budget}")
    return budget if lengths and min(lengths) >= budget and max(lengths) > budget else None


def compare_methods(result: dict, method: str = "actaim2", *, objects=None, resamples: int = 2000,
                    level: float = 0.95, seed: int = 0, budget: int | None = None,
                    resample_objects: bool = False) -> dict:
    """How ``method`` stands against every other method of an :func:`evaluate_methods` result, with intervals.

    For every other method and each metric of :data:`COMPARED`: the ``difference`` of the means over ``objects``
    (default: all), ``method`` minus the other, and its bootstrap ``interval`` at ``level`` (each object's episodes
    resampled with replacement, for each method on its own, ``resamples`` times). The ``verdict`` is ``"ahead"`` when
    the interval lies above 0, ``"behind"`` when below, else ``"tied"``: a gap that a few episodes more or less could
    close is a tie. ``goal_met`` is the ActAIM2 issue's criterion: ahead of every other method on ``modes_found`` and
    ``normalized_entropy`` and behind none on ``ssr``.

    Each row also has ``modes_at_budget``, compared alike but not part of the goal: the modes found in ``budget``
    episodes per object, expected (:func:`discovery_curve`); by default the result's ``num_clusters`` (one episode per
    cluster); none where it has none, where an object had fewer episodes, or where none had more. With
    ``resample_objects`` each resample also draws the objects, with replacement and the same ones for both methods:
    would the verdict hold on other objects like these.

    Raises:
        KeyError: ``method`` or an object is not in the result.
        ValueError: the result has no episodes (``deltas``; made before they were kept).
    """
    per_object = result["objects"]
    objects = list(objects or per_object)
    missing = [o for o in objects if o not in per_object]
    if missing:
        raise KeyError(f"compare_methods: the result has no objects {missing}; it has {sorted(per_object)}")
    names = list(per_object[objects[0]])
    if method not in names:
        raise KeyError(f"compare_methods: no method {method!r} in the result; it has {names}")
    for o in objects:
        for name in names:
            if "deltas" not in per_object[o].get(name, {}):
                raise ValueError(f"compare_methods: {name!r} on {o} has no episodes ('deltas'): evaluate again "
                                 "with this version, whose evaluate_methods keeps them")
    rng, threshold = np.random.default_rng(seed), result.get("gt_threshold", 0.3)
    budget = _budget(result, budget, [len(per_object[o][name]["deltas"]) for o in objects for name in names],
                     "compare_methods")
    metrics = COMPARED + (() if budget is None else ("modes_at_budget",))
    at_budget = {} if budget is None else {
        (o, name): float(discovery_curve(per_object[o][name]["deltas"], gt_threshold=threshold)[budget - 1])
        for o in objects for name in names}

    def value(o, name, k):
        return at_budget[o, name] if k == "modes_at_budget" else per_object[o][name][k]

    # each resample's objects: all of them once, or (resample_objects) as many drawn with replacement,
    # as a count per object [B, O] shared by every method
    picks = np.ones((resamples, len(objects)))
    if resample_objects:
        drawn = rng.integers(0, len(objects), (resamples, len(objects)))
        picks = np.stack([(drawn == i).sum(1) for i in range(len(objects))], 1).astype(np.float64)
    draws = {}  # {name: {metric: [B]}}, the means over objects of each resample
    for name in names:
        acc = {k: np.zeros(resamples) for k in metrics}
        for i, o in enumerate(objects):
            d = per_object[o][name]["deltas"]
            r = resampled_metrics(d, rng.integers(0, len(d), (resamples, len(d))), gt_threshold=threshold,
                                  budget=budget)
            for k in metrics:
                acc[k] += picks[:, i] * r[k] / len(objects)
        draws[name] = acc
    tail = (1 - level) / 2
    out = {"method": method, "objects": objects, "resamples": resamples, "level": level, "budget": budget,
           "resample_objects": bool(resample_objects), "baselines": {}}
    for name in names:
        if name == method:
            continue
        row = {}
        for k in metrics:
            diff = float(np.mean([value(o, method, k) - value(o, name, k) for o in objects]))
            lo, hi = np.quantile(draws[method][k] - draws[name][k], [tail, 1 - tail])
            # the means add up floats (three thirds less one is 1e-16, not 0): a bound within _TIE of 0 is 0
            verdict = "ahead" if lo > _TIE else "behind" if hi < -_TIE else "tied"
            row[k] = {"difference": round(diff, 4), "interval": [round(float(lo), 4), round(float(hi), 4)],
                      "verdict": verdict}
        out["baselines"][name] = row
    out["goal_met"] = bool(out["baselines"]) and all(
        r["modes_found"]["verdict"] == "ahead" and r["normalized_entropy"]["verdict"] == "ahead"
        and r["ssr"]["verdict"] != "behind" for r in out["baselines"].values())
    return out


def evaluate_methods(objects, methods: dict[str, dict], *, env_fn: Callable, num_clusters: int, samples: int = 2,
                     gt_threshold: float = 0.3, video_object: str | None = None, progress: bool = True,
                     seed: int = 0, visual: Callable | None = None) -> dict:
    """Run every method on every object; returns per object and per category metrics.

    Args:
        objects: object specs.
        methods: ``{name: {"policy": stepwise policy, "conditioned": bool}}`` or
            ``{name: {"sampler": factory(env) -> module writing [B, 4, 8] actions}}``; an entry's ``"draws"``: the name
            whose draws the method takes (default its own, see ``seed``), so that methods differing by one part
            (trainings of a predictor) see the same latents.
        env_fn: ``env_fn(obj)`` -> a stepwise env (with the fused cloud samplers read).
        num_clusters: K; conditioned policies run ``samples`` episodes per cluster, the others ``K * samples`` episodes.
        video_object: record per-cluster frames of the conditioned methods on this object.
        seed: the policies' draws on each object come from torch's generator seeded with :func:`episode_seed` of
            ``seed``, the object and the method, inside :func:`torch.random.fork_rng` (the caller's generator is left as
            it was): a method's episodes do not depend on which others ran. The baselines' samplers take their own seed.
        visual: an :class:`~actaim2.evaluation.visual.EpisodeChange`, whose measures of each episode the metrics keep
            under ``visual`` for :func:`~actaim2.evaluation.visual.visual_metrics` (the episodes judged without labels).

    Returns:
        ``{"objects": {obj: {method: metrics}}, "categories": {cat: {method: means}}, "overall": {method: means},
        "gt_threshold", "num_clusters", "frames": {method: {cluster: [frames]}}}``; each object's metrics keep its
        episodes' normalised joint changes under ``deltas`` (``[episodes, joints]``, cluster by cluster).
    """
    per_object: dict = {}
    frames: dict = defaultdict(dict)
    total = len(objects) * len(methods) * num_clusters * samples
    bar = tqdm(total=total, desc="closed-loop episodes", disable=not progress, unit="ep")
    for obj in objects:
        env = env_fn(obj)
        try:
            per_object[obj] = {}
            for name, m in methods.items():
                sampler = m["sampler"](env) if "sampler" in m else None
                with torch.random.fork_rng():
                    torch.manual_seed(episode_seed(seed, obj, m.get("draws", name)))
                    seen = [] if visual is not None else None
                    deltas = _episodes(
                        env, m, sampler, frames[name], num_clusters=num_clusters, samples=samples,
                        record=obj == video_object and bool(m.get("conditioned")), bar=bar,
                        on_finish=None if visual is None else (lambda nxt, seen=seen: seen.append(visual(nxt))))
                per_object[obj][name] = mode_metrics(deltas, gt_threshold=gt_threshold)
                if seen is not None:
                    per_object[obj][name]["visual"] = seen
                per_object[obj][name]["deltas"] = deltas  # unrounded, for compare_methods
        finally:
            env.close()
    bar.close()
    out = _summarised(per_object, gt_threshold)
    out["num_clusters"] = num_clusters  # the budget of one episode per cluster, for markdown_tables
    out["frames"] = {name: fr for name, fr in frames.items() if fr}
    return out


def episode_seed(seed: int, obj: str, method: str) -> int:
    """The seed of ``method``'s draws on ``obj`` in :func:`evaluate_methods`: ``seed`` mixed with a CRC-32 of the two
    names (stable across processes and Python versions, unlike ``hash``)."""
    return (int(seed) * 1_000_003 + zlib.crc32(f"{obj}/{method}".encode())) % (2**63)


def _episodes(env, m: dict, sampler, frames: dict, *, num_clusters: int, samples: int, record: bool,
              bar, on_finish: Callable | None = None) -> list[list[float]]:
    """One method's episodes on one object, cluster by cluster: their joint changes; with ``record`` the first episode
    of each cluster keeps its frames in ``frames[cluster]``; ``on_finish`` as :func:`run_episode`'s."""
    deltas = []
    for k in range(num_clusters):
        for s in range(samples):
            fr = [] if record and s == 0 else None
            if sampler is not None:
                d = run_episode(env, trajectory=lambda td, smp=sampler: smp(td).get(keys.ACTION), on_finish=on_finish)
            else:
                d = run_episode(env, policy=m["policy"], cluster=k if m.get("conditioned") else 0, frames=fr,
                                on_finish=on_finish)
            if fr is not None:
                frames[k] = fr
            deltas.append(d)
            bar.update(1)
    return deltas


def _summarised(per_object: dict, gt_threshold: float) -> dict:
    """The result of :func:`evaluate_methods` around its per-object metrics: the means per category and over all."""
    cats: dict = defaultdict(lambda: defaultdict(list))
    for obj, res in per_object.items():
        for name, r in res.items():
            cats[obj.split(":")[0]][name].append(r)
    names = list(next(iter(per_object.values()), {}))
    categories = {c: {name: _summary(rows) for name, rows in ms.items()} for c, ms in cats.items()}
    overall = {name: _summary([r[name] for r in per_object.values()]) for name in names}
    return {"objects": per_object, "categories": categories, "overall": overall, "gt_threshold": gt_threshold}


def merge_results(*results: dict, runs: Sequence[str] | None = None) -> dict:
    """Pool the episodes of several :func:`evaluate_methods` results (JSON-loaded or not) into one.

    Each object's metrics are computed again from the pooled episodes (``deltas``) of every result that ran that method
    on it: repetitions with another ``seed``, or methods evaluated apart (``actaim2 evaluate policy --methods ...``). A
    ``comparison`` in the inputs is dropped (run :func:`compare_methods` on the merge). The episodes' ``visual`` records
    (``evaluate_methods``' ``visual=``) pool with them where every pooled result has them. ``runs`` names the run (the
    collection and models) behind each result: results of one run pool, those of different runs stay apart, each object
    once per run as ``"<object>@<run>"``, which the means and :func:`compare_methods` take as objects of their own.

    Raises:
        ValueError: no results; thresholds that differ; a method on an object without episodes, or with episodes of
            another number of joints; objects left with different methods; ``runs`` not one non-empty name per result,
            or a name with an ``@``.
    """
    if not results:
        raise ValueError("merge_results needs at least one result")
    if runs is not None:
        runs = [str(r) for r in runs]
        if len(runs) != len(results):
            raise ValueError(f"merge_results: {len(runs)} run names for {len(results)} results; give one per result")
        bad = [r for r in runs if not r or "@" in r]
        if bad:
            raise ValueError(f"merge_results: run names must be non-empty and without '@', got {bad}")
    thresholds = {float(r.get("gt_threshold", 0.3)) for r in results}
    if len(thresholds) > 1:
        raise ValueError(f"merge_results: the results were scored at different gt_thresholds {sorted(thresholds)}")
    threshold = thresholds.pop()
    pooled: dict = {}
    visual: dict = {}  # the episodes' visual records (evaluate_methods' visual=); None once a part pooled has none
    for i, r in enumerate(results):
        for obj, ms in r["objects"].items():
            for name, m in ms.items():
                if "deltas" not in m:
                    raise ValueError(f"merge_results: {name!r} on {obj} in result {i} has no episodes ('deltas')")
                key = obj if runs is None else f"{obj}@{runs[i]}"
                pooled.setdefault(key, {}).setdefault(name, []).extend(m["deltas"])
                records = visual.setdefault(key, {}).setdefault(name, [])
                if records is not None:
                    visual[key][name] = [*records, *m["visual"]] if "visual" in m else None
    per_object = {}
    for obj, ms in pooled.items():
        per_object[obj] = {}
        for name, deltas in ms.items():
            joints = {len(d) for d in deltas}
            if len(joints) > 1:
                raise ValueError(f"merge_results: {name!r} on {obj} has episodes of {sorted(joints)} joints: "
                                 "the results are of different objects under one name")
            per_object[obj][name] = mode_metrics(deltas, gt_threshold=threshold)
            per_object[obj][name]["deltas"] = deltas
            if visual[obj][name] is not None:
                per_object[obj][name]["visual"] = visual[obj][name]
    sets = {obj: sorted(ms) for obj, ms in per_object.items()}
    if len({tuple(v) for v in sets.values()}) > 1:
        raise ValueError(f"merge_results: the objects were evaluated with different methods {sets}")
    out = _summarised(per_object, threshold)
    clusters = {r.get("num_clusters") for r in results}
    if len(clusters) == 1 and None not in clusters:  # kept only where every result agrees on it
        out["num_clusters"] = clusters.pop()
    return out


def markdown_tables(result: dict, *, budget: int | None = None) -> str:
    """One markdown table per category (methods as rows), then the overall means, then the result's ``comparison``.

    The ssr column gives the pooled episodes' 95 % interval after the mean, where the result has it. A column gives the
    modes found in ``budget`` episodes per object, expected (:func:`discovery_curve`), where every object had that many
    and some more; by default the result's ``num_clusters``, one episode per cluster."""
    lines = []
    blocks = list(result["categories"].items()) + [("all objects", result["overall"])]
    for cat, ms in blocks:
        at = _budget(result, budget, [len(r.get("discovery", ())) for r in ms.values()], "markdown_tables")
        head = f" modes found in {at} episodes |" if at else ""
        lines += [f"### {cat}", "", "| method | ssr (95 % interval) | episodes | modes found | modes total "
                  f"| normalised entropy |{head}", "|---|---|---|---|---|---|" + ("---|" if at else "")]
        for name, r in ms.items():
            ci = f" ({r['ssr_ci'][0]:.2f}-{r['ssr_ci'][1]:.2f})" if "ssr_ci" in r else ""
            cell = f" {r['discovery'][at - 1]:.2f} |" if at else ""
            lines.append(f"| {name} | {r['ssr']:.3f}{ci} | {r.get('n', '')} | {r['modes_found']:.2f} | "
                         f"{r['modes_total']:.2f} | {r['normalized_entropy']:.3f} |{cell}")
        lines.append("")
    if result.get("comparison"):
        lines += comparison_table(result["comparison"])
    return "\n".join(lines)


def comparison_table(comparison: dict) -> list[str]:
    """The markdown lines of a :func:`compare_methods` result: one row per baseline, then the verdict."""
    c = comparison
    lines = [f"### {c['method']} against each baseline", "",
             f"Difference of the means over objects ({c['method']} minus the baseline), its "
             f"{round(100 * c['level'])} % bootstrap interval ({c['resamples']} resamples of "
             + ("the objects and of each one's episodes" if c.get("resample_objects") else "each object's episodes")
             + ") and the verdict: ahead or behind when the interval excludes 0, tied otherwise.", ""]
    at = c.get("budget") is not None and all("modes_at_budget" in r for r in c["baselines"].values())
    cols = COMPARED + (("modes_at_budget",) if at else ())
    if at:
        lines += [f"The last column compares the modes found in {c['budget']} episodes per object, expected over "
                  "every choice of them (not part of the goal): what all the episodes found, a sampler that "
                  "draws enough of them reaches too.", ""]
    lines += ["| baseline | ssr | modes found | normalised entropy |" + (f" modes found in {c['budget']} episodes |"
                                                                       if at else ""),
              "|---|---|---|---|" + ("---|" if at else "")]
    for name, row in c["baselines"].items():
        cells = [f"{row[k]['difference']:+.3f} ({row[k]['interval'][0]:+.2f} to {row[k]['interval'][1]:+.2f}) "
                 f"{row[k]['verdict']}" for k in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", f"Goal (ahead of every baseline on modes found and normalised entropy, behind none on ssr): "
              f"**{'met' if c['goal_met'] else 'not met'}**.", ""]
    return lines


def methods_figure(result: dict, path, *, budget: int | None = None) -> str:
    """Bar charts of ssr, modes found / total and normalised entropy per method (all objects), and, where the result has
    them, the methods' discovery curves (:func:`discovery_curve`, means over objects), ``budget`` episodes marked (by
    default the result's ``num_clusters``, one per cluster)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ov = result["overall"]
    names = list(ov)
    budget = result.get("num_clusters") if budget is None else budget
    curves = all("discovery" in ov[n] for n in names)
    fig, axes = plt.subplots(1, 4 if curves else 3, figsize=(16 if curves else 12, 3.4))
    if curves:
        ax = axes[3]
        for i, n in enumerate(names):
            c = ov[n]["discovery"]
            ax.plot(range(1, len(c) + 1), c, color=f"C{i}", label=n)
        ax.axhline(np.mean([ov[n]["modes_total"] for n in names]), color="k", ls="--", lw=1)
        if budget:
            ax.axvline(budget, color="grey", ls=":", lw=1)
        if max(len(ov[n]["discovery"]) for n in names) > 16:  # where the methods differ: the first few episodes
            from matplotlib.ticker import NullFormatter, ScalarFormatter

            ax.set_xscale("log")
            ax.xaxis.set_major_formatter(ScalarFormatter())
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("episodes per object")
        ax.set_title("modes found in b episodes (expected)")
        ax.legend(fontsize=7)
        axes = axes[:3]
    for ax, (key, title) in zip(axes, [("ssr", "sample success rate"), ("modes_found", "modes found"),
                                       ("normalized_entropy", "normalised entropy")], strict=True):
        vals = [ov[n][key] for n in names]
        err = None
        if key == "ssr" and all("ssr_ci" in ov[n] for n in names):  # the pooled episodes' 95 % interval
            err = np.array([[v - ov[n]["ssr_ci"][0], ov[n]["ssr_ci"][1] - v] for n, v in zip(names, vals, strict=True)]).T
        ax.bar(range(len(names)), vals, yerr=err, capsize=3, color=[f"C{i}" for i in range(len(names))])
        if key == "modes_found":
            ax.axhline(np.mean([ov[n]["modes_total"] for n in names]), color="k", ls="--", lw=1, label="possible")
            ax.legend(fontsize=8)
        ax.set_xticks(range(len(names)), names, rotation=30, ha="right", fontsize=8)
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def cluster_video(frames: dict, path, *, fps: float = 1.5) -> str:
    """An animated GIF: each cluster's episode side by side, one frame per key pose."""
    from PIL import Image, ImageDraw

    ks = sorted(frames)
    n = max(len(frames[k]) for k in ks)
    out = []
    for t in range(n):
        tiles = []
        for k in ks:
            f = frames[k][min(t, len(frames[k]) - 1)]
            im = Image.fromarray(np.asarray(f, dtype=np.uint8))
            ImageDraw.Draw(im).text((2, 2), f"c{k} s{t}", fill=(255, 255, 0))
            tiles.append(im)
        w, h = tiles[0].size
        sheet = Image.new("RGB", (w * len(tiles), h))
        for i, im in enumerate(tiles):
            sheet.paste(im, (i * w, 0))
        out.append(sheet)
    out[0].save(path, save_all=True, append_images=out[1:], duration=int(1000 / fps), loop=0)
    return str(path)
