"""The visual success filter: task embeddings z = E(O_init) - E(O_final) and a calibrated threshold.

Success is decided from vision alone. :class:`TaskEmbedder` encodes the
robot-hidden observations before and after a trajectory with a frozen
multi-view encoder; the task embedding is their difference and the success
score its size. :class:`SuccessFilter` thresholds the score. The threshold is
calibrated without ground truth (a two-component mixture on the log scores);
a ground-truth calibration exists for validation only.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from .. import keys
from ..modules.encoders import MultiViewEncoder, make_image_encoder


class TaskEmbedder(TensorDictModuleBase):
    """``obs_init`` / ``obs_final`` camera keys -> ``obs_features``, ``task_embedding``, ``success_score``.

    Args:
        encoder: a :class:`~actaim2.modules.encoders.MultiViewEncoder` (default: the pixel encoder).

    ``obs_features`` is E(O_init) ``[B, V, D]``, ``task_embedding`` is
    E(O_init) - E(O_final) ``[B, V, D]``, ``success_score`` ``[B]`` is the RMS of
    the embedding over views and features.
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


def unsupervised_threshold(scores, *, seed: int = 0, floor: float = 0.01) -> float:
    """Threshold between "moved" and "not moved" with no labels.

    A two-component Gaussian mixture is fitted to ``log(score + floor)``; the
    threshold is where the two components' posteriors are equal, between their
    means. ``floor`` is the score's noise level: rendering is deterministic, so an
    untouched scene scores exactly 0, and without a floor those zeros would form
    a component of their own.
    """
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
    s = np.asarray(scores, dtype=np.float64)
    y = np.asarray(labels, dtype=bool)
    best, best_t = -1.0, float(np.median(s))
    for t in np.unique(s):
        pred = s >= t
        tpr = (pred & y).sum() / max(y.sum(), 1)
        tnr = (~pred & ~y).sum() / max((~y).sum(), 1)
        if (tpr + tnr) / 2 > best:
            best, best_t = (tpr + tnr) / 2, float(t)
    return best_t


def classification_report(scores, labels, threshold: float) -> dict:
    """accuracy, balanced accuracy, precision, recall of ``scores >= threshold`` against labels."""
    s, y = np.asarray(scores), np.asarray(labels, dtype=bool)
    pred = s >= threshold
    tp, tn = int((pred & y).sum()), int((~pred & ~y).sum())
    fp, fn = int((pred & ~y).sum()), int((~pred & y).sum())
    recall = tp / max(tp + fn, 1)
    return {"accuracy": (tp + tn) / max(len(s), 1), "balanced_accuracy": (recall + tn / max(tn + fp, 1)) / 2,
            "precision": tp / max(tp + fp, 1), "recall": recall, "threshold": float(threshold), "n": int(len(s)),
            "positives": int(y.sum())}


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
        self.in_keys = [keys.SUCCESS_SCORE]
        self.out_keys = [keys.SUCCESS]

    @classmethod
    def calibrated(cls, scores, *, seed: int = 0) -> SuccessFilter:
        """A filter whose threshold is calibrated on ``scores`` without labels."""
        return cls(unsupervised_threshold(scores, seed=seed))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(keys.SUCCESS, tensordict.get(keys.SUCCESS_SCORE) >= self.threshold)
        return tensordict
