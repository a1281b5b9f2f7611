"""The visual success filter: task embeddings z = E(O_init) - E(O_final) and a calibrated threshold.

:class:`TaskEmbedder` encodes the robot-hidden observations before and after a trajectory with a frozen multi-view
encoder; the task embedding is their difference and the success score its size. Two rules turn scores into verdicts,
neither with labels: :class:`SuccessFilter`, one threshold calibrated by a two-component mixture on the log scores
(:func:`unsupervised_threshold`), and :func:`partwise_success`, per moving part (:class:`ChangeMask` says where and how
far each trajectory changed the scene), which the collection loop uses (default chosen in
docs/experiments/success-filter.md). A ground-truth calibration exists for validation only."""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch.nn import functional as F

from .. import keys
from ..envs.geometry import backproject_depth
from ..modules.encoders import MultiViewEncoder, make_image_encoder


class TaskEmbedder(TensorDictModuleBase):
    """``obs_init`` / ``obs_final`` camera keys -> ``obs_features``, E(O_init) ``[B, V, D]``, ``task_embedding``,
    E(O_init) - E(O_final) ``[B, V, D]``, and ``success_score`` ``[B]``, the embedding's RMS over views and features.

    Args:
        encoder: a :class:`~actaim2.modules.encoders.MultiViewEncoder` (default: the pixel encoder).
    """

    def __init__(self, encoder: MultiViewEncoder | None = None):
        super().__init__()
        self.encoder = encoder or MultiViewEncoder(make_image_encoder("pixels"))
        self.in_keys = [(keys.OBS_INIT, keys.RGB), (keys.OBS_INIT, keys.DEPTH),
                        (keys.OBS_FINAL, keys.RGB), (keys.OBS_FINAL, keys.DEPTH)]
        self.out_keys = [keys.OBS_FEATURES, keys.TASK_EMBEDDING, keys.SUCCESS_SCORE]
        keys.assert_no_validation_keys(self.in_keys, owner="TaskEmbedder")

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"TaskEmbedder needs {missing} (robot-hidden O_init and O_final)")
        e0 = self.encoder(tensordict.get(self.in_keys[0]), tensordict.get(self.in_keys[1]))
        e1 = self.encoder(tensordict.get(self.in_keys[2]), tensordict.get(self.in_keys[3]))
        z = e0 - e1
        tensordict.set(keys.OBS_FEATURES, e0)
        tensordict.set(keys.TASK_EMBEDDING, z)
        tensordict.set(keys.SUCCESS_SCORE, z.pow(2).mean((-1, -2)).sqrt())
        return tensordict


class ChangeMask(TensorDictModuleBase):
    """``obs_init`` / ``obs_final`` camera images -> ``change_mask`` ``[B, V, grid, grid]`` bool: where the scene
    changed, ``change_depth`` ``[B]``: which way, and ``change_displacement`` ``[B]``: how far.

    A pixel changed when its depth moved by more than ``depth_tol`` metres (where both images have depth) or a colour
    channel by more than ``colour_tol`` (of 255); a depth change counts only where at least ``min_neighbours`` pixels of
    its 3 x 3 neighbourhood (itself included) changed depth too (why: docs/experiments/success-filter.md). Each view is
    pooled to ``grid x grid`` cells; a cell changed when any of its pixels did. :func:`partwise_success` groups
    trajectories by the mask. ``change_depth`` is the depth change summed over the pixels whose depth moved, per view
    pixel (metres): positive when the scene moved away from the cameras (a drawer pushed in), negative when closer.

    ``change_displacement`` (metres) measures the move in 3D: the 0.95 quantile of the distances from the O_init pixels
    whose depth moved, back-projected, to O_final's fused cloud (all views; why: docs/experiments/success-filter.md). It
    needs ``obs_init``'s ``intrinsics`` and ``cam2world`` (the cameras are fixed, so O_final's are the same);
    :func:`change_size` blends it with the task embedding's score.

    Args:
        grid: cells per side of each view's mask.
        depth_tol: metres of depth change that count (above the depth buffer's noise).
        colour_tol: colour change that counts, in 0-255 units.
        min_neighbours: depth-changed pixels of the 3 x 3 neighbourhood a depth change needs (1: every pixel counts).

    Examples:
        >>> from tensordict import TensorDict
        >>> rgb = torch.zeros(1, 2, 32, 32, 3, dtype=torch.uint8)
        >>> depth = torch.ones(1, 2, 32, 32, 1)
        >>> moved = depth.clone(); moved[0, 1, :8, :8] = 0.9  # a part 10 cm closer, top-left of view 1
        >>> cam2world = torch.eye(4).repeat(1, 2, 1, 1); cam2world[0, 1, 0, 3] = 5.0  # 5 m apart, looking along +z
        >>> cams = {"intrinsics": torch.tensor([[32.0, 0, 16], [0, 32.0, 16], [0, 0, 1]]).expand(1, 2, 3, 3),
        ...         "cam2world": cam2world}
        >>> td = TensorDict({"obs_init": {"rgb": rgb, "depth": depth, **cams}, "obs_final": {"rgb": rgb, "depth": moved}}, [1])
        >>> out = ChangeMask(grid=4)(td)
        >>> m = out["change_mask"]
        >>> m.shape, int(m[0, 0].sum()), int(m[0, 1].sum()), bool(m[0, 1, 0, 0])
        (torch.Size([1, 2, 4, 4]), 0, 1, True)
        >>> out["change_depth"]  # 64 of 2 x 1024 view pixels, 0.1 m closer
        tensor([-0.0031])
        >>> round(float(out["change_displacement"]), 2)  # the old surface is about 0.1 m from anything now
        0.11
    """

    def __init__(self, grid: int = 16, *, depth_tol: float = 0.004, colour_tol: float = 20.0, min_neighbours: int = 3):
        super().__init__()
        if not 1 <= int(min_neighbours) <= 9:
            raise ValueError(f"min_neighbours counts pixels of a 3 x 3 neighbourhood: 1 to 9, got {min_neighbours}")
        self.grid, self.depth_tol, self.colour_tol = int(grid), float(depth_tol), float(colour_tol)
        self.min_neighbours = int(min_neighbours)
        #: the robot-hidden images it compares, and the cameras the displacement needs
        self.image_keys = [(keys.OBS_INIT, keys.RGB), (keys.OBS_INIT, keys.DEPTH),
                           (keys.OBS_FINAL, keys.RGB), (keys.OBS_FINAL, keys.DEPTH)]
        self.camera_keys = [(keys.OBS_INIT, keys.INTRINSICS), (keys.OBS_INIT, keys.CAM2WORLD)]
        self.in_keys = self.image_keys + self.camera_keys
        self.out_keys = [keys.CHANGE_MASK, keys.CHANGE_DEPTH, keys.CHANGE_DISPLACEMENT]

    def _depth_moved(self, depth0: torch.Tensor, depth1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(d1 - d0, moved)`` ``[..., H, W]``: the depth change, and where it counts (both images have depth)."""
        if depth0.shape != depth1.shape:
            raise ValueError(f"O_init and O_final depth differ in shape: {tuple(depth0.shape)} / {tuple(depth1.shape)}")
        d0, d1 = depth0[..., 0].float(), depth1[..., 0].float()
        diff = d1 - d0
        moved = (diff.abs() > self.depth_tol) & (d0 > 0) & (d1 > 0)
        if self.min_neighbours > 1:  # drop isolated pixels: a silhouette that shifted by a fraction of a pixel
            lead, hw = moved.shape[:-2], moved.shape[-2:]
            around = F.avg_pool2d(moved.reshape(-1, 1, *hw).float(), 3, stride=1, padding=1, count_include_pad=True)
            moved = moved & ((around * 9).round().reshape(*lead, *hw) >= self.min_neighbours)
        return diff, moved

    def _cells(self, moved: torch.Tensor, rgb0: torch.Tensor, rgb1: torch.Tensor) -> torch.Tensor:
        if rgb0.shape != rgb1.shape:
            raise ValueError(f"O_init and O_final differ in shape: {tuple(rgb0.shape)} / {tuple(rgb1.shape)}")
        recoloured = (rgb0.float() - rgb1.float()).abs().amax(-1) > self.colour_tol
        pix = (moved | recoloured).float()
        lead, hw = pix.shape[:-2], pix.shape[-2:]
        cells = F.adaptive_max_pool2d(pix.reshape(-1, 1, *hw), self.grid)
        return cells.reshape(*lead, self.grid, self.grid).bool()

    def _displacement(self, depth0: torch.Tensor, depth1: torch.Tensor, intrinsics: torch.Tensor,
                      cam2world: torch.Tensor, moved: torch.Tensor) -> torch.Tensor:
        from scipy.spatial import cKDTree

        lead = depth0.shape[:-4]
        if intrinsics.shape[:-2] != depth0.shape[:-3] or cam2world.shape[:-2] != depth0.shape[:-3]:
            raise ValueError(f"cameras {tuple(intrinsics.shape)} / {tuple(cam2world.shape)} do not match depth "
                             f"{tuple(depth0.shape)}: want [..., V, 3, 3] and [..., V, 4, 4]")
        p0 = backproject_depth(depth0[..., 0].float(), intrinsics.float(), cam2world.float())
        p1 = backproject_depth(depth1[..., 0].float(), intrinsics.float(), cam2world.float())
        p0, p1 = p0.reshape(-1, *p0.shape[-4:]), p1.reshape(-1, *p1.shape[-4:])
        seen0 = (moved & (depth0[..., 0] > 0)).reshape(-1, *moved.shape[-3:])
        seen1 = (depth1[..., 0] > 0).reshape(-1, *moved.shape[-3:])
        out = torch.zeros(p0.shape[0])
        for b in range(p0.shape[0]):
            old, new = p0[b][seen0[b]], p1[b][seen1[b]]
            if len(old) and len(new):
                dist = cKDTree(new.numpy()).query(old.numpy())[0]
                out[b] = float(np.quantile(dist, 0.95))
        return out.reshape(lead)

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [k for k in self.in_keys if tensordict.get(k, None) is None]
        if missing:
            raise KeyError(f"ChangeMask needs {missing} (robot-hidden O_init and O_final, and the cameras' "
                           "intrinsics and cam2world)")
        rgb0, d0, rgb1, d1 = (tensordict.get(k) for k in self.image_keys)
        diff, moved = self._depth_moved(d0, d1)  # once, for every output
        tensordict.set(keys.CHANGE_MASK, self._cells(moved, rgb0, rgb1))
        tensordict.set(keys.CHANGE_DEPTH, (diff * moved).sum((-1, -2, -3)) / float(math.prod(diff.shape[-3:])))
        intrinsics, cam2world = (tensordict.get(k) for k in self.camera_keys)
        tensordict.set(keys.CHANGE_DISPLACEMENT, self._displacement(d0, d1, intrinsics, cam2world, moved))
        return tensordict


#: The part rule's default ``ratio`` of its group's largest change (why: docs/experiments/success-filter.md).
PART_RATIO = 0.7


def change_groups(masks, *, overlap: float = 0.5) -> np.ndarray:
    """Group change masks by the part that moved: ``[N, ...]`` bool -> ``[N]`` group labels from 0.

    Two changes are alike when their overlap coefficient, ``|A & B| / min(|A|, |B|)``, is high: a small move of a part
    changes a subset of what a full move of it changes. Groups are cut from a complete-linkage tree at ``1 - overlap``,
    so every pair in a group overlaps by at least ``overlap``, and numbered in the order they first appear. Empty masks
    overlap nothing."""
    from scipy.cluster.hierarchy import fcluster, linkage
    from scipy.spatial.distance import squareform

    m = np.asarray(masks, dtype=bool).reshape(len(masks), -1).astype(np.float32)
    if len(m) <= 1:
        return np.zeros(len(m), dtype=np.int64)
    size = m.sum(1)
    sim = (m @ m.T) / np.maximum(np.minimum(size[:, None], size[None, :]), 1.0)
    dist = 1.0 - np.clip(sim, 0.0, 1.0)
    np.fill_diagonal(dist, 0.0)
    tree = linkage(squareform((dist + dist.T) / 2, checks=False), "complete")
    raw = fcluster(tree, 1.0 - overlap, "distance").tolist()
    first = {lab: k for k, lab in enumerate(dict.fromkeys(raw))}
    return np.array([first[lab] for lab in raw], dtype=np.int64)


def partwise_success(scores, masks, *, depth_change, ratio: float = PART_RATIO, overlap: float = 0.5,
                     floor: float = 1e-5) -> tuple[np.ndarray, np.ndarray]:
    """Success per moving part, without labels: ``(passed [N] bool, part [N] int)`` for one object's trajectories.

    Every object starts half-open, so across many trajectories the largest change a part shows is close to a move to one
    of its limits. The trajectories scoring above the noise ``floor`` are grouped by where they changed the scene
    (:func:`change_groups`), each group split by the direction of the move (``depth_change`` ``[N]``,
    :class:`ChangeMask`'s ``change_depth``), and one passes when its score reaches ``ratio`` times the largest of its
    group and direction (a part only ever nudged has its largest nudge pass); ``part`` is the group (-1: nothing
    changed). The collection loop passes :func:`change_size` as the scores, for each object after every round
    (:meth:`~actaim2.collectors.IterativeCollector.calibrate`).

    Examples:
        >>> import numpy as np
        >>> drawer, door = np.zeros((2, 16), bool), np.zeros((2, 16), bool)
        >>> drawer[:, :2], door[:, 8:] = True, True
        >>> masks = np.concatenate([drawer, door, np.zeros((1, 16), bool)])
        >>> scores = [0.02, 0.005, 0.3, 0.1, 0.0]  # a full and a slight move of each part; a miss
        >>> passed, part = partwise_success(scores, masks, depth_change=[-0.01] * 5)
        >>> passed.tolist(), part.tolist()
        ([True, False, True, False, False], [0, 0, 1, 1, -1])
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    m = np.asarray(masks, dtype=bool).reshape(len(s), -1)
    passed, part = np.zeros(len(s), dtype=bool), np.full(len(s), -1, dtype=np.int64)
    idx = np.flatnonzero((s > floor) & m.any(1))
    d = np.asarray(depth_change, dtype=np.float64).reshape(-1)
    if len(d) != len(s):
        raise ValueError(f"partwise_success: {len(s)} scores but {len(d)} depth changes")
    if len(idx):
        part[idx] = change_groups(m[idx], overlap=overlap)
        passed[idx] = group_shares(s[idx], part[idx], d[idx]) >= ratio
    return passed, part


def group_shares(sizes, parts, depth_change=None) -> np.ndarray:
    """Each change over its group's largest: ``[N]`` in [0, 1], what :func:`partwise_success` compares to ``ratio``.

    A group is a part (``parts`` ``[N]``, -1: nothing changed, share 0) and, with ``depth_change`` ``[N]``, the
    direction of the move; its largest change has share 1. The models' training sets can keep the changes with a share
    above the filter's ratio (:func:`~actaim2.collectors.training_data.successful_records`'s ``min_share``).

    Examples:
        >>> group_shares([0.2, 0.1, 0.05, 0.3], [0, 0, 1, -1]).tolist()
        [1.0, 0.5, 1.0, 0.0]
        >>> group_shares([0.2, 0.1], [0, 0], depth_change=[0.01, -0.01]).tolist()  # two directions, two groups
        [1.0, 1.0]
    """
    s, p = np.asarray(sizes, dtype=np.float64).reshape(-1), np.asarray(parts, dtype=np.int64).reshape(-1)
    if len(p) != len(s):
        raise ValueError(f"group_shares: {len(s)} sizes but {len(p)} parts")
    key = p
    if depth_change is not None:
        d = np.asarray(depth_change, dtype=np.float64).reshape(-1)
        if len(d) != len(s):
            raise ValueError(f"group_shares: {len(s)} sizes but {len(d)} depth changes")
        key = 2 * p + (d > 0)
    share = np.zeros(len(s))
    for g in np.unique(key[p >= 0]):
        members = np.flatnonzero((key == g) & (p >= 0))
        top = s[members].max()
        share[members] = s[members] / top if top > 0 else 1.0
    return share


def change_size(scores, displacement, *, weight: float = 0.4) -> np.ndarray:
    """How much each trajectory changed the scene, as the collection's part rule compares it: ``[N]``.

    ``score ** (1 - weight) * displacement ** weight``: a blend of the task embedding's size (``success_score``) and
    :class:`ChangeMask`'s ``change_displacement`` (why: docs/experiments/success-filter.md).

    Examples:
        >>> change_size([0.2, 0.0], [0.1, 0.3]).round(4).tolist()
        [0.1516, 0.0]
    """
    s = np.clip(np.asarray(scores, dtype=np.float64).reshape(-1), 0.0, None)
    d = np.clip(np.asarray(displacement, dtype=np.float64).reshape(-1), 0.0, None)
    if len(d) != len(s):
        raise ValueError(f"change_size: {len(s)} scores but {len(d)} displacements")
    return s ** (1.0 - weight) * d ** weight


def unsupervised_threshold(scores, *, seed: int = 0, floor: float = 0.01) -> float:
    """Threshold between "moved" and "not moved" with no labels: where the two components of a Gaussian mixture fitted
    to ``log(score + floor)`` have equal posteriors, between their means.

    ``floor`` is the score's noise level: rendering is deterministic, so an untouched scene scores exactly 0, and
    without a floor those zeros would form a component of their own."""
    from sklearn.mixture import GaussianMixture

    s = np.log(np.asarray(scores, dtype=np.float64).reshape(-1, 1) + floor)
    if len(s) < 4:
        raise ValueError("need at least 4 scores to calibrate a threshold")
    gmm = GaussianMixture(2, random_state=seed, n_init=3).fit(s)
    lo, hi = sorted(gmm.means_.ravel())
    grid = np.linspace(lo, hi, 2001)[:, None]
    post = gmm.predict_proba(grid)
    upper = int(np.argmax(gmm.means_.ravel()))
    cross = grid[np.argmin(np.abs(post[:, upper] - 0.5)), 0]
    return float(max(math.exp(cross) - floor, 0.0))


def supervised_threshold(scores, labels) -> float:
    """The threshold with the best balanced accuracy against ground-truth labels (validation only)."""
    s, y = np.asarray(scores, dtype=np.float64), np.asarray(labels, dtype=bool)
    best, best_t = -1.0, float(np.median(s))
    for t in np.unique(s):
        pred = s >= t
        tpr, tnr = (pred & y).sum() / max(y.sum(), 1), (~pred & ~y).sum() / max((~y).sum(), 1)
        if (tpr + tnr) / 2 > best:
            best, best_t = (tpr + tnr) / 2, float(t)
    return best_t


def classification_report(scores, labels, threshold: float) -> dict:
    """accuracy, balanced accuracy, precision, recall of ``scores >= threshold`` against labels."""
    s = np.asarray(scores)
    return {**prediction_report(s >= threshold, labels), "threshold": float(threshold)}


def prediction_report(predicted, labels) -> dict:
    """accuracy, balanced accuracy, precision, recall, n, positives of boolean verdicts against labels."""
    pred, y = np.asarray(predicted, dtype=bool), np.asarray(labels, dtype=bool)
    tp, tn = int((pred & y).sum()), int((~pred & ~y).sum())
    fp, fn = int((pred & ~y).sum()), int((~pred & y).sum())
    recall = tp / max(tp + fn, 1)
    return {"accuracy": (tp + tn) / max(len(pred), 1), "balanced_accuracy": (recall + tn / max(tn + fp, 1)) / 2,
            "precision": tp / max(tp + fp, 1), "recall": recall, "n": int(len(pred)), "positives": int(y.sum())}


class SuccessFilter(TensorDictModuleBase):
    """``success_score`` -> ``success`` (bool): keep a trajectory when its score reaches the threshold.

    Examples:
        >>> f = SuccessFilter.calibrated([0.01, 0.012, 0.011, 0.2, 0.25, 0.3])
        >>> 0.012 < f.threshold < 0.2
        True
    """

    def __init__(self, threshold: float):
        super().__init__()
        self.threshold = float(threshold)
        self.in_keys, self.out_keys = [keys.SUCCESS_SCORE], [keys.SUCCESS]

    @classmethod
    def calibrated(cls, scores, *, seed: int = 0) -> SuccessFilter:
        """A filter whose threshold is calibrated on ``scores`` without labels."""
        return cls(unsupervised_threshold(scores, seed=seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(keys.SUCCESS, tensordict.get(keys.SUCCESS_SCORE) >= self.threshold)
        return tensordict
