"""From a collected :class:`~actaim2.collectors.dataset.TrajectoryDataset` to the models' training sets.

- :func:`mode_selector_data`: one sample per successful trajectory (by the
  visual filter): ``obs_features`` E(O_init) and ``task_embedding`` z.
- :func:`action_predictor_data`: four samples per successful trajectory, one per
  key pose i: the orthographic views of the observation the policy sees before
  executing a_i (O_init, robot hidden, for the first; O_{i-1} at the previous key
  pose for the others), z, the stage and a_i as the target.

With ``balance=True`` both add a ``sample_weight`` (:func:`visual_mode_weights`)
that :func:`~actaim2.training.fit` draws minibatches by: every way an object was seen
to move counts as much as every other, however often the samplers found it, so that a
mode found twice is learnt as well as one found ten times (a way seen only once counts
half: it is as often the filter's mistake). The ways are the filter's own part-and-direction
groups, or (``ways="embedding"``) groups of the task embeddings, as many per object as the
filter saw it move ways (:func:`embedding_ways`).

``min_way_share`` leaves out the visual ways that only nudged their object (:func:`way_shares`),
and ``min_share`` the moves that fall short of their way's largest (:func:`successful_records`).

The observation the policy sees is rendered by :class:`~actaim2.envs.transforms.ObservationViews`, the
same module the closed-loop policy uses, so training and execution match.
Ground truth is copied under ``validation`` for evaluation only.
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
from .success import available_measure, change_size, group_shares


def successful_records(ds: TrajectoryDataset, threshold: float | None = None, *,
                       min_share: float | None = None, min_way_share: float | None = None) -> list[dict]:
    """Infos of the trajectories the visual filter kept (its calibrated verdicts by default, else ``score >= threshold``).

    ``min_share``: keep only those whose change is at least this share of the largest change of
    their visual way (:func:`change_shares`); None keeps every one the filter kept. The part rule
    passes a change of 0.7 of its way's largest (the blend's ratio), and a model imitates what it
    is trained on: one collection's door, never opened to its limit, had 11 of its 15 passed
    openings short of 0.3 of its range. Trained on every success, ActAIM2 scored 0.79 ssr on that
    object (48 episodes; five of its ten failures door openings short of 0.3), on ``min_share=0.8`` 0.98.

    ``min_way_share``: keep only the visual ways whose largest change is at least this share of
    their object's largest (:func:`way_shares`); None keeps every way. A way the samplers only
    nudged is passed whole by the part rule, which compares each change with its own way's largest.
    ``min_share`` then applies to the ways kept.
    """
    if threshold is None and ds.state.get("threshold") is None and "passed" not in ds.state:
        raise ValueError(f"{ds.root} has no calibrated success filter yet (collect a round first, or pass threshold=)")
    if threshold is not None:
        recs = [r for r in ds.infos() if r["score"] >= threshold]
    else:
        passed = ds.success_test()
        recs = [r for r in ds.infos() if passed(r)]
    if check_min_share(min_way_share, "min_way_share") is not None and recs:
        way = way_shares(ds, recs)
        recs = [r for r, v in zip(recs, way, strict=True) if v >= float(min_way_share)]
    if check_min_share(min_share) is None or not recs:
        return recs
    share = change_shares(ds, recs)
    return [r for r, v in zip(recs, share, strict=True) if v >= float(min_share)]


def keypose_positions(ds: TrajectoryDataset, threshold: float | None = None, *, min_share: float | None = None,
                      min_way_share: float | None = None) -> torch.Tensor:
    """``[4 M, 3]``: the key poses' positions of the M trajectories :func:`successful_records` keeps (the
    samples :func:`action_predictor_data` would render), read without rendering anything."""
    recs = _training_records(ds, threshold, min_share=min_share, min_way_share=min_way_share)
    return ds.stack([r["id"] for r in recs], select=[keys.ACTION]).get(keys.ACTION)[..., :3].reshape(-1, 3)


def _training_records(ds: TrajectoryDataset, threshold: float | None, *, min_share: float | None,
                      min_way_share: float | None) -> list[dict]:
    """:func:`successful_records`, refusing a dataset where none is left (the models' training sets need one)."""
    recs = successful_records(ds, threshold, min_share=min_share, min_way_share=min_way_share)
    if not recs:
        raise ValueError(f"{ds.root}: no trajectory passed the success filter")
    return recs


def check_min_share(min_share: float | None, name: str = "min_share") -> float | None:
    """``min_share`` (or ``min_way_share``, by ``name``) as :func:`successful_records` takes it (None, or
    0 to 1), else ValueError."""
    if min_share is not None and not 0.0 <= float(min_share) <= 1.0:
        whose = "its object's" if name == "min_way_share" else "a way's"
        raise ValueError(f"{name} is a share of {whose} largest change: 0 to 1, got {min_share}")
    return min_share


#: how :func:`visual_mode_weights` tells an object's ways apart (its ``ways``)
BALANCE_WAYS = ("visual", "embedding")


def check_ways(ways: str, name: str = "ways") -> str:
    """``ways`` as :func:`visual_mode_weights` takes it (one of :data:`BALANCE_WAYS`), else ValueError
    naming the option ``name``."""
    if ways not in BALANCE_WAYS:
        raise ValueError(f"{name} is one of {BALANCE_WAYS}, got {ways!r}")
    return ways


def _visual_way(ds: TrajectoryDataset, rec: dict, *, directional: bool = True) -> tuple:
    """(object, part, towards-the-cameras-or-not) of a record, as the visual filter saw it (no ground truth)."""
    part = ds.state.get("parts", {}).get(rec["id"], -1)
    return (rec["object"], part, float(rec.get("change_depth", 0.0)) > 0 if directional else None)


def change_shares(ds: TrajectoryDataset, recs: list[dict]) -> np.ndarray:
    """``[M]``: each record's change over the largest change among ``recs`` of its visual way.

    The change is the size the dataset's part rule compared (its ``part_measure``, from each
    record's info: :func:`~actaim2.collectors.success.change_size`), and the way is the record's
    part and, when the rule was directional, the direction of its move
    (:func:`~actaim2.collectors.success.group_shares`). A dataset judged by a threshold has one
    part per object and its scores are compared. No ground truth is read.
    """
    size, parts, depth = _change_sizes(ds, recs)
    return group_shares(size, parts, depth)


def way_shares(ds: TrajectoryDataset, recs: list[dict]) -> np.ndarray:
    """``[M]``: the largest change of each record's visual way over the largest change of its object's ``recs``.

    The changes and the ways are :func:`change_shares`'; an object's largest change is the
    largest of all its ways. A way whose largest change is a small share of its object's only
    nudged the object: the part rule passes a way's own largest change, however small (see
    :func:`~actaim2.collectors.success.partwise_success`), so a way the samplers never moved
    far is passed as a mode. No ground truth is read.

    In four collections (six categories, two large runs and a demo), the eight trajectories of
    the ways under 0.1 (shares 0.02 to 0.05) had all failed by ground truth, and every way with a
    real move had 0.17 or more. Both mode selectors retrained without them on the six categories'
    data (the same action predictors, 288 episodes each) raised their ssr on the training objects,
    ActAIM2 from 0.70 to 0.76 and the VQ-VAE from 0.57 to 0.78 (door:0 from 0.73 and 0.65 to 1.00:
    the clusters that had generated the nudges generated closes), but on the held-out objects
    ActAIM2 went from 0.57 to 0.55 and from 1.83 modes found to 1.50. A whole pipeline run with
    ``min_way_share=0.1``, every model retrained, raised ActAIM2's ssr on the training objects from
    0.72 to 0.82 and its entropy from 0.48 to 0.55 (144 episodes), but on the held-out objects lowered
    its ssr from 0.58 to 0.51 and its modes found from 1.67 to 1.17, behind the VQ-VAE's 0.59 and 1.83.

    Examples:
        >>> from types import SimpleNamespace
        >>> ds = SimpleNamespace(state={"parts": {"a": 0, "b": 0, "c": 1}})
        >>> recs = [{"id": i, "object": "drawer:0", "score": s, "change_depth": 1.0}
        ...         for i, s in zip("abc", (0.2, 0.1, 0.01))]
        >>> way_shares(ds, recs).round(2).tolist()  # part 1 only ever changed a twentieth as much
        [1.0, 1.0, 0.05]
    """
    if not recs:
        return np.zeros(0)
    size, parts, depth = _change_sizes(ds, recs)
    way = [(r["object"], p, d) for r, p, d in zip(recs, parts, depth or [None] * len(recs), strict=True)]
    largest_way: dict = {}
    largest_object: dict = {}
    for w, v in zip(way, size, strict=True):
        largest_way[w] = max(largest_way.get(w, 0.0), float(v))
        largest_object[w[0]] = max(largest_object.get(w[0], 0.0), float(v))
    return np.array([largest_way[w] / largest_object[w[0]] if largest_object[w[0]] > 0 else 1.0 for w in way])


def _change_sizes(ds: TrajectoryDataset, recs: list[dict]) -> tuple[np.ndarray, list[int], list[float] | None]:
    """The records' change sizes, their part indices (-1: none) and their directions (None when the
    rule was not directional), as :func:`change_shares` compares them."""
    st = ds.state
    part_rule = st.get("success_rule") == "part"
    directional = bool(st.get("part_directional", True)) if part_rule else False
    ways = [_visual_way(ds, r, directional=directional) for r in recs]
    if part_rule:
        motion = [r.get("change_motion") for r in recs]
        disp = [r.get("change_displacement") for r in recs]
        measure = available_measure(st.get("part_measure", "blend"), motion, disp)
        size = change_size([r["score"] for r in recs], motion, displacement=disp, measure=measure)
    else:
        size = np.asarray([r["score"] for r in recs], dtype=np.float64)
    index = {w[:2]: k for k, w in enumerate(dict.fromkeys(w[:2] for w in ways))}
    parts = [index[w[:2]] if (w[1] >= 0 or not part_rule) else -1 for w in ways]
    depth = [1.0 if w[2] else -1.0 for w in ways] if directional else None
    return np.asarray(size, dtype=np.float64), parts, depth


def embedding_ways(ds: TrajectoryDataset, recs: list[dict], *, seed: int = 0) -> list[tuple]:
    """Each record's way as ``(object, group)``: a K-means group of its object's task embeddings.

    An object gets as many groups as the visual filter saw it move ways (parts and, when the
    rule is directional, directions: :func:`_visual_way`), and each record goes to the group
    its task embedding z (cosine distance, so a move's size matters less than its kind) lies in.
    The count comes from what the filter saw; which records make one way comes from the frozen
    encoder's change. No ground truth is read.

    The filter's part groups can split one way into several and merge others: in one large
    run's data the close of one drawer fell into three of storage_furniture:3's four visual
    ways (adjusted Rand index 0.49 against the ground-truth modes), and the K-means groups
    matched the modes nearly one to one (0.93).
    """
    from sklearn.cluster import KMeans

    if not recs:
        return []
    z = ds.stack([r["id"] for r in recs], select=[keys.TASK_EMBEDDING]).get(keys.TASK_EMBEDDING)
    z = z.flatten(1).double().numpy()
    z = z / np.clip(np.linalg.norm(z, axis=1, keepdims=True), 1e-12, None)
    by_object: dict[str, list[int]] = {}
    for i, r in enumerate(recs):
        by_object.setdefault(r["object"], []).append(i)
    ways: list[tuple] = [()] * len(recs)
    for obj, idx in by_object.items():
        distinct = len(np.unique(z[idx].round(9), axis=0))
        k = min(len({_visual_way(ds, recs[i]) for i in idx}), distinct)
        labels = np.zeros(len(idx), dtype=int) if k <= 1 else \
            KMeans(k, n_init=8, random_state=seed).fit_predict(z[idx])
        for i, group in zip(idx, labels, strict=True):
            ways[i] = (obj, int(group))
    return ways


def visual_mode_weights(ds: TrajectoryDataset, recs: list[dict], *, min_count: int = 2,
                        ways: str = "visual") -> torch.Tensor:
    """``[M]`` weights of records ``recs``: 1 / the number of them that moved their object the same way,
    or 1 / ``min_count`` if fewer did. Each way of an object then weighs 1 in all, so an object
    counts as many times as it has ways to move. No ground truth is read.

    ``ways`` says which records moved an object the same way:

    - ``"visual"`` (default): the filter's own (object, part, towards-the-cameras-or-not): the
      part is the record's group in the part rule (``ds.state["parts"]``, see
      :func:`~actaim2.collectors.success.partwise_success`; one group per object when the
      dataset was judged by a threshold) and the way is the sign of its ``change_depth``.
    - ``"embedding"``: the :func:`embedding_ways` groups, as many per object as it has visual
      ways, formed by the records' task embeddings.

    On one large run's data (3 objects, 185 successes), the share of weight each ground-truth
    mode got (the filter's false passes counted as one more) had a normalised entropy of 0.86 and
    0.93 on its two cabinets with ``"visual"`` and 0.92 and 1.00 with ``"embedding"``. Both mode
    selectors retrained each way (same data, same action predictor, 144 episodes each): ActAIM2
    went from ssr 0.87 and entropy 0.82 to 0.91 and 0.89, the VQ-VAE from 0.71 and 0.86 to 0.61
    and 0.66. On a second large run's data ActAIM2 went from 0.90 and 0.84 to 0.90 and 0.75, the
    VQ-VAE from 0.77 and 0.60 to 0.87 and 0.31: no steady gain for ActAIM2, and its baseline lost entropy
    both times, so ``"visual"`` stays the default.

    A way seen fewer than ``min_count`` times weighs less: a lone trajectory is as often the
    filter's mistake as a mode. In one demo's data two of its three lone ways had failed by ground
    truth, and the mode selector gave each its own clusters, which failed in closed loop. Trained
    on that data (one training seed, 144 episodes), ActAIM2 scored ssr 0.67, 3.33 modes and
    normalised entropy 0.76 with ``min_count=1`` (every way alike, however rare), 0.76, 3.67 and 0.80
    with 2, and 0.84, 3.00 and 0.68 with 3 (visual ways).

    Raises:
        ValueError: ``min_count`` below 1, or ``ways`` not one of :data:`BALANCE_WAYS`.
    """
    if min_count < 1:
        raise ValueError(f"visual_mode_weights: min_count must be at least 1, got {min_count}")
    check_ways(ways)
    group = embedding_ways(ds, recs) if ways == "embedding" else [_visual_way(ds, r) for r in recs]
    count = Counter(group)
    return torch.tensor([1.0 / max(count[g], min_count) for g in group], dtype=torch.float32)


def _primary_mode(delta, gt_threshold: float) -> int:
    """Validation label of a trajectory: 2 j (+) or 2 j + 1 (-) of its largest joint change, -1 if none."""
    if not gt_mode(delta, gt_threshold):
        return -1
    j = max(range(len(delta)), key=lambda i: abs(delta[i]))
    return 2 * j + (0 if delta[j] > 0 else 1)


def mode_selector_data(ds: TrajectoryDataset, *, threshold: float | None = None, gt_threshold: float = 0.3,
                       balance: bool = False, min_share: float | None = None, ways: str = "visual",
                       min_way_share: float | None = None) -> TensorDict:
    """``obs_features`` and ``task_embedding`` ``[M, V, D]`` of the successes, plus validation labels
    (``balance``: and their ``sample_weight``, :func:`visual_mode_weights` with ``ways``; ``min_share``:
    only each visual way's largest changes, ``min_way_share``: only the ways that moved their object
    more than a nudge, see :func:`successful_records`)."""
    recs = _training_records(ds, threshold, min_share=min_share, min_way_share=min_way_share)
    td = ds.stack([r["id"] for r in recs], select=[keys.OBS_FEATURES, keys.TASK_EMBEDDING])
    if balance:
        td.set(keys.SAMPLE_WEIGHT, visual_mode_weights(ds, recs, ways=ways))
    objects = _object_names(recs)
    td.set((keys.VALIDATION, "mode"), torch.tensor([_primary_mode(r["validation"]["delta"], gt_threshold)
                                                    for r in recs]))
    td.set((keys.VALIDATION, "object"), torch.tensor([objects.index(r["object"]) for r in recs]))
    return td


def mode_selector_objects(ds: TrajectoryDataset, *, threshold: float | None = None, min_share: float | None = None,
                          min_way_share: float | None = None) -> list[str]:
    """The object names that :func:`mode_selector_data`'s ``("validation", "object")`` indexes, for the same
    ``threshold``, ``min_share`` and ``min_way_share`` (the objects of the successes it keeps, sorted)."""
    return _object_names(_training_records(ds, threshold, min_share=min_share, min_way_share=min_way_share))


def _object_names(recs: list[dict]) -> list[str]:
    return sorted({r["object"] for r in recs})


def action_predictor_data(ds: TrajectoryDataset, views: OrthoViews, *, threshold: float | None = None,
                          num_points: int = 8192, progress: bool = True, balance: bool = False,
                          min_share: float | None = None, ways: str = "visual",
                          min_way_share: float | None = None) -> TensorDict:
    """Key-pose samples ``[4 M]``: ``ortho_views``, ``task_embedding`` (flattened), ``stage``, ``action`` ``[8]``,
    ``obs_features`` and the record's index under ``("validation", "record")`` (``balance``: and the
    record's ``sample_weight``, :func:`visual_mode_weights` with ``ways``, on each of its key poses; ``min_share``:
    only each visual way's largest changes, ``min_way_share``: only the ways that moved their object more
    than a nudge, see :func:`successful_records`)."""
    recs = _training_records(ds, threshold, min_share=min_share, min_way_share=min_way_share)
    weights = visual_mode_weights(ds, recs, ways=ways) if balance else None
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
            **({} if weights is None else {keys.SAMPLE_WEIGHT: weights[n].expand(NUM_STAGES).clone()}),
        }, [NUM_STAGES]))
    return torch.cat(out)


def with_generated_embeddings(data: TensorDict, mode_selector, *, seed: int = 0) -> TensorDict:
    """``data`` (key-pose samples, :func:`action_predictor_data`) followed by a copy of it whose task embedding is
    the mode selector's generation for each sample's own cluster: ``[2 N]``.

    The policy feeds the action predictor generated embeddings, and it is trained on real ones. Each
    sample's cluster is the one the mode selector assigns its real embedding (``mode_selector.assign``,
    no label read), and its copy takes one draw of that cluster's generation for its observation
    (``mode_selector.generate(..., sample=True)``), so the predictor also learns what each cluster's
    generations ask of it. On six4's data a draw's cosine with the real embedding was 0.85 (median); the
    predictor trained so spread ActAIM2 over more modes on the training objects and lost most of its
    success on held-out ones (the README's "Training the action predictor on generated embeddings too").
    The draws come from ``seed`` and leave torch's global generator as it was. Sample weights are
    copied with the samples.
    """
    need = [keys.OBS_FEATURES, keys.TASK_EMBEDDING]
    missing = [k for k in need if data.get(k, None) is None]
    if missing:
        raise KeyError(f"with_generated_embeddings needs {missing} in the key-pose samples")
    feats = data.get(keys.OBS_FEATURES)
    eps = data.get(keys.TASK_EMBEDDING)
    if feats.dim() != 3 or eps.shape[0] != feats.shape[0] or eps[0].numel() % feats.shape[1]:
        raise ValueError(f"with_generated_embeddings: obs_features {tuple(feats.shape)} are not [N, V, D] for "
                         f"task embeddings {tuple(eps.shape)}")
    pairs = TensorDict({keys.OBS_FEATURES: feats.float(),
                        keys.TASK_EMBEDDING: eps.reshape(eps.shape[0], feats.shape[1], -1).float()}, [eps.shape[0]])
    with torch.no_grad(), torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        clusters = mode_selector.assign(pairs)
        generated = mode_selector.generate(pairs.get(keys.OBS_FEATURES), clusters, sample=True)
    copy = data.clone().set(keys.TASK_EMBEDDING, generated.reshape(eps.shape).to(eps.dtype))
    return torch.cat([data, copy])
